"""Reading and writing RGB images for the translucency tools: linear 16-bit TIFF/PNG and 8-bit sRGB, as users have them.

Values inside labrig are linear RGB with sRGB primaries relative to the file's full scale (0..1), colour
order RGB (OpenCV's BGR stays in this module). OpenCV decodes the pixels of PNG and JPEG files, tifffile those
of TIFF files; Pillow reads what OpenCV's decoder drops (docs/images.md):

- the EXIF Orientation tag (all eight values) is applied, so ``Image.rgb`` is upright as a viewer shows it;
- an embedded ICC profile decides the encoding: sRGB (or none) decodes as before; any other RGB matrix/TRC
  profile (Display P3, Adobe RGB (1998), ProPhoto, a linear profile...) is converted through the ICC
  profile connection space to linear sRGB, keeping values outside [0, 1] that lie outside sRGB's gamut;
  a profile labrig cannot convert (LUT-based, CMYK, grey, Lab) is refused with an InputError;
- JPEG chroma subsampling and quantization tables are recorded, and from them and the decoded blocks the JPEG's
  coding as the noise model needs it (``Image.jpeg``: :class:`labrig.analysis.photo_noise.JpegCoding`, the
  tables per component and the share of blocks where each DCT coefficient decoded to 0);
- EXIF (Orientation reset to 1), PNG text, the JPEG comment and DPI are kept in ``Image.metadata`` for
  ``write_image`` to write back.

Without a profile, 8-bit files are taken as sRGB-encoded and linearized with the IEC 61966-2-1 transfer
function on the way in, re-encoded on the way out; 16-bit files are taken as linear (camera data, as labrig
writes them) unless ``encoding="srgb"`` is given or the file says it is sRGB (an ICC profile, a PNG sRGB
chunk). Out-of-range values are clipped on writing, and the count of clipped pixels is returned, never hidden.

The pixel scale (mm) is read from and written to TIFF resolution tags (ResolutionUnit centimetre) where
present. A photograph's DPI is a print size, not a scale on the skin: it is kept as metadata, never used as
the pixel scale.

Colour (the sRGB curves, ICC profiles and their conversion) is in :mod:`labrig.imageio_colour`, the metadata
(EXIF, JPEG sampling, TIFF resolution, PNG chunks) in :mod:`labrig.imageio_meta`; this module reads and writes.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from labrig.analysis.photo_noise import JpegCoding, jpeg_coding
from labrig.errors import InputError
from labrig.imageio_colour import (
    D50_XYZ,
    D65_XY,
    SRGB_PRIMARIES,
    Conversion,
    bradford,
    lcms_to_srgb8,
    linear_to_srgb,
    parse_icc,
    plan_conversion,
    png_gamma_conversion,
    primaries_matrix,
    srgb_profile_bytes,
    srgb_to_linear,
)
from labrig.imageio_meta import (
    JPEG_SUBSAMPLINGS,
    ImageMetadata,
    exif_orientation,
    exif_upright,
    jpeg_colour_transform,
    jpeg_components,
    jpeg_sampling,
    load_exif,
    orient,
    png_add_chunks,
    png_metadata_chunks,
    tiff_pixel_mm,
)

__all__ = ["Image", "ImageMetadata", "WriteReport", "srgb_to_linear", "linear_to_srgb", "read_image",
           "write_image", "JPEG_SUBSAMPLINGS", "SRGB_PRIMARIES", "D65_XY", "D50_XYZ", "primaries_matrix",
           "bradford"]


@dataclass
class Image:
    """A decoded image.

    Attributes
    ----------
    rgb : ndarray, shape (H, W, 3), float64
        Linear RGB (sRGB primaries) relative to full scale, upright (EXIF orientation applied). After an ICC
        conversion, colours outside sRGB's gamut keep their values outside [0, 1].
    encoding : str
        ``"linear16"``, ``"srgb8"``, ``"srgb16"``, ``"linear8"``, ``"float"`` or ``"srgb_float"`` (the file's own
        encoding, reused on writing; after an ICC conversion, the sRGB or linear encoding of that depth).
    pixel_mm : float or None
        Pixel pitch from the file's resolution tags (TIFF only), mm.
    path : str
    orientation : int
        The EXIF/TIFF Orientation value (1..8) that was applied; 1 where the file had none.
    profile : str or None
        The embedded ICC profile's description (``"sRGB"`` for a PNG sRGB chunk), None where there was none.
    n_out_of_gamut : int
        Pixels with a channel outside [0, 1] after an ICC conversion (0 without one).
    chroma_subsampling : str or None
        JPEG only: ``"4:4:4"``, ``"4:2:2"``, ``"4:2:0"`` (other layouts as ``"HxV"`` factors, e.g. ``"4:1:1"``
        as ``"4x1"``); None for other files.
    jpeg_quantization : dict or None
        JPEG only: table number -> 64 quantizer steps in natural (row-major) order, as Pillow reads them.
    metadata : ImageMetadata or None
        What ``write_image`` should write back (PNG and JPEG files; None for TIFF).
    jpeg : JpegCoding or None
        8-bit 3-component JPEG only: its quantization steps per component, the share of blocks where each DCT
        coefficient decoded to 0, and its chroma reduction, seen upright (the noise model's input,
        :func:`labrig.analysis.photo_noise.jpeg_density_noise`); None for other files.
    """

    rgb: np.ndarray
    encoding: str
    pixel_mm: float | None
    path: str
    orientation: int = 1
    profile: str | None = None
    n_out_of_gamut: int = 0
    chroma_subsampling: str | None = None
    jpeg_quantization: dict[int, tuple[int, ...]] | None = None
    metadata: ImageMetadata | None = None
    jpeg: JpegCoding | None = None


@dataclass(frozen=True)
class WriteReport:
    """What writing had to clip: pixels with any channel below 0 or above full scale."""

    path: str
    n_below_zero: int
    n_above_one: int


def _as_rgb(a: np.ndarray, path: str, bgr: bool) -> np.ndarray:
    if a.ndim == 3 and a.shape[2] == 4:
        a = a[..., :3]
    if a.ndim != 3 or a.shape[2] != 3:
        raise InputError(f"{path}: expected a 3-channel colour image, got shape {a.shape}; convert it to RGB",
                         name="INPUT")
    return a[..., ::-1] if bgr else a


# -------------------------------------------------------------------------------------------------- read
def _need_pillow(p: str):
    try:
        from PIL import Image as PILImage
    except ImportError:
        raise InputError(f"{p}: reading PNG/JPEG files needs Pillow (EXIF orientation, ICC profiles); install "
                         "labrig[rig]", name="INPUT") from None
    return PILImage


def _read_pillow_side(p: str, ext: str) -> dict[str, Any]:
    """Everything but the pixels, from Pillow (which reads headers lazily: no second decode)."""
    PILImage = _need_pillow(p)
    limit = PILImage.MAX_IMAGE_PIXELS
    try:
        # OpenCV has already decoded the pixels; Pillow reads the header only, so its decompression-bomb
        # limit (178 Mpx) would refuse large panoramas for nothing
        PILImage.MAX_IMAGE_PIXELS = None
        with PILImage.open(p) as im:
            info = dict(im.info)
            mode = im.mode
            out: dict[str, Any] = {"mode": mode, "info": info}
            if ext in (".jpg", ".jpeg"):
                out["sampling"] = jpeg_sampling(im)
                q = getattr(im, "quantization", None)
                out["quantization"] = ({int(k): tuple(int(x) for x in v) for k, v in q.items()} if q else None)
                out["components"] = jpeg_components(im)
                out["colour"] = jpeg_colour_transform(im)
                if out["colour"] != "YCbCr":
                    out["rgb_components"] = jpeg_components(im, any_colour=True)
    except (OSError, SyntaxError, ValueError) as err:
        raise InputError(f"{p}: its header cannot be read ({type(err).__name__}: {err})", name="INPUT") from None
    finally:
        PILImage.MAX_IMAGE_PIXELS = limit
    return out


def read_image(path: str | os.PathLike, *, encoding: str | None = None) -> Image:
    """Read a TIFF, PNG or JPEG file as linear RGB (sRGB primaries), upright.

    Parameters
    ----------
    path : path-like
    encoding : {"linear", "srgb"}, optional
        Take the file's numbers as linear or as sRGB-encoded, whatever profile it carries (the profile is
        then recorded but not applied). Default: the ICC profile or PNG sRGB chunk where there is one, else
        8-bit: sRGB, 16-bit: linear.

    Returns
    -------
    Image

    Raises
    ------
    InputError
        Missing or undecodable file, not 3-channel, CMYK, an ICC profile labrig cannot convert.
    """
    p = os.fspath(path)
    if not os.path.isfile(p):
        raise InputError(f"{p}: no such file", name="INPUT")
    if encoding not in (None, "linear", "srgb"):
        raise InputError(f"encoding must be 'linear' or 'srgb', got {encoding!r}", name="encoding")
    ext = os.path.splitext(p)[1].lower()
    pixel_mm = None
    icc_bytes: bytes | None = None
    srgb_chunk = False
    orientation = 1
    side: dict[str, Any] = {}
    if ext in (".tif", ".tiff"):
        import tifffile

        try:
            with tifffile.TiffFile(p) as tf:
                page = tf.pages.first  # a TiffPage (pages[0] may type as a TiffFrame)
                a = page.asarray()
                pixel_mm = tiff_pixel_mm(page)
                tags = page.tags
                if 34675 in tags:
                    icc_bytes = bytes(tags[34675].value)
                if 274 in tags:
                    orientation = int(tags[274].value)
                photometric = int(page.photometric)
        except (tifffile.TiffFileError, ValueError, IndexError, KeyError, OSError, EOFError, TypeError) as err:
            raise InputError(f"{p}: cannot be read as a TIFF image ({type(err).__name__}: {err})",
                             name="INPUT") from None
        if photometric == 5:  # SEPARATED: CMYK (TIFF 6.0, PhotometricInterpretation 5)
            raise InputError(f"{p}: a CMYK (separated) TIFF; convert it to RGB first", name="INPUT")
        a = _as_rgb(np.asarray(a), p, bgr=False)
    elif ext in (".png", ".jpg", ".jpeg"):
        import cv2

        decoded = cv2.imread(p, cv2.IMREAD_UNCHANGED)
        if decoded is None:
            raise InputError(f"{p}: cannot be decoded as an image", name="INPUT")
        side = _read_pillow_side(p, ext)
        if side["mode"] in ("CMYK", "YCbCr", "LAB"):
            raise InputError(f"{p}: a {side['mode']} image (OpenCV would guess its colours); convert it to RGB "
                             "first", name="INPUT")
        a = _as_rgb(np.asarray(decoded), p, bgr=True)
        info = side["info"]
        icc_bytes = info.get("icc_profile") or None
        srgb_chunk = ext == ".png" and "srgb" in info
    else:
        raise InputError(f"{p}: unsupported file type {ext!r}; use .tif, .png or .jpg", name="INPUT")

    exif = load_exif(side["info"].get("exif")) if side else None
    if side:
        orientation = exif_orientation(exif)
    orientation = orientation if 1 <= orientation <= 8 else 1
    coding = _jpeg_coding(a, side) if ext in (".jpg", ".jpeg") else None
    if coding is not None and orientation != 1:
        coding = coding.oriented(orientation)
    a = np.ascontiguousarray(orient(a, orientation))
    exif_out = exif_upright(exif, a.shape[:2])

    if a.dtype == np.uint8:
        v = a.astype(np.float64) / 255.0
        bits = "8"
    elif a.dtype == np.uint16:
        v = a.astype(np.float64) / 65535.0
        bits = "16"
    elif np.issubdtype(a.dtype, np.floating):
        v = a.astype(np.float64)
        bits = "float"
        if not np.all(np.isfinite(v)):
            raise InputError(f"{p}: {int(np.count_nonzero(~np.isfinite(v)))} NaN/Inf values", name="INPUT")
    else:
        raise InputError(f"{p}: unsupported sample type {a.dtype}; use 8/16-bit integers or float", name="INPUT")

    icc = parse_icc(icc_bytes, p) if icc_bytes else None
    profile = icc.description if icc is not None else ("sRGB" if srgb_chunk else None)
    conv: Conversion | None = None
    if icc is None and srgb_chunk:
        conv = Conversion("srgb")
    elif icc is None and ext == ".png" and "gamma" in side.get("info", {}):
        conv, profile = png_gamma_conversion(side["info"])
    if encoding is None and icc is not None:
        conv = plan_conversion(icc, p, bits)

    n_oog = 0
    srgb_codes = False  # the decoded codes are the image's sRGB codes (the JPEG noise model's premise)
    if encoding is not None or conv is None or (conv.kind == "srgb" and bits == "8"):
        # as without a profile: 8-bit sRGB, 16-bit linear, float linear, unless encoding says otherwise
        if bits == "8":
            enc = "srgb8" if encoding != "linear" else "linear8"
        elif bits == "16":
            enc = "srgb16" if encoding == "srgb" else "linear16"
        else:
            enc = "srgb_float" if encoding == "srgb" else "float"
        rgb = _curve(a, v, srgb_to_linear) if enc.startswith("srgb") else v
        srgb_codes = True
    elif conv.kind == "srgb":  # 16-bit or float data that the file says is sRGB-encoded
        enc = {"16": "srgb16", "float": "srgb_float"}[bits]
        rgb = _curve(a, v, srgb_to_linear)
    elif conv.kind == "lcms":  # a LUT-based profile, 8-bit: littleCMS to 8-bit sRGB (clips to sRGB's gamut)
        assert icc is not None and icc_bytes is not None
        enc = "srgb8"
        codes = lcms_to_srgb8(a, icc_bytes, icc, p)
        rgb = _curve(codes, codes / 255.0, srgb_to_linear)
    else:
        assert conv.matrix is not None
        lin = np.stack([_curve(a[..., i], v[..., i], t) for i, t in enumerate(conv.trcs)], axis=-1)
        rgb = lin if conv.identity else lin @ conv.matrix.T
        n_oog = int(np.count_nonzero(np.any((rgb < 0.0) | (rgb > 1.0), axis=2)))
        if bits == "float":
            enc = "float" if conv.linear_trc else "srgb_float"
        else:
            enc = ("linear" if conv.linear_trc else "srgb") + bits

    if coding is not None and not srgb_codes and not coding.unmodelled:
        # the noise is the file's codes', converted here through its profile's curves and matrix (or littleCMS):
        # the model's sRGB gains do not describe it, so the white noise level regularizes (prepare says so)
        coding = replace(coding, unmodelled=f"the file's ICC profile ({profile or 'not sRGB'}) was "
                                     "converted to sRGB, and the model describes the noise of sRGB codes")
    metadata = None
    jpeg_q = chroma = None
    if side:
        info = side["info"]
        out_icc = None
        if icc is not None and encoding is None:
            out_icc = icc_bytes if conv is not None and conv.kind == "srgb" else srgb_profile_bytes()
        text = {str(k): str(val) for k, val in info.items()
                if isinstance(val, str) and ext == ".png" and k not in ("icc_profile", "exif", "dpi", "srgb")}
        dpi = info.get("dpi")
        dpi_t = (float(dpi[0]), float(dpi[1])) if isinstance(dpi, tuple) and len(dpi) == 2 else None
        comment = info.get("comment") if ext in (".jpg", ".jpeg") else None
        if isinstance(comment, str):
            comment = comment.encode("utf-8")
        metadata = ImageMetadata(exif=exif_out, icc_profile=out_icc, text=text, comment=comment or None,
                                 dpi=dpi_t)
        chroma = side.get("sampling")
        jpeg_q = side.get("quantization")
    return Image(rgb=np.ascontiguousarray(rgb), encoding=enc, pixel_mm=pixel_mm, path=p,
                 orientation=orientation, profile=profile, n_out_of_gamut=n_oog, chroma_subsampling=chroma,
                 jpeg_quantization=jpeg_q, metadata=metadata, jpeg=coding)


def _jpeg_coding(a: np.ndarray, side: dict[str, Any]) -> JpegCoding | None:
    """The JPEG's coding from its decoded codes as stored (the block grid starts at their top-left pixel), its tables
    and components; None where the file is not an 8-bit 3-component JPEG with its tables (no model then)."""
    comps, tables = side.get("components"), side.get("quantization")
    rgb_comps = side.get("rgb_components")
    if (a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] == 3 and comps is None and rgb_comps is not None
            and tables and all(t in tables and len(tables[t]) == 64 for t in rgb_comps[0])):
        # coded in RGB: the YCbCr model does not describe it; its tables are kept, marked, so that prepare() says so
        return JpegCoding(tuple(tuple(tuple(float(v) for v in tables[t][8 * i: 8 * i + 8]) for i in range(8))
                                for t in rgb_comps[0]), ((((0.0,) * 8),) * 8,) * 3, rgb_comps[1],
                          unmodelled="the file is coded in RGB (Adobe transform 0 or components R, G, B), not in "
                                     "JFIF's YCbCr, which the model describes")
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3 or comps is None or not tables:
        return None
    try:
        return jpeg_coding(a, tables, comps[0], comps[1])
    except InputError:
        return None  # tables or a size the model does not take (e.g. under 16 px): the white noise model then


def _curve(a: np.ndarray, v: np.ndarray, fn) -> np.ndarray:
    """``fn(v)`` where ``v`` = ``a`` / full scale: through a 256- or 65536-entry table for integer ``a``
    (the same numbers; on a 12 Mpx 8-bit photograph 0.35 s against 4.6 s for the power per sample, measured
    on a shared 2-core machine)."""
    if a.dtype in (np.uint8, np.uint16):
        full = 255.0 if a.dtype == np.uint8 else 65535.0
        table = np.asarray(fn(np.arange(int(full) + 1, dtype=np.float64) / full), dtype=np.float64)
        return table[a]
    return np.asarray(fn(v), dtype=np.float64)


# ------------------------------------------------------------------------------------------------- write
def _check_write_options(ext: str, encoding: str, bits, jpeg_quality, jpeg_subsampling, metadata) -> str:
    """Validate the options; -> the encoding to write."""
    jpeg = ext in (".jpg", ".jpeg")
    if bits is not None:
        if isinstance(bits, bool) or bits not in (8, 16):
            raise InputError(f"bits must be 8 or 16, got {bits!r}", name="bits")
        if jpeg and bits != 8:
            raise InputError("bits=16: JPEG holds 8 bits only; write .png or .tif for 16-bit output", name="bits")
        if encoding in ("float", "srgb_float"):
            raise InputError(f"bits={bits} does not apply to float output (32-bit float TIFF)", name="bits")
    if jpeg_quality is not None:
        if not jpeg:
            raise InputError(f"jpeg_quality applies to .jpg output only, not {ext!r}", name="jpeg_quality")
        if isinstance(jpeg_quality, bool) or not isinstance(jpeg_quality, (int, np.integer)) \
                or not 1 <= int(jpeg_quality) <= 100:
            raise InputError(f"jpeg_quality must be an integer 1..100, got {jpeg_quality!r}", name="jpeg_quality")
    if jpeg_subsampling is not None:
        if not jpeg:
            raise InputError(f"jpeg_subsampling applies to .jpg output only, not {ext!r}", name="jpeg_subsampling")
        if jpeg_subsampling not in JPEG_SUBSAMPLINGS:
            raise InputError(f"jpeg_subsampling must be one of {', '.join(JPEG_SUBSAMPLINGS)}, got "
                             f"{jpeg_subsampling!r}", name="jpeg_subsampling")
    if metadata is not None and not isinstance(metadata, ImageMetadata):
        raise InputError(f"metadata must be an ImageMetadata (Image.metadata), got {type(metadata).__name__}",
                         name="metadata")
    if bits == 16:
        return {"srgb8": "srgb16", "linear8": "linear16"}.get(encoding, encoding)
    if bits == 8:
        if encoding == "linear16":
            raise InputError("bits=8 with linear encoding: 8-bit files are read back as sRGB and 8 linear bits "
                             "band in the shadows; pass encoding='srgb8' (or 'linear8' on purpose)", name="bits")
        return {"srgb16": "srgb8"}.get(encoding, encoding)
    return encoding


def write_image(path: str | os.PathLike, rgb: np.ndarray, *, encoding: str = "linear16",
                pixel_mm: float | None = None, bits: int | None = None, jpeg_quality: int | None = None,
                jpeg_subsampling: str | None = None, metadata: ImageMetadata | None = None) -> WriteReport:
    """Write linear RGB (relative to full scale) to a file.

    Parameters
    ----------
    path : path-like
        ``.tif``/``.tiff`` (tifffile), ``.png`` (OpenCV, 8 or 16 bits) or ``.jpg`` (Pillow).
    rgb : ndarray, shape (H, W, 3)
        Linear values (sRGB primaries); outside [0, 1] they are clipped and counted.
    encoding : str
        ``"linear16"`` (16-bit linear), ``"srgb8"`` (8-bit sRGB), ``"srgb16"`` (16-bit sRGB), ``"linear8"`` or
        ``"float"`` (32-bit float TIFF, unclipped). JPEG output is 8-bit whatever the depth named here.
    pixel_mm : float, optional
        Stored in TIFF resolution tags.
    bits : {8, 16}, optional
        Sample depth for PNG/TIFF, overriding the encoding's (``"srgb8"`` with ``bits=16`` writes 16-bit sRGB).
        8 bits of linear data are refused (pass ``encoding="linear8"`` on purpose).
    jpeg_quality : int 1..100, optional
        JPEG only; default 95 (OpenCV's default, what labrig wrote before).
    jpeg_subsampling : {"4:4:4", "4:2:2", "4:2:0"}, optional
        JPEG only; default ``"4:2:0"``.
    metadata : ImageMetadata, optional
        Written back into PNG and JPEG files: EXIF, the sRGB ICC profile (sRGB-encoded output only), PNG text
        (PNG only), the comment (JPEG only), DPI; TIFF files get the ICC profile only.

    Returns
    -------
    WriteReport

    Notes
    -----
    16-bit sRGB output carries the PNG sRGB chunk or an sRGB ICC profile (TIFF), so that it reads back as sRGB.
    """
    p = os.fspath(path)
    a = np.asarray(rgb, dtype=np.float64)
    if a.ndim != 3 or a.shape[2] != 3:
        raise InputError(f"expected (H, W, 3), got {a.shape}", name="rgb")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{int(np.count_nonzero(~np.isfinite(a)))} NaN/Inf values; nothing written to {p}",
                         name="rgb")
    ext = os.path.splitext(p)[1].lower()
    if ext not in (".tif", ".tiff", ".png", ".jpg", ".jpeg"):
        raise InputError(f"{p}: unsupported file type {ext!r}; use .tif, .png or .jpg", name="OUTPUT")
    encoding = _check_write_options(ext, encoding, bits, jpeg_quality, jpeg_subsampling, metadata)
    n_lo = int(np.count_nonzero(np.any(a < 0, axis=2)))
    n_hi = int(np.count_nonzero(np.any(a > 1, axis=2)))
    if encoding == "float":
        if ext not in (".tif", ".tiff"):
            raise InputError("float output needs a .tif file", name="OUTPUT")
        data = a.astype(np.float32)
        n_lo = n_hi = 0
    else:
        c = np.clip(a, 0.0, 1.0)
        if encoding in ("linear16", "float", "linear8"):
            v = c
        elif encoding in ("srgb8", "srgb16", "srgb_float"):
            v = linear_to_srgb(c)
        else:
            raise InputError(f"unknown encoding {encoding!r}", name="encoding")
        if encoding.endswith("8"):
            data = np.rint(v * 255.0).astype(np.uint8)
        else:
            if ext in (".jpg", ".jpeg"):
                raise InputError("JPEG holds 8 bits only; write .png or .tif for 16-bit output", name="OUTPUT")
            data = np.rint(v * 65535.0).astype(np.uint16)
    srgb_out = encoding.startswith("srgb")
    if ext in (".tif", ".tiff"):
        import tifffile

        kw: dict[str, Any] = {}
        icc = metadata.icc_profile if metadata is not None and srgb_out else None
        if icc is None and encoding == "srgb16":
            icc = srgb_profile_bytes()
        if icc:
            kw["iccprofile"] = icc
        if pixel_mm is not None and pixel_mm > 0:
            kw.update(resolution=(10.0 / pixel_mm, 10.0 / pixel_mm), resolutionunit="CENTIMETER")
        tifffile.imwrite(p, data, photometric="rgb", **kw)
    elif ext == ".png":
        import cv2

        if not cv2.imwrite(p, np.ascontiguousarray(data[..., ::-1])):
            raise InputError(f"{p}: OpenCV could not write the file (check the folder exists)", name="OUTPUT")
        png_add_chunks(p, png_metadata_chunks(metadata, srgb_out, data.dtype == np.uint16))
    else:
        PILImage = _need_pillow(p)
        opts: dict[str, Any] = {"quality": 95 if jpeg_quality is None else int(jpeg_quality),
                                "subsampling": jpeg_subsampling or "4:2:0"}
        if metadata is not None:
            if metadata.exif:
                opts["exif"] = metadata.exif
            if metadata.icc_profile and srgb_out:
                opts["icc_profile"] = metadata.icc_profile
            if metadata.comment:
                opts["comment"] = metadata.comment
            if metadata.dpi is not None:
                opts["dpi"] = metadata.dpi
        try:
            PILImage.fromarray(np.ascontiguousarray(data)).save(p, "JPEG", **opts)
        except OSError as err:
            raise InputError(f"{p}: the JPEG could not be written ({err}); check the folder exists",
                             name="OUTPUT") from None
    return WriteReport(path=p, n_below_zero=n_lo, n_above_one=n_hi)
