"""Metadata for :mod:`labrig.imageio`: what a file carries besides its pixels (EXIF and its Orientation, JPEG
chroma subsampling, TIFF resolution, PNG text, DPI), read so that it is kept, and written back as PNG chunks."""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field

import numpy as np

JPEG_SUBSAMPLINGS = ("4:4:4", "4:2:2", "4:2:0")
ORIENTATION_TAG = 0x0112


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


def orient(a: np.ndarray, orientation: int) -> np.ndarray:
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


def jpeg_sampling(im) -> str | None:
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


def jpeg_colour_transform(im) -> str:
    """The colour space a 3-component JPEG is coded in, "YCbCr" or "RGB", by the rule libjpeg applies when it decodes
    (jdapimin.c, default_decompress_parms): a JFIF marker means YCbCr; else an Adobe APP14 marker's transform flag
    (0: none, the components are R, G, B; 1: YCbCr); else component ids 'R', 'G', 'B' (82, 71, 66) mean RGB; else
    YCbCr. Pillow can write RGB-coded files (``keep_rgb=True``: Adobe transform 0, ids R, G, B)."""
    info = getattr(im, "info", {}) or {}
    if "jfif" in info:
        return "YCbCr"
    if "adobe" in info:
        return "RGB" if info.get("adobe_transform") == 0 else "YCbCr"
    layers = getattr(im, "layer", None) or []
    if [lay[0] for lay in layers[:3]] == [82, 71, 66]:
        return "RGB"
    return "YCbCr"


def jpeg_components(im, *, any_colour: bool = False) -> tuple[tuple[int, int, int], tuple[int, int]] | None:
    """A 3-component JPEG's quantization table number per component (Y, Cb, Cr) and its chroma reduction factors
    (rows, columns) of the luma grid, from the frame header as Pillow reads it (``layer``: id, horizontal and
    vertical sampling factor, table number; ITU-T T.81 B.2.2); None for other layouts and for a file coded in RGB
    (:func:`jpeg_colour_transform`), whose noise the YCbCr model would misstate (``any_colour``: its layout
    whatever the colour space)."""
    layers = getattr(im, "layer", None)
    if not layers or len(layers) != 3:
        return None
    try:
        (_, hy, vy, ty), (_, hb, vb, tb), (_, hr, vr, tr) = layers
    except (TypeError, ValueError):
        return None
    if not any_colour and jpeg_colour_transform(im) != "YCbCr":
        return None  # coded in RGB: the YCbCr model (matrix, chroma planes) does not describe its noise
    if (hb, vb) != (hr, vr) or not hb or not vb or hy % hb or vy % vb:
        return None
    fy, fx = vy // vb, hy // hb
    if fy not in (1, 2) or fx not in (1, 2):
        return None
    return (int(ty), int(tb), int(tr)), (int(fy), int(fx))


def load_exif(raw: bytes | None):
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


def exif_orientation(ex) -> int:
    try:
        o = int(ex.get(ORIENTATION_TAG, 1)) if ex is not None else 1
    except (TypeError, ValueError):
        return 1
    return o if 1 <= o <= 8 else 1


def exif_upright(ex, upright_hw: tuple[int, int]) -> bytes | None:
    """EXIF bytes with Orientation = 1 and the Exif IFD's pixel dimensions set to the upright size."""
    if ex is None:
        return None
    if ORIENTATION_TAG in ex:
        ex[ORIENTATION_TAG] = 1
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


def tiff_pixel_mm(page) -> float | None:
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


def png_chunk(kind: bytes, data: bytes) -> bytes:
    """A PNG chunk: length, type, data, CRC-32 over type and data (PNG specification, W3C: chunk layout)."""
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_add_chunks(p: str, chunks: list[bytes]) -> None:
    """Insert ancillary chunks right after IHDR (before IDAT, as iCCP, sRGB, pHYs and eXIf must be)."""
    if not chunks:
        return
    with open(p, "rb") as fh:
        data = fh.read()
    n = struct.unpack(">I", data[8:12])[0]
    cut = 8 + 12 + n  # signature + IHDR
    with open(p, "wb") as fh:
        fh.write(data[:cut] + b"".join(chunks) + data[cut:])


def png_metadata_chunks(md: ImageMetadata | None, srgb: bool, bits16: bool) -> list[bytes]:
    chunks = []
    icc = md.icc_profile if md is not None and srgb else None
    if icc:
        chunks.append(png_chunk(b"iCCP", b"ICC profile\0\0" + zlib.compress(icc)))
    elif srgb and bits16:
        # a 16-bit file is read back as linear unless it says it is sRGB: the sRGB chunk (intent 0, perceptual)
        chunks.append(png_chunk(b"sRGB", b"\0"))
    if md is None:
        return chunks
    if md.dpi is not None:
        ppm = [max(1, int(round(d / 0.0254))) for d in md.dpi]
        chunks.append(png_chunk(b"pHYs", struct.pack(">IIB", ppm[0], ppm[1], 1)))
    if md.exif:
        ex = md.exif[6:] if md.exif.startswith(b"Exif\0\0") else md.exif
        chunks.append(png_chunk(b"eXIf", ex))
    for k, val in md.text.items():
        key = k.encode("latin-1", errors="replace")[:79]
        try:
            chunks.append(png_chunk(b"tEXt", key + b"\0" + val.encode("latin-1")))
        except UnicodeEncodeError:  # iTXt: keyword, no compression, empty language and translated keyword
            chunks.append(png_chunk(b"iTXt", key + b"\0\0\0\0\0" + val.encode("utf-8")))
    return chunks
