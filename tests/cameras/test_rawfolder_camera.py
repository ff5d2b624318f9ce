"""Tethered-RAW camera driver end to end: the simulated camera writes DNGs, the driver decodes them with rawpy."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rawpy")

from labrig.drivers.camera_rawfolder import RawFolderCamera, decode_raw, from_config
from labrig.errors import ConfigError, DeviceError, DeviceTimeout, ReplyError
from labrig.sim.camera import SimCamera
from labrig.sim.world import World


def _tethered(tmp_path: Path) -> tuple[RawFolderCamera, SimCamera]:
    world = World()
    world.set_sample("white")
    sim = SimCamera(world, name="body", serial="T1", dng_folder=tmp_path)
    frames: list = []

    def shutter(exposure_s: float, gain: float) -> None:  # the tethering software taking a picture
        sim.set_exposure(exposure_s)
        sim.set_gain(gain)
        frames.append(sim.capture())

    cam = RawFolderCamera("cam", tmp_path, trigger=shutter, timeout_s=5.0, settle_s=0.0)
    cam.sim_frames = frames  # type: ignore[attr-defined]
    return cam, sim


def test_new_files_decode_to_the_written_mosaic(tmp_path: Path) -> None:
    (tmp_path / "old.dng").write_bytes(b"not a picture from this session")
    cam, sim = _tethered(tmp_path)
    cam.set_exposure(0.01)
    f = cam.capture()
    truth = cam.sim_frames[-1]  # type: ignore[attr-defined]
    assert f.bayer == "RGGB" and f.data.dtype == np.uint16
    np.testing.assert_array_equal(f.data, truth.data)
    assert f.black_level == pytest.approx(truth.black_level)
    assert f.white_level == pytest.approx(truth.white_level)
    assert f.meta["file"] != "old.dng"  # files present before opening are never taken as new captures
    f2 = cam.capture()
    assert f2.meta["file"] != f.meta["file"]
    cam.close()
    sim.close()


def test_no_new_file_is_a_timeout_naming_the_folder(tmp_path: Path) -> None:
    cam = RawFolderCamera("cam", tmp_path, timeout_s=0.2)
    with pytest.raises(DeviceTimeout, match=str(tmp_path)):
        cam.capture()


def test_a_file_arriving_later_is_picked_up(tmp_path: Path) -> None:
    cam, sim = _tethered(tmp_path)
    src = tmp_path / "src"
    src.mkdir()
    sim2 = SimCamera(World(), name="b2", serial="T2", dng_folder=src)
    truth = sim2.capture()
    written = next(src.glob("*.dng"))
    cam.trigger = lambda e, g: threading.Timer(0.1, lambda: written.rename(tmp_path / "late.dng")).start()
    f = cam.capture()
    np.testing.assert_array_equal(f.data, truth.data)
    sim.close()
    sim2.close()


def test_garbage_file_is_a_reply_error(tmp_path: Path) -> None:
    bad = tmp_path / "x.dng"
    bad.write_bytes(b"\x00" * 100)
    with pytest.raises(ReplyError, match="does not decode"):
        decode_raw(bad)


def test_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="folder"):
        from_config("cam", {})
    with pytest.raises(DeviceError, match="does not exist"):
        from_config("cam", {"folder": str(tmp_path / "missing")})
    cam = from_config("cam", {"folder": str(tmp_path), "exposure_range_s": [0.001, 1.0]})
    with pytest.raises(ConfigError, match="outside"):
        cam.set_exposure(5.0)


# -- white level: the file's declared linear maximum, not the container's ------------------------------------

SONY_LINEAR_MAX, FOURTEEN_BIT = 15360, 16383  # a Sony ARW declares 15360 inside a 14-bit container


def _with_linear_response_limit(monkeypatch: pytest.MonkeyPatch, fraction: tuple[int, int]) -> None:
    """Make the project's DNG writer also write LinearResponseLimit (DNG tag 50734, RATIONAL)."""
    import tifffile

    original = tifffile.imwrite

    def imwrite(dest: object, data: object, **kw: object) -> object:
        kw["extratags"] = [*kw["extratags"], (50734, "2I", 1, fraction, True)]  # type: ignore[misc]
        return original(dest, data, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(tifffile, "imwrite", imwrite)


def test_dng_linear_maximum_below_the_container_is_the_white_level(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    from labrig.analysis.raw import linearize
    from labrig.sim.dng import write_dng

    # LibRaw promotes LinearResponseLimit to linear_max = (maximum - black) * limit + black:
    # (16383 - 15) * 15/16 + 15 = 15360 exactly.
    _with_linear_response_limit(monkeypatch, (15, 16))
    mosaic = np.full((24, 24), 1000, np.uint16)
    levels = [15359, SONY_LINEAR_MAX, 15361, 16000, FOURTEEN_BIT]
    mosaic[0, :5] = levels
    cam = RawFolderCamera("cam", tmp_path, settle_s=0.0, timeout_s=5.0,
                          trigger=lambda e, g: write_dng(tmp_path / "a.dng", mosaic, bayer="RGGB", black_level=15,
                                                         white_level=FOURTEEN_BIT))
    f = cam.capture()
    assert f.white_level == SONY_LINEAR_MAX and f.bit_depth == 14  # bit depth is the container's
    assert f.meta["white_level_source"] == "linear_max" and f.meta["format_max"] == FOURTEEN_BIT
    assert f.meta["white_level_per_channel"] == [SONY_LINEAR_MAX] * 4
    assert cam.state()["white_level"] == SONY_LINEAR_MAX
    _, valid = linearize(f.data, f.black_level, f.white_level)
    assert valid[0, :5].tolist() == [True, False, False, False, False]  # 15360..16383 count as saturated
    cam.close()


def test_dng_without_declaration_uses_the_format_maximum(tmp_path: Path) -> None:
    from labrig.sim.dng import write_dng

    path = tmp_path / "b.dng"
    write_dng(path, np.full((24, 24), 900, np.uint16), bayer="RGGB", black_level=512, white_level=FOURTEEN_BIT)
    d = decode_raw(path)
    assert d["white_level"] == FOURTEEN_BIT and d["white_level_source"] == "format"
    assert d["white_level_per_channel"] == [FOURTEEN_BIT] * 4 and d["bit_depth"] == 14


class FakeRaw:
    """What rawpy.imread returns, for a file whose metadata the project's DNG writer cannot produce."""

    def __init__(self, declared: list[int] | None, *, white: int = FOURTEEN_BIT, black: int = 512,
                 pattern: tuple[tuple[int, int], ...] = ((0, 1), (3, 2))) -> None:
        self.raw_image_visible = np.zeros((4, 4), np.uint16)
        self.raw_image_visible[0, :4] = [15359, SONY_LINEAR_MAX, 16000, FOURTEEN_BIT]
        self.raw_pattern = np.array(pattern, dtype=np.uint8)
        self.color_desc = b"RGBG"
        self.black_level_per_channel = [black] * 4
        self.white_level = white
        self.camera_white_level_per_channel = declared

    def __enter__(self) -> FakeRaw:
        return self

    def __exit__(self, *exc: object) -> None:
        pass


def _decode_fake(monkeypatch: pytest.MonkeyPatch, raw: FakeRaw) -> dict:
    import rawpy

    monkeypatch.setattr(rawpy, "imread", lambda source: raw)
    return decode_raw("sony.arw")


def test_sony_arw_declaring_15360_in_14_bits_masks_15360_to_16383(monkeypatch: pytest.MonkeyPatch) -> None:
    from labrig.analysis.raw import linearize

    d = _decode_fake(monkeypatch, FakeRaw([SONY_LINEAR_MAX] * 4))
    assert d["white_level"] == SONY_LINEAR_MAX and d["white_level_source"] == "linear_max"
    assert d["bit_depth"] == 14 and d["format_max"] == FOURTEEN_BIT
    _, valid = linearize(d["mosaic"], np.mean(d["black_level"]), d["white_level"])
    assert valid[0].tolist() == [True, False, False, False]
    _, valid_old = linearize(d["mosaic"], np.mean(d["black_level"]), d["format_max"])  # what labrig did before
    assert valid_old[0].tolist() == [True, True, True, False]


def test_per_channel_levels_take_the_lowest_and_keep_the_tile(monkeypatch: pytest.MonkeyPatch) -> None:
    from labrig.analysis.raw import linearize

    # LibRaw index order R, G, B, G2 (color_desc "RGBG"); the RGGB tile is [[R, G], [G2, B]]
    d = _decode_fake(monkeypatch, FakeRaw([15400, 15800, 15200, 15800]))
    assert d["white_level"] == 15200  # conservative: at or above the lowest colour's maximum may be clipped
    assert d["white_level_per_channel"] == [15400, 15800, 15200, 15800]
    assert d["white_level_tile"] == [[15400, 15800], [15800, 15200]]
    mosaic = np.full((2, 2), 15500, np.uint16)
    _, valid = linearize(mosaic, 512, np.array(d["white_level_tile"]))
    assert valid.tolist() == [[False, True], [True, False]]  # per colour where the caller wants it


@pytest.mark.parametrize(("declared", "white", "source"), [
    (None, FOURTEEN_BIT, "format"),  # no declaration (rawpy's answer when any linear_max is 0)
    ([0, 0, 0, 0], FOURTEEN_BIT, "format"),  # LibRaw's "not declared"
    ([SONY_LINEAR_MAX, 0, SONY_LINEAR_MAX, 0], SONY_LINEAR_MAX, "linear_max"),  # zeros fall back per colour
    ([20000] * 4, FOURTEEN_BIT, "format"),  # never above the format maximum
    ([300] * 4, FOURTEEN_BIT, "format"),  # at or below black: nonsense metadata, ignored
])
def test_declared_levels_fall_back_to_the_format_maximum(monkeypatch: pytest.MonkeyPatch, declared: list[int] | None,
                                                         white: int, source: str) -> None:
    d = _decode_fake(monkeypatch, FakeRaw(declared))
    assert d["white_level"] == white and d["white_level_source"] == source


def test_colours_outside_the_pattern_do_not_lower_the_level() -> None:
    from labrig.drivers.camera_rawfolder import white_levels

    # a pattern using colour indices 0, 1, 2 only (G2 never appears): index 3's level is not the frame's
    white, per, src = white_levels(FOURTEEN_BIT, [15400, 15800, 15200, 12000], [512] * 4, [0, 1, 1, 2])
    assert white == 15200 and per[3] == 12000 and src == "linear_max"
