"""Colour for :mod:`labrig.imageio`: the sRGB transfer function, primaries and chromatic adaptation, and the
embedded ICC profiles (and PNG gAMA/cHRM) a file may carry: parsed, and turned into a conversion of its code
values to linear sRGB (matrix/TRC profiles here, LUT profiles of 8-bit files through littleCMS), or refused."""

from __future__ import annotations

import io
import struct
from dataclasses import dataclass

import numpy as np

from labrig.errors import InputError

#: sRGB primaries (x, y) for R, G, B and its white point, IEC 61966-2-1:1999 (docs/images.md).
SRGB_PRIMARIES = ((0.64, 0.33), (0.30, 0.60), (0.15, 0.06))
D65_XY = (0.3127, 0.3290)
#: The ICC profile connection space's illuminant (D50), ICC.1:2010, the header's PCS illuminant field (docs/images.md).
D50_XYZ = (0.9642, 1.0, 0.8249)
# Bradford cone response matrix, ICC.1:2010 Annex E (docs/images.md).
BRADFORD = np.array([[0.8951, 0.2664, -0.1614], [-0.7502, 1.7135, 0.0367], [0.0389, -0.0685, 1.0296]])
# A profile whose colourants and curves lie this close to sRGB's is sRGB (HP's, littleCMS's, camera makers'
# sRGB profiles differ by <= 2e-4 in the matrix; curve tables by < 1e-3 in linear value).
SRGB_MATRIX_TOL = 2e-3
SRGB_TRC_TOL = 2e-3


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
    s = BRADFORD @ np.asarray(src_white_xyz, dtype=np.float64)
    d = BRADFORD @ np.asarray(dst_white_xyz, dtype=np.float64)
    return np.linalg.inv(BRADFORD) @ np.diag(d / s) @ BRADFORD


def xy_to_xyz(xy) -> np.ndarray:
    x, y = xy
    return np.array([x / y, 1.0, (1.0 - x - y) / y])


SRGB_TO_XYZ_D65 = primaries_matrix(SRGB_PRIMARIES, D65_XY)
# sRGB's colourants as an ICC profile holds them: adapted to the PCS's D50 by Bradford (ICC.1:2010 Annex E).
SRGB_TO_XYZ_D50 = bradford(xy_to_xyz(D65_XY), D50_XYZ) @ SRGB_TO_XYZ_D65


@dataclass(frozen=True)
class IccProfile:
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


def icc_text(typ: str, data: bytes) -> str:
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


def parse_icc(data: bytes, path: str) -> IccProfile:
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
        desc = icc_text(*tags["desc"])
    return IccProfile(description=desc or "(no description)", colour_space=colour_space, pcs=pcs, tags=tags)


def s15fixed16(b: bytes) -> float:
    return struct.unpack(">i", b)[0] / 65536.0


def icc_xyz(icc: IccProfile, sig: str) -> np.ndarray:
    typ, d = icc.tags[sig]
    if typ != "XYZ " or len(d) < 20:
        raise ValueError(f"tag {sig} is not an XYZType")
    return np.array([s15fixed16(d[8:12]), s15fixed16(d[12:16]), s15fixed16(d[16:20])])


def icc_matrix(icc: IccProfile) -> np.ndarray:
    """RGB -> PCS XYZ (D50) from the colourant tags (the ICC matrix/TRC model: XYZ = [rXYZ gXYZ bXYZ] * linear)."""
    return np.column_stack([icc_xyz(icc, s) for s in ("rXYZ", "gXYZ", "bXYZ")])


def icc_trc(icc: IccProfile, sig: str):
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
        p = [s15fixed16(d[12 + 4 * i:16 + 4 * i]) for i in range(nparams)]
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


def refuse_profile(path: str, icc: IccProfile, why: str) -> InputError:
    return InputError(f"{path}: its embedded ICC profile {icc.description!r} {why}; labrig converts sRGB and "
                      "RGB matrix/TRC profiles (Display P3, Adobe RGB (1998), ...) only. Convert the image to "
                      "sRGB first (e.g. ImageMagick: magick IN -profile sRGB.icc OUT.png, or export as sRGB "
                      "from the editor), or pass encoding='srgb'/'linear' to take its numbers as they are",
                      name="INPUT")


@dataclass(frozen=True)
class Conversion:
    """How to turn a file's code values (0..1) into linear sRGB."""

    kind: str  # "srgb" (as without a profile), "matrix" (ICC matrix/TRC)
    linear_trc: bool = False
    trcs: tuple = ()
    matrix: np.ndarray | None = None  # profile RGB -> linear sRGB
    identity: bool = False  # sRGB primaries: no matrix product (a linear sRGB file reads back exactly)


def plan_conversion(icc: IccProfile, path: str, bits: str) -> Conversion:
    if icc.colour_space != "RGB":
        raise refuse_profile(path, icc, f"describes {icc.colour_space!r} data, not RGB")
    if icc.pcs not in ("XYZ", "Lab"):
        raise refuse_profile(path, icc, f"has the connection space {icc.pcs!r}")
    if icc.has_lut:
        if bits == "8":
            return Conversion("lcms")
        raise refuse_profile(path, icc, f"is LUT-based (A2B tags), which labrig evaluates (through littleCMS) "
                                         f"for 8-bit images only, and this one has {bits}-bit samples")
    if not icc.has_matrix_trc:
        raise refuse_profile(path, icc, "has neither colourant nor tone-curve tags")
    try:
        m = icc_matrix(icc)
        trcs = tuple(icc_trc(icc, s) for s in ("rTRC", "gTRC", "bTRC"))
    except (ValueError, struct.error) as err:
        raise refuse_profile(path, icc, f"cannot be read ({err})") from None
    if abs(np.linalg.det(m)) < 1e-6:
        raise refuse_profile(path, icc, "has colourants that do not span a colour space")
    return matrix_conversion(m, trcs, SRGB_TO_XYZ_D50)


def matrix_conversion(m: np.ndarray, trcs: tuple, srgb_m: np.ndarray) -> Conversion:
    """RGB -> XYZ matrix ``m`` and tone curves -> how to reach linear sRGB (``srgb_m``: sRGB's matrix to the
    same XYZ)."""
    grid = np.linspace(0.0, 1.0, 1025)
    curves = [np.asarray(t(grid), dtype=np.float64) for t in trcs]
    srgb_primaries = bool(np.max(np.abs(m - srgb_m)) <= SRGB_MATRIX_TOL)
    if srgb_primaries and all(np.max(np.abs(c - srgb_to_linear(grid))) <= SRGB_TRC_TOL for c in curves):
        return Conversion("srgb")
    linear = all(np.max(np.abs(c - grid)) <= 1e-4 for c in curves)
    # Relative colorimetric through the PCS (the ICC matrix/TRC model): linear sRGB = M_sRGB^-1 * M_profile * lin
    conv = np.linalg.solve(srgb_m, m)
    return Conversion("matrix", linear_trc=linear, trcs=trcs, matrix=conv, identity=srgb_primaries)


def png_gamma_conversion(info: dict) -> tuple[Conversion | None, str | None]:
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
        return Conversion("srgb"), label
    trc = (lambda v: v) if abs(g - 1.0) < 1e-4 else (lambda v: np.power(np.maximum(v, 0.0), 1.0 / g))
    # the file's XYZ, adapted from its white to D65 by Bradford, against sRGB's D65 matrix
    m = bradford(xy_to_xyz(white), xy_to_xyz(D65_XY)) @ primaries_matrix(prims, white)
    return matrix_conversion(m, (trc, trc, trc), SRGB_TO_XYZ_D65), label


def lcms_to_srgb8(a: np.ndarray, icc_bytes: bytes, icc: IccProfile, path: str) -> np.ndarray:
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
        raise refuse_profile(path, icc, f"is LUT-based and littleCMS cannot use it ({err})") from None
    assert out is not None
    mapped = np.asarray(out, dtype=np.uint8)[0]
    return mapped[inverse].reshape(a.shape)


def srgb_profile_bytes() -> bytes:
    from PIL import ImageCms

    return ImageCms.ImageCmsProfile(ImageCms.createProfile("sRGB")).tobytes()
