"""Photon transfer from a session's repeated frames (EMVA 1288 sec. 6.3; issue 16, item 4, part 3):
``labrig calibrate-camera SESSION.h5`` reads the conversion gain and the read noise of the simulated rig's camera
within 10 % of the simulated sensor's truth, on the shipped world and on a sensor of other values."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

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
