"""Reading and writing RGB images for the translucency tools: linear 16-bit TIFF/PNG and 8-bit sRGB, as users have them.

Values inside labrig are linear RGB with sRGB primaries relative to the file's full scale (0..1), colour
order RGB (OpenCV's BGR stays in this module). OpenCV decodes the pixels of PNG and JPEG files, tifffile those
of TIFF files; Pillow reads what OpenCV's decoder drops (docs/images.md):

- the EXIF Orientation tag (all eight values) is applied, so ``Image.rgb`` is upright as a viewer shows it;
- an embedded ICC profile decides the encoding: sRGB (or none) decodes as before; any other RGB matrix/TRC
  profile (Display P3, Adobe RGB (1998), ProPhoto, a linear profile...) is converted through the ICC
  profile connection space to linear sRGB, keeping values outside [0, 1] that lie outside sRGB's gamut;
  a profile labrig cannot convert (LUT-based, CMYK, grey, Lab) is refused with an InputError;
- JPEG chroma subsampling and quantization tables are recorded (the noise model needs them);
- EXIF (Orientation reset to 1), PNG text, the JPEG comment and DPI are kept in ``Image.metadata`` for
  ``write_image`` to write back.

Without a profile, 8-bit files are taken as sRGB-encoded and linearized with the IEC 61966-2-1 transfer
function on the way in, re-encoded on the way out; 16-bit files are taken as linear (camera data, as labrig
writes them) unless ``encoding="srgb"`` is given or the file says it is sRGB (an ICC profile, a PNG sRGB
chunk). Out-of-range values are clipped on writing, and the count of clipped pixels is returned, never hidden.

The pixel scale (mm) is read from and written to TIFF resolution tags (ResolutionUnit centimetre) where
present. A photograph's DPI is a print size, not a scale on the skin: it is kept as metadata, never used as
the pixel scale.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from labrig.errors import InputError

__all__ = ["Image", "ImageMetadata", "WriteReport", "srgb_to_linear", "linear_to_srgb", "read_image",
           "write_image", "JPEG_SUBSAMPLINGS", "SRGB_PRIMARIES", "D65_XY", "D50_XYZ", "primaries_matrix",
           "bradford"]

JPEG_SUBSAMPLINGS = ("4:4:4", "4:2:2", "4:2:0")
#: sRGB primaries (x, y) for R, G, B and its white point, IEC 61966-2-1:1999 (docs/images.md).
SRGB_PRIMARIES = ((0.64, 0.33), (0.30, 0.60), (0.15, 0.06))
D65_XY = (0.3127, 0.3290)
#: The ICC profile connection space's illuminant (D50), ICC.1:2010, the header's PCS illuminant field (docs/images.md).
D50_XYZ = (0.9642, 1.0, 0.8249)
# Bradford cone response matrix, ICC.1:2010 Annex E (docs/images.md).
_BRADFORD = np.array([[0.8951, 0.2664, -0.1614], [-0.7502, 1.7135, 0.0367], [0.0389, -0.0685, 1.0296]])
# A profile whose colourants and curves lie this close to sRGB's is sRGB (HP's, littleCMS's, camera makers'
# sRGB profiles differ by <= 2e-4 in the matrix; curve tables by < 1e-3 in linear value).
_SRGB_MATRIX_TOL = 2e-3
_SRGB_TRC_TOL = 2e-3
_ORIENTATION_TAG = 0x0112


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 decoding: ``v/12.92`` for ``v <= 0.04045`` else ``((v + 0.055)/1.055)^2.4``; v in [0, 1]."""
    v = np.asarray(v, dtype=np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((np.maximum(v, 0.04045) + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 encoding: ``12.92 x`` for ``x <= 0.0031308`` else ``1.055 x^(1/2.4) - 0.055``."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.maximum(x, 0.0031308) ** (1 / 2.4) - 0.055)


def primaries_matrix(primaries, white_xy) -> np.ndarray:
    """RGB -> XYZ matrix (columns: the primaries' XYZ, scaled so that RGB (1, 1, 1) gives the white with Y = 1).

    The standard construction from chromaticities (SMPTE RP 177-1993; docs/images.md)."""
    xyz = np.array([[x / y, 1.0, (1.0 - x - y) / y] for x, y in primaries]).T
    wx, wy = white_xy
    w = np.array([wx / wy, 1.0, (1.0 - wx - wy) / wy])
    return xyz * np.linalg.solve(xyz, w)


def bradford(src_white_xyz, dst_white_xyz) -> np.ndarray:
    """Bradford chromatic adaptation matrix src -> dst white (ICC.1:2010 Annex E; docs/images.md)."""
    s = _BRADFORD @ np.asarray(src_white_xyz, dtype=np.float64)
    d = _BRADFORD @ np.asarray(dst_white_xyz, dtype=np.float64)
    return np.linalg.inv(_BRADFORD) @ np.diag(d / s) @ _BRADFORD


def _xy_to_xyz(xy) -> np.ndarray:
    x, y = xy
    return np.array([x / y, 1.0, (1.0 - x - y) / y])


_SRGB_TO_XYZ_D65 = primaries_matrix(SRGB_PRIMARIES, D65_XY)
# sRGB's colourants as an ICC profile holds them: adapted to the PCS's D50 by Bradford (ICC.1:2010 Annex E).
_SRGB_TO_XYZ_D50 = bradford(_xy_to_xyz(D65_XY), D50_XYZ) @ _SRGB_TO_XYZ_D65


@dataclass(frozen=True)
class ImageMetadata:
    """What a file carried that should be written back with the edited pixels.

    Attributes
    ----------
    exif : bytes or None
        The EXIF block (``Exif\\0\\0`` + TIFF structure, Pillow's form) with Orientation reset to 1, since the
        pixels are now upright, and the pixel dimensions swapped where the orientation swapped them.
    icc_profile : bytes or None
        The ICC profile of the output when it is written sRGB-encoded: the file's own bytes where its profile
        was sRGB, littleCMS's sRGB profile where another profile was converted to sRGB, None where the file
        had none (untagged stays untagged). Never written into linear files.
    text : dict
        PNG text chunks (tEXt, zTXt, iTXt found before the image data), key -> text.
    comment : bytes or None
        The JPEG comment (COM segment).
    dpi : (float, float) or None
        The print resolution the file declared (JFIF density, PNG pHYs in pixels per metre, TIFF resolution).
    """

    exif: bytes | None = None
    icc_profile: bytes | None = None
    text: dict[str, str] = field(default_factory=dict)
    comment: bytes | None = None
    dpi: tuple[float, float] | None = None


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


def _orient(a: np.ndarray, orientation: int) -> np.ndarray:
    """Stored pixels -> upright, for the EXIF/TIFF Orientation value (TIFF 6.0, tag 274; CIPA DC-008 EXIF 2.32).

    The value says where the stored 0th row and 0th column lie: 2 mirrored left-right, 3 rotated 180 degrees,
    4 mirrored top-bottom, 5 transposed, 6 to be turned 90 degrees clockwise, 7 transversed, 8 to be turned
    90 degrees counter-clockwise."""
    if orientation == 2:
        a = a[:, ::-1]
    elif orientation == 3:
        a = a[::-1, ::-1]
    elif orientation == 4:
        a = a[::-1, :]
    elif orientation == 5:
        a = a.swapaxes(0, 1)
    elif orientation == 6:
        a = np.rot90(a, k=-1)
    elif orientation == 7:
        a = a.swapaxes(0, 1)[::-1, ::-1]
    elif orientation == 8:
        a = np.rot90(a, k=1)
    return a


# ---------------------------------------------------------------------------------------------------- ICC
@dataclass(frozen=True)
class _Icc:
    description: str
    colour_space: str
    pcs: str
    tags: dict[str, tuple[str, bytes]]  # signature -> (type signature, tag data)

    @property
    def has_matrix_trc(self) -> bool:
        return all(t in self.tags for t in ("rXYZ", "gXYZ", "bXYZ", "rTRC", "gTRC", "bTRC"))

    @property
    def has_lut(self) -> bool:
        return any(t in self.tags for t in ("A2B0", "A2B1", "A2B2", "D2B0", "D2B1"))


def _icc_text(typ: str, data: bytes) -> str:
    if typ == "desc" and len(data) >= 12:  # ICC v2 textDescriptionType: count, ASCII
        n = struct.unpack(">I", data[8:12])[0]
        return data[12:12 + n].split(b"\0")[0].decode("latin-1")
    if typ == "mluc" and len(data) >= 16:  # ICC v4 multiLocalizedUnicodeType: the first record, UTF-16BE
        n, size = struct.unpack(">II", data[8:16])
        if n >= 1 and size >= 12 and len(data) >= 28:
            ln, off = struct.unpack(">II", data[20:28])
            return data[off:off + ln].decode("utf-16-be", errors="replace").rstrip("\0")
    if typ == "text":
        return data[8:].split(b"\0")[0].decode("latin-1")
    return ""


def _parse_icc(data: bytes, path: str) -> _Icc:
    """The header, tag table and description of an ICC profile (ICC.1:2010: header, tag table, textDescription/multiLocalizedUnicode)."""
    if len(data) < 132 or data[36:40] != b"acsp":
        raise InputError(f"{path}: its embedded ICC profile is damaged (no 'acsp' signature); convert the image "
                         "to sRGB and save it again", name="INPUT")
    colour_space = data[16:20].decode("latin-1").strip()
    pcs = data[20:24].decode("latin-1").strip()
    n = struct.unpack(">I", data[128:132])[0]
    tags: dict[str, tuple[str, bytes]] = {}
    for i in range(min(n, (len(data) - 132) // 12)):
        sig, off, size = struct.unpack(">4sII", data[132 + 12 * i:144 + 12 * i])
        if off + size <= len(data) and size >= 8:
            body = data[off:off + size]
            tags[sig.decode("latin-1")] = (body[:4].decode("latin-1"), body)
    desc = ""
    if "desc" in tags:
        desc = _icc_text(*tags["desc"])
    return _Icc(description=desc or "(no description)", colour_space=colour_space, pcs=pcs, tags=tags)


def _s15(b: bytes) -> float:
    return struct.unpack(">i", b)[0] / 65536.0


def _icc_xyz(icc: _Icc, sig: str) -> np.ndarray:
    typ, d = icc.tags[sig]
    if typ != "XYZ " or len(d) < 20:
        raise ValueError(f"tag {sig} is not an XYZType")
    return np.array([_s15(d[8:12]), _s15(d[12:16]), _s15(d[16:20])])


def _icc_matrix(icc: _Icc) -> np.ndarray:
    """RGB -> PCS XYZ (D50) from the colourant tags (the ICC matrix/TRC model: XYZ = [rXYZ gXYZ bXYZ] * linear)."""
    return np.column_stack([_icc_xyz(icc, s) for s in ("rXYZ", "gXYZ", "bXYZ")])


def _icc_trc(icc: _Icc, sig: str):
    """A tone curve as a function of encoded values in [0, 1] -> linear (ICC.1:2010 curveType and
    parametricCurveType, its five function types)."""
    typ, d = icc.tags[sig]
    if typ == "curv":
        n = struct.unpack(">I", d[8:12])[0]
        if n == 0:
            return lambda v: v
        if n == 1:
            g = struct.unpack(">H", d[12:14])[0] / 256.0  # u8Fixed8Number
            return lambda v: np.power(np.maximum(v, 0.0), g)
        table = np.frombuffer(d[12:12 + 2 * n], dtype=">u2").astype(np.float64) / 65535.0
        if table.size != n:
            raise ValueError(f"tag {sig}: truncated curve")
        grid = np.linspace(0.0, 1.0, n)
        return lambda v: np.interp(v, grid, table)
    if typ == "para":
        ftype = struct.unpack(">H", d[8:10])[0]
        nparams = {0: 1, 1: 3, 2: 4, 3: 5, 4: 7}.get(ftype)
        if nparams is None or len(d) < 12 + 4 * nparams:
            raise ValueError(f"tag {sig}: parametric curve type {ftype} unknown")
        p = [_s15(d[12 + 4 * i:16 + 4 * i]) for i in range(nparams)]
        g = p[0]
        a, b = (p + [1.0, 0.0])[1:3]
        if ftype == 0:
            return lambda v: np.power(np.maximum(v, 0.0), g)
        if ftype == 1:  # Y = (aX+b)^g for X >= -b/a, else 0
            return lambda v: np.where(v >= -b / a, np.power(np.maximum(a * v + b, 0.0), g), 0.0)
        if ftype == 2:  # Y = (aX+b)^g + c for X >= -b/a, else c
            c2 = p[3]
            return lambda v: np.where(v >= -b / a, np.power(np.maximum(a * v + b, 0.0), g) + c2, c2)
        if ftype == 3:  # Y = (aX+b)^g for X >= d, else cX
            c3, d3 = p[3], p[4]
            return lambda v: np.where(v >= d3, np.power(np.maximum(a * v + b, 0.0), g), c3 * v)
        c4, d4, e4, f4 = p[3], p[4], p[5], p[6]  # type 4: Y = (aX+b)^g + e for X >= d, else cX + f
        return lambda v: np.where(v >= d4, np.power(np.maximum(a * v + b, 0.0), g) + e4, c4 * v + f4)
    raise ValueError(f"tag {sig} has the unsupported type {typ!r}")


def _refuse_profile(path: str, icc: _Icc, why: str) -> InputError:
    return InputError(f"{path}: its embedded ICC profile {icc.description!r} {why}; labrig converts sRGB and "
                      "RGB matrix/TRC profiles (Display P3, Adobe RGB (1998), ...) only. Convert the image to "
                      "sRGB first (e.g. ImageMagick: magick IN -profile sRGB.icc OUT.png, or export as sRGB "
                      "from the editor), or pass encoding='srgb'/'linear' to take its numbers as they are",
                      name="INPUT")


@dataclass(frozen=True)
class _Conversion:
    """How to turn a file's code values (0..1) into linear sRGB."""

    kind: str  # "srgb" (as without a profile), "matrix" (ICC matrix/TRC)
    linear_trc: bool = False
    trcs: tuple = ()
    matrix: np.ndarray | None = None  # profile RGB -> linear sRGB
    identity: bool = False  # sRGB primaries: no matrix product (a linear sRGB file reads back exactly)


def _plan_conversion(icc: _Icc, path: str, bits: str) -> _Conversion:
    if icc.colour_space != "RGB":
        raise _refuse_profile(path, icc, f"describes {icc.colour_space!r} data, not RGB")
    if icc.pcs not in ("XYZ", "Lab"):
        raise _refuse_profile(path, icc, f"has the connection space {icc.pcs!r}")
    if icc.has_lut:
        if bits == "8":
            return _Conversion("lcms")
        raise _refuse_profile(path, icc, f"is LUT-based (A2B tags), which labrig evaluates (through littleCMS) "
                                         f"for 8-bit images only, and this one has {bits}-bit samples")
    if not icc.has_matrix_trc:
        raise _refuse_profile(path, icc, "has neither colourant nor tone-curve tags")
    try:
        m = _icc_matrix(icc)
        trcs = tuple(_icc_trc(icc, s) for s in ("rTRC", "gTRC", "bTRC"))
    except (ValueError, struct.error) as err:
        raise _refuse_profile(path, icc, f"cannot be read ({err})") from None
    if abs(np.linalg.det(m)) < 1e-6:
        raise _refuse_profile(path, icc, "has colourants that do not span a colour space")
    return _matrix_conversion(m, trcs, _SRGB_TO_XYZ_D50)


def _matrix_conversion(m: np.ndarray, trcs: tuple, srgb_m: np.ndarray) -> _Conversion:
    """RGB -> XYZ matrix ``m`` and tone curves -> how to reach linear sRGB (``srgb_m``: sRGB's matrix to the
    same XYZ)."""
    grid = np.linspace(0.0, 1.0, 1025)
    curves = [np.asarray(t(grid), dtype=np.float64) for t in trcs]
    srgb_primaries = bool(np.max(np.abs(m - srgb_m)) <= _SRGB_MATRIX_TOL)
    if srgb_primaries and all(np.max(np.abs(c - srgb_to_linear(grid))) <= _SRGB_TRC_TOL for c in curves):
        return _Conversion("srgb")
    linear = all(np.max(np.abs(c - grid)) <= 1e-4 for c in curves)
    # Relative colorimetric through the PCS (the ICC matrix/TRC model): linear sRGB = M_sRGB^-1 * M_profile * lin
    conv = np.linalg.solve(srgb_m, m)
    return _Conversion("matrix", linear_trc=linear, trcs=trcs, matrix=conv, identity=srgb_primaries)


def _png_gamma_conversion(info: dict) -> tuple[_Conversion | None, str | None]:
    """A PNG with gAMA (and perhaps cHRM) but neither iCCP nor sRGB (PNG specification, W3C: gAMA, cHRM).

    gAMA within 1 % of 1/2.2 with sRGB's chromaticities (or none) is what writers put beside sRGB data: read
    as sRGB, as without it. Other values: the power law sample = linear^gamma, and cHRM's primaries."""
    try:
        g = float(info["gamma"])
    except (TypeError, ValueError):
        return None, None
    chrm = info.get("chromaticity")
    prims = SRGB_PRIMARIES
    white = D65_XY
    if isinstance(chrm, tuple) and len(chrm) == 8 and all(float(c) > 0 for c in chrm[1::2]):
        white = (float(chrm[0]), float(chrm[1]))
        prims = ((float(chrm[2]), float(chrm[3])), (float(chrm[4]), float(chrm[5])), (float(chrm[6]), float(chrm[7])))
    srgb_like = max(abs(a - b) for pa, pb in zip(prims + (white,), SRGB_PRIMARIES + (D65_XY,), strict=True)
                    for a, b in zip(pa, pb, strict=True)) <= 0.01
    label = f"PNG gAMA {g:.5f}" + ("" if chrm is None else " cHRM")
    if not g > 0:
        return None, None
    if srgb_like and abs(g * 2.2 - 1.0) <= 0.01:
        return _Conversion("srgb"), label
    trc = (lambda v: v) if abs(g - 1.0) < 1e-4 else (lambda v: np.power(np.maximum(v, 0.0), 1.0 / g))
    # the file's XYZ, adapted from its white to D65 by Bradford, against sRGB's D65 matrix
    m = bradford(_xy_to_xyz(white), _xy_to_xyz(D65_XY)) @ primaries_matrix(prims, white)
    return _matrix_conversion(m, (trc, trc, trc), _SRGB_TO_XYZ_D65), label


def _lcms_to_srgb8(a: np.ndarray, icc_bytes: bytes, icc: _Icc, path: str) -> np.ndarray:
    """8-bit RGB through littleCMS (relative colorimetric, as the matrix path) to 8-bit sRGB codes."""
    from PIL import Image as PILImage
    from PIL import ImageCms

    # littleCMS's default 8-bit transform interpolates a precomputed grid: up to 7 codes off near black
    # (measured on a P3 LUT profile); NOOPTIMIZE evaluates the profile per colour (within 1 code), so only the
    # distinct colours go through it
    packed = (a[..., 0].astype(np.uint32) << 16) | (a[..., 1].astype(np.uint32) << 8) | a[..., 2]
    colours, inverse = np.unique(packed.ravel(), return_inverse=True)
    row = np.stack([(colours >> 16) & 255, (colours >> 8) & 255, colours & 255], axis=-1).astype(np.uint8)
    try:
        src = ImageCms.ImageCmsProfile(io.BytesIO(icc_bytes))
        dst = ImageCms.ImageCmsProfile(ImageCms.createProfile("sRGB"))
        t = ImageCms.buildTransform(src, dst, "RGB", "RGB", renderingIntent=ImageCms.Intent.RELATIVE_COLORIMETRIC,
                                    flags=ImageCms.Flags.NOOPTIMIZE)
        out = ImageCms.applyTransform(PILImage.fromarray(row[None, :, :]), t)
    except (ImageCms.PyCMSError, OSError, ValueError) as err:
        raise _refuse_profile(path, icc, f"is LUT-based and littleCMS cannot use it ({err})") from None
    assert out is not None
    mapped = np.asarray(out, dtype=np.uint8)[0]
    return mapped[inverse].reshape(a.shape)


def _srgb_profile_bytes() -> bytes:
    from PIL import ImageCms

    return ImageCms.ImageCmsProfile(ImageCms.createProfile("sRGB")).tobytes()


# -------------------------------------------------------------------------------------------------- read
def _need_pillow(p: str):
    try:
        from PIL import Image as PILImage
    except ImportError:
        raise InputError(f"{p}: reading PNG/JPEG files needs Pillow (EXIF orientation, ICC profiles); install "
                         "labrig[rig]", name="INPUT") from None
    return PILImage


def _sampling(im) -> str | None:
    from PIL import JpegImagePlugin

    s = JpegImagePlugin.get_sampling(im)
    if s in (0, 1, 2):
        return JPEG_SUBSAMPLINGS[s]
    layers = getattr(im, "layer", None)
    if layers and len(layers) >= 3:
        h, v = layers[0][1], layers[0][2]
        if all(lay[1] == layers[1][1] and lay[2] == layers[1][2] for lay in layers[1:3]) and layers[1][1]:
            return f"{h // layers[1][1]}x{v // layers[1][2]}"
    return None


def _load_exif(raw: bytes | None):
    """Pillow's Exif from the raw block as Pillow's info holds it; None where absent or unreadable."""
    if not raw:
        return None
    from PIL import Image as PILImage

    ex = PILImage.Exif()
    try:
        ex.load(raw)
    except (SyntaxError, ValueError, struct.error, OSError, KeyError, IndexError, TypeError):
        return None  # unreadable EXIF: nothing to keep, no orientation known
    return ex


def _exif_orientation(ex) -> int:
    try:
        o = int(ex.get(_ORIENTATION_TAG, 1)) if ex is not None else 1
    except (TypeError, ValueError):
        return 1
    return o if 1 <= o <= 8 else 1


def _exif_upright(ex, upright_hw: tuple[int, int]) -> bytes | None:
    """EXIF bytes with Orientation = 1 and the Exif IFD's pixel dimensions set to the upright size."""
    if ex is None:
        return None
    if _ORIENTATION_TAG in ex:
        ex[_ORIENTATION_TAG] = 1
    try:
        sub = ex.get_ifd(0x8769)  # Exif IFD: PixelXDimension (0xA002), PixelYDimension (0xA003)
        if 0xA002 in sub or 0xA003 in sub:
            sub[0xA002], sub[0xA003] = int(upright_hw[1]), int(upright_hw[0])
    except (KeyError, ValueError, TypeError):
        pass
    try:
        return bytes(ex.tobytes())
    except (ValueError, struct.error, TypeError):
        return None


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
                out["sampling"] = _sampling(im)
                q = getattr(im, "quantization", None)
                out["quantization"] = ({int(k): tuple(int(x) for x in v) for k, v in q.items()} if q else None)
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
                pixel_mm = _tiff_pixel_mm(page)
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

    exif = _load_exif(side["info"].get("exif")) if side else None
    if side:
        orientation = _exif_orientation(exif)
    orientation = orientation if 1 <= orientation <= 8 else 1
    a = np.ascontiguousarray(_orient(a, orientation))
    exif_out = _exif_upright(exif, a.shape[:2])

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

    icc = _parse_icc(icc_bytes, p) if icc_bytes else None
    profile = icc.description if icc is not None else ("sRGB" if srgb_chunk else None)
    conv: _Conversion | None = None
    if icc is None and srgb_chunk:
        conv = _Conversion("srgb")
    elif icc is None and ext == ".png" and "gamma" in side.get("info", {}):
        conv, profile = _png_gamma_conversion(side["info"])
    if encoding is None and icc is not None:
        conv = _plan_conversion(icc, p, bits)

    n_oog = 0
    if encoding is not None or conv is None or (conv.kind == "srgb" and bits == "8"):
        # as without a profile: 8-bit sRGB, 16-bit linear, float linear, unless encoding says otherwise
        if bits == "8":
            enc = "srgb8" if encoding != "linear" else "linear8"
        elif bits == "16":
            enc = "srgb16" if encoding == "srgb" else "linear16"
        else:
            enc = "srgb_float" if encoding == "srgb" else "float"
        rgb = _curve(a, v, srgb_to_linear) if enc.startswith("srgb") else v
    elif conv.kind == "srgb":  # 16-bit or float data that the file says is sRGB-encoded
        enc = {"16": "srgb16", "float": "srgb_float"}[bits]
        rgb = _curve(a, v, srgb_to_linear)
    elif conv.kind == "lcms":  # a LUT-based profile, 8-bit: littleCMS to 8-bit sRGB (clips to sRGB's gamut)
        assert icc is not None and icc_bytes is not None
        enc = "srgb8"
        codes = _lcms_to_srgb8(a, icc_bytes, icc, p)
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

    metadata = None
    jpeg_q = chroma = None
    if side:
        info = side["info"]
        out_icc = None
        if icc is not None and encoding is None:
            out_icc = icc_bytes if conv is not None and conv.kind == "srgb" else _srgb_profile_bytes()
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
                 jpeg_quantization=jpeg_q, metadata=metadata)


def _curve(a: np.ndarray, v: np.ndarray, fn) -> np.ndarray:
    """``fn(v)`` where ``v`` = ``a`` / full scale: through a 256- or 65536-entry table for integer ``a``
    (the same numbers; on a 12 Mpx 8-bit photograph 0.35 s against 4.6 s for the power per sample, measured
    on a shared 2-core machine)."""
    if a.dtype in (np.uint8, np.uint16):
        full = 255.0 if a.dtype == np.uint8 else 65535.0
        table = np.asarray(fn(np.arange(int(full) + 1, dtype=np.float64) / full), dtype=np.float64)
        return table[a]
    return np.asarray(fn(v), dtype=np.float64)


def _tiff_pixel_mm(page) -> float | None:
    tags = page.tags
    if "XResolution" not in tags or "ResolutionUnit" not in tags:
        return None
    num, den = tags["XResolution"].value
    unit = int(tags["ResolutionUnit"].value)
    if num <= 0 or den <= 0:
        return None
    per_unit = num / den  # pixels per unit
    mm_per_unit = {2: 25.4, 3: 10.0}.get(unit)
    return None if mm_per_unit is None else mm_per_unit / per_unit


# ------------------------------------------------------------------------------------------------- write
def _png_chunk(kind: bytes, data: bytes) -> bytes:
    """A PNG chunk: length, type, data, CRC-32 over type and data (PNG specification, W3C: chunk layout)."""
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def _png_add_chunks(p: str, chunks: list[bytes]) -> None:
    """Insert ancillary chunks right after IHDR (before IDAT, as iCCP, sRGB, pHYs and eXIf must be)."""
    if not chunks:
        return
    with open(p, "rb") as fh:
        data = fh.read()
    n = struct.unpack(">I", data[8:12])[0]
    cut = 8 + 12 + n  # signature + IHDR
    with open(p, "wb") as fh:
        fh.write(data[:cut] + b"".join(chunks) + data[cut:])


def _png_metadata_chunks(md: ImageMetadata | None, srgb: bool, bits16: bool) -> list[bytes]:
    chunks = []
    icc = md.icc_profile if md is not None and srgb else None
    if icc:
        chunks.append(_png_chunk(b"iCCP", b"ICC profile\0\0" + zlib.compress(icc)))
    elif srgb and bits16:
        # a 16-bit file is read back as linear unless it says it is sRGB: the sRGB chunk (intent 0, perceptual)
        chunks.append(_png_chunk(b"sRGB", b"\0"))
    if md is None:
        return chunks
    if md.dpi is not None:
        ppm = [max(1, int(round(d / 0.0254))) for d in md.dpi]
        chunks.append(_png_chunk(b"pHYs", struct.pack(">IIB", ppm[0], ppm[1], 1)))
    if md.exif:
        ex = md.exif[6:] if md.exif.startswith(b"Exif\0\0") else md.exif
        chunks.append(_png_chunk(b"eXIf", ex))
    for k, val in md.text.items():
        key = k.encode("latin-1", errors="replace")[:79]
        try:
            chunks.append(_png_chunk(b"tEXt", key + b"\0" + val.encode("latin-1")))
        except UnicodeEncodeError:  # iTXt: keyword, no compression, empty language and translated keyword
            chunks.append(_png_chunk(b"iTXt", key + b"\0\0\0\0\0" + val.encode("utf-8")))
    return chunks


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
            icc = _srgb_profile_bytes()
        if icc:
            kw["iccprofile"] = icc
        if pixel_mm is not None and pixel_mm > 0:
            kw.update(resolution=(10.0 / pixel_mm, 10.0 / pixel_mm), resolutionunit="CENTIMETER")
        tifffile.imwrite(p, data, photometric="rgb", **kw)
    elif ext == ".png":
        import cv2

        if not cv2.imwrite(p, np.ascontiguousarray(data[..., ::-1])):
            raise InputError(f"{p}: OpenCV could not write the file (check the folder exists)", name="OUTPUT")
        _png_add_chunks(p, _png_metadata_chunks(metadata, srgb_out, data.dtype == np.uint16))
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
