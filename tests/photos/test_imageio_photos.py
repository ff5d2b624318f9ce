"""Images as users have them (issue 16, item 7): EXIF orientation, ICC profiles, JPEG sampling and tables,
metadata written back, 16-bit and JPEG options.

Truth comes from outside labrig's reader: Pillow's own ``ImageOps.exif_transpose`` for the eight orientations,
littleCMS (``PIL.ImageCms``) for the profile conversions, published primaries (Display P3: SMPTE EG 432-1; Adobe
RGB (1998): Adobe's specification; sRGB: IEC 61966-2-1) for the matrices, and ITU-T T.81 Annex K with the IJG
quality scaling for the JPEG quantization tables. No ICC files ship with the machine, so the Display P3 and
Adobe RGB profiles are written here from those published numbers, byte by byte (ICC.1:2010), and littleCMS
is asked to read them too.
"""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
import pytest

PIL = pytest.importorskip("PIL")
from PIL import Image as PILImage  # noqa: E402
from PIL import ImageCms, ImageOps  # noqa: E402

from labrig import imageio  # noqa: E402
from labrig.errors import InputError  # noqa: E402

# ------------------------------------------------------------------------------------- published numbers
SRGB_XY = ((0.64, 0.33), (0.30, 0.60), (0.15, 0.06))  # IEC 61966-2-1:1999
P3_XY = ((0.680, 0.320), (0.265, 0.690), (0.150, 0.060))  # Display P3 = DCI-P3 primaries (SMPTE EG 432-1), D65
ADOBE_XY = ((0.6400, 0.3300), (0.2100, 0.7100), (0.1500, 0.0600))  # Adobe RGB (1998) Color Image Encoding
D65 = (0.3127, 0.3290)
D50 = np.array([0.9642, 1.0, 0.8249])  # ICC PCS illuminant
ADOBE_GAMMA = 563 / 256  # 2.19921875, Adobe RGB (1998) Color Image Encoding, section 4.3.4.2
# Display P3 -> linear sRGB and Adobe RGB -> linear sRGB as commonly published (4 decimals; both D65).
P3_TO_SRGB_PUBLISHED = np.array([[1.2249, -0.2247, 0.0], [-0.0420, 1.0419, 0.0], [-0.0197, -0.0786, 1.0979]])
ADOBE_TO_SRGB_PUBLISHED = np.array([[1.3982, -0.3982, 0.0], [0.0, 1.0, 0.0], [0.0, -0.0429, 1.0429]])


def _m(primaries, white=D65):
    """RGB -> XYZ from chromaticities, written again here (not labrig's) so the test checks labrig's."""
    cols = np.array([[x / y, 1.0, (1 - x - y) / y] for x, y in primaries]).T
    w = np.array([white[0] / white[1], 1.0, (1 - white[0] - white[1]) / white[1]])
    return cols @ np.diag(np.linalg.solve(cols, w))


def _bradford_to_d50():
    mb = np.array([[0.8951, 0.2664, -0.1614], [-0.7502, 1.7135, 0.0367], [0.0389, -0.0685, 1.0296]])
    w65 = np.array([D65[0] / D65[1], 1.0, (1 - D65[0] - D65[1]) / D65[1]])
    return np.linalg.inv(mb) @ np.diag((mb @ D50) / (mb @ w65)) @ mb


# ------------------------------------------------------------------------------------ an ICC profile writer
def _s15(x: float) -> bytes:
    return struct.pack(">i", int(round(x * 65536)))


def _tag_xyz(v) -> bytes:
    return b"XYZ \0\0\0\0" + b"".join(_s15(c) for c in v)


def _tag_desc(text: str) -> bytes:  # ICC v2 textDescriptionType
    a = text.encode("ascii") + b"\0"
    return b"desc\0\0\0\0" + struct.pack(">I", len(a)) + a + b"\0" * 4 + b"\0" * 4 + b"\0" * 67


def _tag_para_srgb() -> bytes:  # parametricCurveType, function 3: the IEC 61966-2-1 curve
    p = [2.4, 1 / 1.055, 0.055 / 1.055, 1 / 12.92, 0.04045]
    return b"para\0\0\0\0" + struct.pack(">HH", 3, 0) + b"".join(_s15(x) for x in p)


def _tag_gamma(g: float) -> bytes:  # curveType with one entry: u8Fixed8 gamma
    return b"curv\0\0\0\0" + struct.pack(">IH", 1, int(round(g * 256))) + b"\0\0"


def _tag_lut16(primaries, trc, grid=5, n_in=4096) -> bytes:
    """lut16Type (ICC.1:2010) for RGB -> XYZ: the tone curve in the input tables, the (linear) matrix in
    the grid, identity output tables; XYZ in the 16-bit PCS encoding, 1.0 = 0x8000 (ICC.1:2010's 16-bit XYZ encoding)."""
    m = _bradford_to_d50() @ _m(primaries)
    head = b"mft2\0\0\0\0" + bytes([3, 3, grid, 0]) + b"".join(_s15(x) for x in np.eye(3).ravel())
    head += struct.pack(">HH", n_in, 2)
    curve = np.rint(np.clip(trc(np.linspace(0, 1, n_in)), 0, 1) * 65535).astype(">u2").tobytes()
    nodes = np.linspace(0, 1, grid)
    rgb = np.array([[r, g, b] for r in nodes for g in nodes for b in nodes])  # first channel slowest
    clut = np.rint(np.clip(rgb @ m.T, 0, 65535 / 32768) * 32768).astype(">u2").tobytes()
    return head + curve * 3 + clut + struct.pack(">HH", 0, 65535) * 3


def icc_profile(desc: str, primaries, trc: bytes | None, *, space: bytes = b"RGB ", extra: dict | None = None) -> bytes:
    """A display-class profile, v2.1: matrix/TRC (colourants adapted to D50 by Bradford, ICC.1:2010 Annex E)
    unless ``trc`` is None (then only the tags in ``extra``)."""
    m = _bradford_to_d50() @ _m(primaries)
    tags = {b"desc": _tag_desc(desc), b"wtpt": _tag_xyz(D50), b"cprt": b"text\0\0\0\0test\0"}
    if trc is not None:
        tags.update({b"rXYZ": _tag_xyz(m[:, 0]), b"gXYZ": _tag_xyz(m[:, 1]), b"bXYZ": _tag_xyz(m[:, 2]),
                     b"rTRC": trc, b"gTRC": trc, b"bTRC": trc})
    tags.update(extra or {})
    table, body = b"", b""
    off = 128 + 4 + 12 * len(tags)
    for sig, data in tags.items():
        data += b"\0" * (-len(data) % 4)
        table += sig + struct.pack(">II", off + len(body), len(data))
        body += data
    size = off + len(body)
    header = (struct.pack(">I", size) + b"lcms" + bytes([2, 0x10, 0, 0]) + b"mntr" + space + b"XYZ "
              + b"\0" * 12 + b"acsp" + b"\0" * 28 + _s15(D50[0]) + _s15(D50[1]) + _s15(D50[2]) + b"\0" * 48)
    assert len(header) == 128
    return header + struct.pack(">I", len(tags)) + table + body


P3 = icc_profile("Display P3", P3_XY, _tag_para_srgb())
P3_LUT = icc_profile("Display P3 as a LUT", P3_XY, None, extra={b"A2B0": _tag_lut16(P3_XY, lambda v: np.where(
    v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4))})
ADOBE = icc_profile("Adobe RGB (1998)", ADOBE_XY, _tag_gamma(ADOBE_GAMMA))
SRGB_LCMS = ImageCms.ImageCmsProfile(ImageCms.createProfile("sRGB")).tobytes()


def _lcms(profile: bytes) -> ImageCms.ImageCmsProfile:
    return ImageCms.ImageCmsProfile(io.BytesIO(profile))


def _pattern(h=9, w=13, seed=0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _save(path, arr, **kw):
    PILImage.fromarray(arr).save(path, **kw)
    return path


def _png_with_chunk(path, arr: np.ndarray, kind: bytes, data: bytes, *more: tuple[bytes, bytes]):
    """An 8- or 16-bit PNG (OpenCV) with extra chunks after IHDR, written without labrig."""
    import cv2

    assert cv2.imwrite(str(path), np.ascontiguousarray(arr[..., ::-1]))
    raw = path.read_bytes()
    n = struct.unpack(">I", raw[8:12])[0]
    chunks = b"".join(struct.pack(">I", len(d)) + k + d + struct.pack(">I", zlib.crc32(k + d) & 0xFFFFFFFF)
                      for k, d in ((kind, data),) + more)
    path.write_bytes(raw[:20 + n] + chunks + raw[20 + n:])
    return path


# ---------------------------------------------------------------------------------------------- orientation
@pytest.mark.parametrize("orientation", range(1, 9))
def test_every_exif_orientation_matches_pillow_and_resets_to_1(tmp_path, orientation):
    stored = _pattern()
    ex = PILImage.Exif()
    ex[0x0112] = orientation
    ex[0x010F] = "labrig test camera"
    f = _save(tmp_path / f"o{orientation}.png", stored, exif=ex.tobytes())
    img = imageio.read_image(f)
    with PILImage.open(f) as im:
        upright = np.asarray(ImageOps.exif_transpose(im))  # Pillow's reading of the tag, the second method
    assert img.orientation == orientation
    codes = np.rint(imageio.linear_to_srgb(img.rgb) * 255).astype(np.uint8)
    np.testing.assert_array_equal(codes, upright)
    # known truth for the corners: 6 (turn 90 deg clockwise) puts the stored bottom-left pixel top-left
    if orientation == 6:
        np.testing.assert_array_equal(codes[0, 0], stored[-1, 0])
        np.testing.assert_array_equal(codes[0, -1], stored[0, 0])
    if orientation == 8:
        np.testing.assert_array_equal(codes[0, 0], stored[0, -1])
    assert codes.shape[:2] == (stored.shape[:2] if orientation <= 4 else stored.shape[1::-1])
    back = PILImage.Exif()
    back.load(img.metadata.exif)
    assert back[0x0112] == 1 and back[0x010F] == "labrig test camera"


def test_orientation_on_jpeg_and_tiff(tmp_path):
    stored = np.zeros((16, 32, 3), np.uint8)
    stored[:8, :8] = 255  # a white block top-left as stored
    ex = PILImage.Exif()
    ex[0x0112] = 6
    img = imageio.read_image(_save(tmp_path / "o6.jpg", stored, exif=ex.tobytes(), quality=95))
    assert img.rgb.shape == (32, 16, 3) and img.orientation == 6
    assert img.rgb[:8, -8:].mean() > 0.9 and img.rgb[-8:, :8].mean() < 0.05  # now top-right
    import tifffile

    tifffile.imwrite(tmp_path / "o3.tif", (stored.astype(np.uint16) * 257), photometric="rgb",
                     extratags=[(274, "H", 1, 3, True)])
    t = imageio.read_image(tmp_path / "o3.tif")
    assert t.orientation == 3 and t.rgb[-8:, -8:].mean() > 0.9 and t.rgb[:8, :8].mean() == 0


# ---------------------------------------------------------------------------------------------- ICC profiles
def test_our_test_profiles_read_in_littlecms():
    assert ImageCms.getProfileDescription(_lcms(P3)).strip() == "Display P3"
    assert ImageCms.getProfileDescription(_lcms(P3_LUT)).strip() == "Display P3 as a LUT"
    assert ImageCms.getProfileDescription(_lcms(ADOBE)).strip() == "Adobe RGB (1998)"


def test_srgb_profile_decodes_as_without_one_and_is_kept(tmp_path):
    arr = _pattern(seed=1)
    plain = imageio.read_image(_save(tmp_path / "plain.png", arr))
    for ext in ("png", "jpg"):
        tagged = imageio.read_image(_save(tmp_path / f"tagged.{ext}", arr, icc_profile=SRGB_LCMS))
        untagged = imageio.read_image(_save(tmp_path / f"untagged.{ext}", arr))
        np.testing.assert_array_equal(tagged.rgb, untagged.rgb)
        assert tagged.encoding == "srgb8" and tagged.n_out_of_gamut == 0
        assert "sRGB" in tagged.profile and tagged.metadata.icc_profile == SRGB_LCMS
        assert untagged.profile is None and untagged.metadata.icc_profile is None
    np.testing.assert_array_equal(imageio.read_image(tmp_path / "tagged.png").rgb, plain.rgb)
    # "as before": exactly the IEC 61966-2-1 curve evaluated per sample, for every code, 8 and 16 bits
    ramp = np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, axis=2)
    got = imageio.read_image(_save(tmp_path / "ramp.png", ramp, icc_profile=SRGB_LCMS)).rgb
    np.testing.assert_array_equal(got, imageio.srgb_to_linear(ramp.astype(np.float64) / 255.0))
    ramp16 = np.arange(65536, dtype=np.uint16).reshape(256, 256, 1).repeat(3, axis=2)
    f16 = _png_with_chunk(tmp_path / "ramp16.png", ramp16, b"iCCP", b"sRGB\0\0" + zlib.compress(SRGB_LCMS))
    got16 = imageio.read_image(f16)
    assert got16.encoding == "srgb16"
    np.testing.assert_array_equal(got16.rgb, imageio.srgb_to_linear(ramp16.astype(np.float64) / 65535.0))


@pytest.mark.parametrize("profile, primaries, published", [(P3, P3_XY, P3_TO_SRGB_PUBLISHED),
                                                           (ADOBE, ADOBE_XY, ADOBE_TO_SRGB_PUBLISHED)])
def test_wide_gamut_profiles_convert_to_linear_srgb(tmp_path, profile, primaries, published):
    # the eight corners of the cube and a grey ramp: each maps through the D65 matrices of the primaries
    vals = np.array([[r, g, b] for r in (0, 255) for g in (0, 255) for b in (0, 255)] + [[k] * 3 for k in
                                                                                         range(0, 256, 17)])
    arr = vals.reshape(1, -1, 3).astype(np.uint8)
    img = imageio.read_image(_save(tmp_path / "w.png", arr, icc_profile=profile))
    direct = np.linalg.solve(_m(SRGB_XY), _m(primaries))  # both white points D65: no adaptation at all
    np.testing.assert_allclose(direct, published, atol=6e-4)  # the test's matrices are the published ones
    v = vals / 255.0
    # Display P3 uses the sRGB transfer function; Adobe RGB (1998) a pure power 563/256
    lin = imageio.srgb_to_linear(v) if profile is P3 else v**ADOBE_GAMMA
    expect = lin @ direct.T
    np.testing.assert_allclose(img.rgb[0], expect, atol=2e-4)
    assert img.encoding == "srgb8" and img.profile in ("Display P3", "Adobe RGB (1998)")
    # saturated primaries lie outside sRGB: kept, counted
    assert img.n_out_of_gamut > 0 and img.rgb.min() < -0.01
    # the output is written as sRGB and tagged so: littleCMS's sRGB profile
    assert "sRGB" in ImageCms.getProfileDescription(_lcms(img.metadata.icc_profile))


@pytest.mark.parametrize("profile", [P3, ADOBE])
def test_conversion_agrees_with_littlecms_in_gamut(tmp_path, profile):
    # muted colours (some just outside sRGB: both clip them); PNG, so both read the same code values
    rng = np.random.default_rng(3)
    arr = (40 + rng.integers(0, 150, (24, 24, 3))).astype(np.uint8)
    f = _save(tmp_path / "skin.png", arr, icc_profile=profile)
    img = imageio.read_image(f)
    with PILImage.open(f) as im:
        ref = ImageCms.profileToProfile(im, _lcms(profile), _lcms(SRGB_LCMS),
                                        renderingIntent=ImageCms.Intent.RELATIVE_COLORIMETRIC, outputMode="RGB")
        ref_codes = np.asarray(ref).astype(np.float64)
    ours = imageio.linear_to_srgb(np.clip(img.rgb, 0, 1)) * 255.0
    # littleCMS's 8-bit path rounds to codes: ours lies within one code of it (measured: max 0.62, mean
    # 0.24 codes); without a conversion the codes differ by up to 84 (P3) and 102 (Adobe RGB)
    assert np.max(np.abs(ours - ref_codes)) <= 1.0
    assert np.mean(np.abs(ours - ref_codes)) <= 0.4
    plain = imageio.linear_to_srgb(imageio.read_image(f, encoding="srgb").rgb) * 255.0
    assert np.max(np.abs(plain - ref_codes)) > 5


def test_16bit_adobe_png_and_tiff_are_srgb16_not_linear(tmp_path):
    vals = np.array([[0, 0, 0], [65535, 65535, 65535], [32768, 32768, 32768], [0, 65535, 0], [30000, 20000, 15000]],
                    np.uint16).reshape(1, -1, 3)
    f = _png_with_chunk(tmp_path / "a16.png", vals, b"iCCP", b"Adobe RGB\0\0" + zlib.compress(ADOBE))
    img = imageio.read_image(f)
    direct = np.linalg.solve(_m(SRGB_XY), _m(ADOBE_XY))
    np.testing.assert_allclose(img.rgb[0], (vals[0] / 65535.0) ** ADOBE_GAMMA @ direct.T, atol=2e-4)
    assert img.encoding == "srgb16" and img.profile == "Adobe RGB (1998)"
    assert img.rgb[0, 3, 0] == pytest.approx(-0.3982, abs=5e-4)  # Adobe's green lies outside sRGB
    import tifffile

    tifffile.imwrite(tmp_path / "a16.tif", vals, photometric="rgb", iccprofile=ADOBE)
    np.testing.assert_allclose(imageio.read_image(tmp_path / "a16.tif").rgb, img.rgb, atol=1e-12)


def test_linear_profile_reads_as_linear(tmp_path):
    lin_srgb = icc_profile("linear sRGB", SRGB_XY, b"curv\0\0\0\0" + struct.pack(">I", 0))
    vals = np.array([[0, 1000, 40000]], np.uint16).reshape(1, 1, 3)
    img = imageio.read_image(_png_with_chunk(tmp_path / "l.png", vals, b"iCCP", b"lin\0\0" + zlib.compress(lin_srgb)))
    assert img.encoding == "linear16"
    np.testing.assert_allclose(img.rgb[0, 0], vals[0, 0] / 65535.0, atol=2e-4)


def _expect_refused(path, *words):
    with pytest.raises(InputError) as err:
        imageio.read_image(path)
    msg = str(err.value)
    assert str(path) in msg and "sRGB" in msg
    for w in words:
        assert w in msg
    return msg


def test_profiles_labrig_cannot_convert_are_refused(tmp_path):
    arr = _pattern(seed=4)
    cmyk_profile = icc_profile("Some CMYK press", P3_XY, _tag_para_srgb(), space=b"CMYK")
    lut = icc_profile("A camera LUT profile", P3_XY, _tag_para_srgb(), extra={b"A2B0": b"mft2\0\0\0\0" + b"\0" * 48})
    no_trc = icc_profile("Broken one", P3_XY, b"sf32\0\0\0\0")
    _expect_refused(_save(tmp_path / "c.png", arr, icc_profile=cmyk_profile), "Some CMYK press", "CMYK")
    _expect_refused(_save(tmp_path / "l.jpg", arr, icc_profile=lut), "A camera LUT profile", "LUT")
    _expect_refused(_save(tmp_path / "b.png", arr, icc_profile=no_trc), "Broken one")
    _expect_refused(_save(tmp_path / "d.png", arr, icc_profile=b"not a profile at all" * 10), "damaged")
    # the escape hatch the message names: take the numbers as they are
    assert imageio.read_image(tmp_path / "l.jpg", encoding="srgb").encoding == "srgb8"
    # a CMYK JPEG (OpenCV would turn it into RGB by guesswork)
    PILImage.fromarray(arr).convert("CMYK").save(tmp_path / "k.jpg")
    with pytest.raises(InputError, match="CMYK"):
        imageio.read_image(tmp_path / "k.jpg")


# ---------------------------------------------------------------------------------------------- JPEG facts
# ITU-T T.81 Annex K, Tables K.1 and K.2, natural (row-major) order
LUMA = [16, 11, 10, 16, 24, 40, 51, 61, 12, 12, 14, 19, 26, 58, 60, 55, 14, 13, 16, 24, 40, 57, 69, 56,
        14, 17, 22, 29, 51, 87, 80, 62, 18, 22, 37, 56, 68, 109, 103, 77, 24, 35, 55, 64, 81, 104, 113, 92,
        49, 64, 78, 87, 103, 121, 120, 101, 72, 92, 95, 98, 112, 100, 103, 99]
CHROMA = [17, 18, 24, 47, 99, 99, 99, 99, 18, 21, 26, 66, 99, 99, 99, 99, 24, 26, 56, 99, 99, 99, 99, 99,
          47, 66, 99, 99, 99, 99, 99, 99] + [99] * 32


def _ijg(table, q):
    """libjpeg's jpeg_quality_scaling and jpeg_add_quant_table (jcparam.c): the tables a quality q gives."""
    s = 5000 // q if q < 50 else 200 - 2 * q
    return tuple(min(255, max(1, (t * s + 50) // 100)) for t in table)


@pytest.mark.parametrize("sub", ["4:4:4", "4:2:2", "4:2:0"])
def test_jpeg_sampling_and_tables_recorded(tmp_path, sub):
    img = imageio.read_image(_save(tmp_path / "s.jpg", _pattern(16, 16), subsampling=sub, quality=75))
    assert img.chroma_subsampling == sub
    assert img.jpeg_quantization == {0: _ijg(LUMA, 75), 1: _ijg(CHROMA, 75)}
    assert imageio.read_image(_save(tmp_path / "s.png", _pattern(16, 16))).chroma_subsampling is None


@pytest.mark.parametrize("q", [10, 50, 90])
def test_write_jpeg_quality_and_subsampling(tmp_path, q):
    rgb = imageio.srgb_to_linear(_pattern(32, 32) / 255.0)
    imageio.write_image(tmp_path / "w.jpg", rgb, encoding="srgb8", jpeg_quality=q, jpeg_subsampling="4:4:4")
    back = imageio.read_image(tmp_path / "w.jpg")
    assert back.chroma_subsampling == "4:4:4" and back.jpeg_quantization[0] == _ijg(LUMA, q)
    imageio.write_image(tmp_path / "d.jpg", rgb, encoding="srgb8")  # defaults: quality 95, 4:2:0
    back = imageio.read_image(tmp_path / "d.jpg")
    assert back.chroma_subsampling == "4:2:0" and back.jpeg_quantization[0] == _ijg(LUMA, 95)


# ---------------------------------------------------------------------------------------------- metadata
def test_metadata_written_back_to_jpeg_and_png(tmp_path):
    stored = _pattern(10, 20, seed=5)
    ex = PILImage.Exif()
    ex[0x0112] = 8
    ex[0x010E] = "a portrait"
    src = _save(tmp_path / "in.jpg", stored, exif=ex.tobytes(), comment=b"retouch me", dpi=(240, 240),
                icc_profile=SRGB_LCMS, quality=95)
    img = imageio.read_image(src)
    assert img.rgb.shape == (20, 10, 3) and img.metadata.comment == b"retouch me"
    assert img.metadata.dpi == pytest.approx((240, 240))
    for out in ("out.jpg", "out.png"):
        imageio.write_image(tmp_path / out, img.rgb, encoding=img.encoding, metadata=img.metadata)
        with PILImage.open(tmp_path / out) as im:
            exb = im.getexif()
            assert exb[0x0112] == 1 and exb[0x010E] == "a portrait"
            assert im.info.get("icc_profile") == SRGB_LCMS
            assert im.info["dpi"] == pytest.approx((240, 240), abs=0.01)
            assert im.size == (10, 20)  # upright, and the EXIF says no turn: viewers show it as labrig did
            if out.endswith("jpg"):
                assert im.info["comment"] == b"retouch me"
        again = imageio.read_image(tmp_path / out)
        assert again.orientation == 1 and again.rgb.shape == img.rgb.shape
    # PNG text survives a PNG round trip, Unicode included
    from PIL import PngImagePlugin

    info = PngImagePlugin.PngInfo()
    info.add_text("Title", "arm, left")
    info.add_itxt("Author", "Zoë")
    p = imageio.read_image(_save(tmp_path / "t.png", stored, pnginfo=info))
    assert p.metadata.text == {"Title": "arm, left", "Author": "Zoë"}
    imageio.write_image(tmp_path / "t2.png", p.rgb, encoding="srgb8", metadata=p.metadata)
    assert imageio.read_image(tmp_path / "t2.png").metadata.text == {"Title": "arm, left", "Author": "Zoë"}


def test_converted_p3_is_written_as_tagged_srgb(tmp_path):
    arr = (60 + _pattern(12, 12, seed=6) // 2).astype(np.uint8)
    img = imageio.read_image(_save(tmp_path / "p3.png", arr, icc_profile=P3))
    imageio.write_image(tmp_path / "o.png", img.rgb, encoding=img.encoding, metadata=img.metadata)
    back = imageio.read_image(tmp_path / "o.png")
    assert "sRGB" in back.profile and back.n_out_of_gamut == 0
    np.testing.assert_allclose(imageio.linear_to_srgb(back.rgb), imageio.linear_to_srgb(np.clip(img.rgb, 0, 1)),
                               atol=0.51 / 255)  # writing clips what lies outside sRGB
    # no sRGB profile in linear output: it would make readers take the numbers as sRGB-encoded
    imageio.write_image(tmp_path / "lin.png", img.rgb, encoding="linear16", metadata=img.metadata)
    with PILImage.open(tmp_path / "lin.png") as im:
        assert "icc_profile" not in im.info and "srgb" not in im.info


# ---------------------------------------------------------------------------------------------- bits
def test_16bit_srgb_png_and_tiff_round_trip(tmp_path):
    rgb = np.random.default_rng(7).random((6, 7, 3))
    for ext in ("png", "tif"):
        imageio.write_image(tmp_path / f"s.{ext}", rgb, encoding="srgb8", bits=16)
        back = imageio.read_image(tmp_path / f"s.{ext}")
        assert back.encoding == "srgb16"
        np.testing.assert_allclose(imageio.linear_to_srgb(back.rgb), imageio.linear_to_srgb(rgb), atol=0.51 / 65535)
    import cv2

    assert cv2.imread(str(tmp_path / "s.png"), cv2.IMREAD_UNCHANGED).dtype == np.uint16
    imageio.write_image(tmp_path / "e.tif", rgb, encoding="srgb16", bits=8)
    assert imageio.read_image(tmp_path / "e.tif").encoding == "srgb8"
    # linear 16-bit output is unchanged: untagged, read back as linear
    imageio.write_image(tmp_path / "l.png", rgb, encoding="linear16", bits=16)
    assert imageio.read_image(tmp_path / "l.png").encoding == "linear16"


@pytest.mark.parametrize("kw, name, ext", [
    ({"bits": 12}, "bits", "png"), ({"bits": True}, "bits", "png"), ({"bits": 16}, "bits", "jpg"),
    ({"bits": 8, "encoding": "linear16"}, "bits", "png"), ({"bits": 8, "encoding": "float"}, "bits", "tif"),
    ({"jpeg_quality": 0}, "jpeg_quality", "jpg"), ({"jpeg_quality": 101}, "jpeg_quality", "jpg"),
    ({"jpeg_quality": 9.5}, "jpeg_quality", "jpg"), ({"jpeg_quality": 90}, "jpeg_quality", "png"),
    ({"jpeg_subsampling": "4:1:1"}, "jpeg_subsampling", "jpg"), ({"jpeg_subsampling": "4:2:0"}, "jpeg_subsampling",
                                                                   "tif"),
    ({"metadata": {"exif": b""}}, "metadata", "png"),
])
def test_bad_write_options_name_the_option(tmp_path, kw, name, ext):
    kw = {"encoding": "srgb8", **kw}
    with pytest.raises(InputError) as err:
        imageio.write_image(tmp_path / f"x.{ext}", np.full((4, 4, 3), 0.3), **kw)
    assert err.value.name == name
    assert not (tmp_path / f"x.{ext}").exists()


def test_lut_profile_8bit_goes_through_littlecms_16bit_is_refused(tmp_path):
    arr = (50 + _pattern(16, 16, seed=8) // 2).astype(np.uint8)
    lut = imageio.read_image(_save(tmp_path / "lut.png", arr, icc_profile=P3_LUT))
    mat = imageio.read_image(_save(tmp_path / "mat.png", arr, icc_profile=P3))
    assert lut.encoding == "srgb8" and lut.profile == "Display P3 as a LUT"
    # the same colours described two ways reach the same sRGB codes (littleCMS rounds to 8 bits and clips)
    codes = imageio.linear_to_srgb(np.clip(mat.rgb, 0, 1)) * 255
    assert np.max(np.abs(imageio.linear_to_srgb(lut.rgb) * 255 - codes)) <= 1.0
    _expect_refused(_png_with_chunk(tmp_path / "lut16.png", arr.astype(np.uint16) * 257, b"iCCP",
                                    b"lut\0\0" + zlib.compress(P3_LUT)), "Display P3 as a LUT", "8-bit")


def test_png_gamma_and_chromaticities(tmp_path):
    arr = np.array([[[0, 128, 255], [10, 60, 200]]], np.uint8)
    gama = lambda g: struct.pack(">I", round(g * 100000))  # noqa: E731 -- PNG gAMA: gamma x 100000
    # gAMA 1/2.2 beside sRGB data: read as sRGB, as without it
    plain = imageio.read_image(_save(tmp_path / "p.png", arr))
    img = imageio.read_image(_png_with_chunk(tmp_path / "g45.png", arr, b"gAMA", gama(1 / 2.2)))
    np.testing.assert_array_equal(img.rgb, plain.rgb)
    # gAMA 1: the samples are linear light (PNG specification, gAMA: sample = linear ^ gamma)
    img = imageio.read_image(_png_with_chunk(tmp_path / "g1.png", arr, b"gAMA", gama(1.0)))
    assert img.encoding == "linear8"
    np.testing.assert_allclose(img.rgb, arr / 255.0, atol=1e-12)
    # gAMA 1/1.8 with Adobe RGB's chromaticities (cHRM: white, R, G, B as x, y times 100000)
    chrm = struct.pack(">8I", *(round(c * 100000) for c in (*D65, *ADOBE_XY[0], *ADOBE_XY[1], *ADOBE_XY[2])))
    img = imageio.read_image(_png_with_chunk(tmp_path / "g18.png", arr, b"gAMA", gama(1 / 1.8), (b"cHRM", chrm)))
    expect = (arr[0] / 255.0) ** (100000 / 55556) @ np.linalg.solve(_m(SRGB_XY), _m(ADOBE_XY)).T
    np.testing.assert_allclose(img.rgb[0], expect, atol=1e-6)
    assert img.encoding == "srgb8" and img.profile.startswith("PNG gAMA 0.55556")


def test_exif_keeps_gps_and_gets_the_upright_size(tmp_path):
    from PIL import ExifTags

    ex = PILImage.Exif()
    ex[0x0112] = 6
    ex.get_ifd(ExifTags.IFD.GPSInfo).update({1: "N", 2: (52.0, 1.0, 2.0)})
    ex.get_ifd(ExifTags.IFD.Exif).update({0xA002: 16, 0xA003: 8, 0x9003: "2024:01:01 10:00:00"})
    img = imageio.read_image(_save(tmp_path / "g.jpg", np.zeros((8, 16, 3), np.uint8), exif=ex.tobytes()))
    back = PILImage.Exif()
    back.load(img.metadata.exif)
    assert img.rgb.shape[:2] == (16, 8) and back[0x0112] == 1
    assert dict(back.get_ifd(ExifTags.IFD.GPSInfo)) == {1: "N", 2: (52.0, 1.0, 2.0)}  # kept: say so to users
    sub = back.get_ifd(ExifTags.IFD.Exif)
    assert (sub[0xA002], sub[0xA003], sub[0x9003]) == (8, 16, "2024:01:01 10:00:00")
