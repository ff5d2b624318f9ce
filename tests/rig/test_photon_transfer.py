"""Photon transfer from a session's repeated frames (EMVA 1288 sec. 6.3; issue 16, item 4, part 3):
``labrig calibrate-camera SESSION.h5`` reads the conversion gain and the read noise of the simulated rig's camera
within 10 % of the simulated sensor's truth, on the shipped world and on a sensor of other values."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from labrig.errors import ArchiveError
from labrig.photon_transfer import photon_transfer
from labrig.protocols import load_protocol, run_protocol
from labrig.rig import parse_rig, rig_text
from labrig.session import open_session
from labrig.ui.cli import main

SIM, _ = rig_text("sim")
SIM_NO_NOISE = SIM[:SIM.index("# The camera's noise calibration")]


def _world(folder: Path, **sensor) -> tuple[Path, object]:
    from labrig.sim.config import WorldConfig

    cfg = WorldConfig()
    cfg = dataclasses.replace(cfg, sensor=dataclasses.replace(cfg.sensor, width=320, height=240, **sensor))
    path = folder / "world.toml"
    path.write_text(cfg.to_toml(), encoding="utf-8")
    return path, cfg.sensor


def _session(folder: Path, protocol: str, world: Path | None = None, *, stated: bool = True) -> Path:
    text = SIM if stated else SIM_NO_NOISE
    if world is not None:
        text = text.replace("instant = true", f"instant = true\nworld_config = {json.dumps(str(world))}", 1)
    out = folder / f"{protocol}.h5"
    run_protocol(load_protocol(protocol), parse_rig(text, str(folder / "rig.toml")), out, progress=False,
                 handle_sigint=False).close()
    return out


@pytest.fixture(scope="module")
def other_sensor(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ptc")
    # 2 e-/count and 4 e- read noise (2 counts): not the shipped 5 and 2.5, so the result is not the rig file's
    world, truth = _world(folder, e_per_count=2.0, read_noise_e=4.0)
    return _session(folder, "polarization-pair", world, stated=False), truth


def test_the_photon_transfer_reads_the_simulated_sensors_truth(other_sensor) -> None:
    path, truth = other_sensor
    with open_session(path) as s:
        assert s.calibration("camera") is None  # the rig stated none
        res = photon_transfer(s)
    assert res.e_per_count == pytest.approx(truth.e_per_count, rel=0.10)
    assert res.read_noise_e == pytest.approx(truth.read_noise_e, rel=0.10)
    assert res.e_per_count_se < 0.05 * res.e_per_count
    kinds = {p.capture.split("+")[0].split("_", 1)[1] for p in res.pairs if not p.dark}
    assert kinds == {"white", "pair"}  # the white's repeats per analyzer and the pair's repeats (repeats = 2)
    assert any(p.dark for p in res.pairs) and res.gain == 1.0


def _synthetic(seed: int, *, dark_pair: bool, k: float = 4.0, read_e: float = 3.0, size: int = 112,
               pairs: int = 16) -> SimpleNamespace:
    """A session of Poisson frames of a two-level field at K e-/count and read_e e- read noise (black 100): a white
    capture of 2 * pairs frames of one setting, and a dark capture of two frames or (dark_pair False) single dark
    frames at 1 ms, 4 ms and 1 s without dark current."""
    rng = np.random.default_rng(seed)
    level = np.where((np.indices((size, size)).sum(axis=0) % 2) == 0, 6000.0, 2000.0)  # electrons per site

    def frame(lv):
        return np.round((rng.poisson(lv) + read_e * rng.standard_normal(lv.shape)) / k + 100.0)

    def cap(name, kind, frames, exposure_s):
        n = len(frames)
        return SimpleNamespace(name=name, kind=kind, sample="white", step="white:white", n_frames=n,
                               frames=np.asarray(frames, np.uint16),
                               per_frame={"exposure_s": [exposure_s] * n, "gain": [1.0] * n,
                                          "black_level": [100.0] * n, "white_level": [4095.0] * n})

    dark = np.zeros(level.shape)
    caps = [cap("0001_white", "white", [frame(level) for _ in range(2 * pairs)], 0.01)]
    if dark_pair:
        caps.append(cap("0002_dark", "dark", [frame(dark), frame(dark)], 0.01))
    else:
        caps += [cap(f"000{i + 2}_dark", "dark", [frame(dark)], t) for i, t in enumerate((0.004, 0.001, 1.0))]
    return SimpleNamespace(path="synthetic.h5", captures=lambda: caps)


def test_synthetic_frames_give_back_the_gain_and_read_noise_unbiased() -> None:
    """K = 4 e-/count, read noise 3 e-, level bins of 261 pixels: the line weighted by its own variance and each
    bin's variance over n - 1 give K to 1 % (weighted by the measured variances, over n, it read 4.06-4.09 on these
    seeds: +1.6 to +2.3 %). Single dark frames at 1 ms, 4 ms and 1 s: the two shortest are the dark pair, said in a
    note, with the same result as a dark capture of two frames."""
    for seed in (0, 1, 2):
        res = photon_transfer(_synthetic(seed, dark_pair=True))  # type: ignore[arg-type]
        assert res.e_per_count == pytest.approx(4.0, rel=0.01)
        assert res.read_noise_e == pytest.approx(3.0, rel=0.03)
        assert res.e_per_count_se == pytest.approx(0.013, rel=0.2)
        cross = photon_transfer(_synthetic(seed, dark_pair=False))  # type: ignore[arg-type]
        assert cross.e_per_count == pytest.approx(4.0, rel=0.01)
        assert cross.read_noise_e == pytest.approx(3.0, rel=0.03)
        (dk,) = [p for p in cross.pairs if p.dark]
        assert dk.capture == "0003_dark+0002_dark"  # 1 ms and 4 ms, not the 1 s frame
        assert any("the dark pair is 0003_dark+0002_dark" in n for n in cross.notes)
        assert not any("intercept" in n for n in cross.notes)


def test_calibrate_camera_records_it_and_translucency_uses_it(other_sensor, tmp_path, capsys) -> None:
    src, truth = other_sensor
    path = tmp_path / "s.h5"
    path.write_bytes(src.read_bytes())
    assert main(["calibrate-camera", str(path)]) == 0
    out = capsys.readouterr().out
    assert "conversion gain: " in out and "the session has no camera calibration" in out
    assert main(["calibrate-camera", str(path), "--record"]) == 0
    with open_session(path) as s:
        cal = s.calibration("camera")
    assert cal["source"] == "photon transfer"
    assert cal["e_per_count"] == pytest.approx(truth.e_per_count, rel=0.10)
    capsys.readouterr()
    assert main(["calibrate-camera", str(path), "--record"]) == 1  # refuses to replace without --replace
    assert "give --replace" in capsys.readouterr().err
    assert main(["translucency", str(path), "--sample", "skin", "-o", str(tmp_path / "o.tif"), "--source-psf",
                 "dipole:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01", "--scale", "1.5", "--basis", "default"]) == 0
    assert "source: photon transfer)" in capsys.readouterr().out


def test_on_the_shipped_rig_it_agrees_with_the_rig_files_statement(tmp_path, capsys) -> None:
    path = _session(tmp_path, "dark-white")
    assert main(["calibrate-camera", str(path)]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("the session's camera calibration: 5 e-/count"))
    gain_ratio = float(line.split("conversion gain ")[1].split(",")[0])
    read_ratio = float(line.split("read noise ")[-1])
    assert gain_ratio == pytest.approx(1.0, abs=0.10) and read_ratio == pytest.approx(1.0, abs=0.10), line


def test_a_session_without_repeated_lit_frames_is_refused(tmp_path, capsys) -> None:
    path = _session(tmp_path, "psf-spot")
    with open_session(path) as s, pytest.raises(ArchiveError, match="no two lit frames with the same exposure"):
        photon_transfer(s)
    assert main(["calibrate-camera", str(path)]) == 1
    assert "pair with repeats = 2" in capsys.readouterr().err
    assert main(["calibrate-camera", str(path), "--replace"]) == 1
    assert "--replace only goes with --record" in capsys.readouterr().err


def test_a_damaged_or_missing_file_is_a_named_error(tmp_path, capsys) -> None:
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not a session")
    for path in (bad, tmp_path / "missing.h5"):
        assert main(["calibrate-camera", str(path)]) == 1
        err = capsys.readouterr().err
        assert path.name in err and "Traceback" not in err, err


def test_the_recorded_calibration_is_read_as_the_tools_read_it(other_sensor, tmp_path, capsys) -> None:
    """calibrate-camera compares with the session's calibration as labrig.pipeline.camera_noise reads it (the
    translucency tools' reader: ``gain_e_per_count`` or ``e_per_count``); one it cannot use (e_per_count 0) is
    named, not a traceback, and ``--record --replace`` replaces it. Before, the first said 'the session has no
    camera calibration' (then refused --record: it has one) and the second raised ZeroDivisionError."""
    src, _truth = other_sensor
    path = tmp_path / "s.h5"
    path.write_bytes(src.read_bytes())
    with open_session(path, "a") as s:
        s.set_calibration("camera", {"gain_e_per_count": 2.0, "read_noise_e": 4.0, "source": "datasheet"})
    assert main(["calibrate-camera", str(path)]) == 0
    out = capsys.readouterr().out
    assert "the session's camera calibration: 2 e-/count at unit gain, read noise 4 e-" in out, out
    assert "has no camera calibration" not in out
    with open_session(path, "a") as s:
        s.set_calibration("camera", {"e_per_count": 0.0, "read_noise_e": 4.0, "source": "datasheet"})
    assert main(["calibrate-camera", str(path)]) == 0
    out = capsys.readouterr().out
    assert "the session's camera calibration cannot be used" in out and "e_per_count 0.0" in out, out
    assert main(["calibrate-camera", str(path), "--record"]) == 1  # still refused without --replace
    assert "give --replace" in capsys.readouterr().err
    assert main(["calibrate-camera", str(path), "--record", "--replace"]) == 0
    with open_session(path) as s:
        assert s.calibration("camera")["source"] == "photon transfer"
