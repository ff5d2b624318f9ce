"""The camera's noise calibration (issue 16, item 4): a rig file states it in ``[devices.CAMERA.noise]``
(conversion gain, read noise, where they came from), validated key by key; every session a protocol starts on that
rig records it as its "camera" calibration, a resume keeps it, and ``labrig translucency`` on the session's pair
models the sensor's noise from it (EMVA 1288 sec. 2.2). A rig that states none records nothing, and the
translucency output says which model it took instead."""

from __future__ import annotations

from pathlib import Path

import pytest

from labrig.errors import ConfigError
from labrig.protocols import _run as run_mod
from labrig.protocols import load_protocol, resume_protocol, run_protocol
from labrig.protocols._run import record_camera_noise, start_session
from labrig.rig import NOISE_SOURCES, load_rig, open_rig, parse_rig, rig_text
from labrig.session import MemorySession, open_session

SIM, _ = rig_text("sim")
HEAD = "[devices.camera.noise]"
NOISE_BLOCK = SIM[SIM.index("# The camera's noise calibration"):]
SIM_NO_NOISE = SIM.replace(NOISE_BLOCK, "")
PSF = "dipole:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01"


def test_the_simulated_rig_states_its_cameras_own_values() -> None:
    from labrig.sim.config import WorldConfig

    truth = WorldConfig().sensor  # the simulated sensor's model (labrig/sim/sensor.py)
    noise = load_rig("sim").camera_noise
    assert noise is not None and noise.source == "simulator" and noise.at_gain == 1.0
    assert noise.e_per_count_unit_gain == truth.e_per_count and noise.read_noise_e == truth.read_noise_e
    assert load_rig("bench-template").camera_noise is None  # a template: commented out
    assert parse_rig(SIM_NO_NOISE, "r.toml").camera_noise is None


def test_a_gain_other_than_one_is_recorded_at_unit_gain() -> None:
    # K(g) = K(1) / g (labrig/sim/sensor.py; EMVA 1288 sec. 2.2): 2.5 e-/count stated at gain 2 is 5 at unit gain
    text = SIM.replace("e_per_count = 5.0 ", "e_per_count = 2.5 ").replace("at_gain = 1.0", "at_gain = 2.0")
    text = text.replace('source = "simulator"', 'source = "emva 1288 REPORT"\nreference = "report 7, s/n 1"')
    noise = parse_rig(text, "r.toml").camera_noise
    assert noise is not None and noise.source == "EMVA 1288 report"  # case folded to the listed spelling
    cal = noise.calibration("camera")
    assert cal["e_per_count"] == 5.0 and cal["stated_e_per_count"] == 2.5 and cal["stated_at_gain"] == 2.0
    assert cal["read_noise_e"] == 2.5 and cal["reference"] == "report 7, s/n 1"
    assert cal["stated_in"] == "rig file [devices.camera.noise]"
    assert set(NOISE_SOURCES) >= {"datasheet", "EMVA 1288 report", "photon transfer"}


@pytest.mark.parametrize(("old", "new", "key", "words"), [
    ("e_per_count = 5.0 ", "e_per_count = 0 ", "e_per_count", "a number > 0"),
    ("e_per_count = 5.0 ", 'e_per_count = "5" ', "e_per_count", "electrons per count"),
    ("e_per_count = 5.0 ", "e_per_count = nan ", "e_per_count", "a number > 0"),
    ("read_noise_e = 2.5 ", "read_noise_e = -1 ", "read_noise_e", ">= 0"),
    ("read_noise_e = 2.5 ", "read_noise_e = true ", "read_noise_e", ">= 0"),
    ("at_gain = 1.0", "at_gain = 0.0", "at_gain", "> 0"),
    ('source = "simulator"', 'source = "guess"', "source", "'photon transfer'"),
    ('source = "simulator"', "source = 3", "source", "'datasheet'"),
    ('source = "simulator"', 'source = "datasheet"\nreference = 12', "reference", "must be a string"),
    ("read_noise_e = 2.5 ", "read_noise = 2.5 ", "read_noise", "did you mean 'read_noise_e'"),
])
def test_a_bad_value_names_the_key_its_line_and_the_fix(old: str, new: str, key: str, words: str) -> None:
    assert old in SIM
    bad = SIM.replace(old, new, 1)
    with pytest.raises(ConfigError) as exc:
        parse_rig(bad, "my-rig.toml")
    msg = str(exc.value)
    assert msg.startswith("my-rig.toml:") and HEAD in msg and (f"{key} =" in msg or repr(key) in msg), msg
    assert words in msg, msg
    lines = bad.splitlines()
    assert lines[exc.value.line - 1].startswith(f"{key} ="), (exc.value.line, msg)


def test_a_missing_key_or_a_value_not_a_table_is_named() -> None:
    with pytest.raises(ConfigError, match=r"\[devices\.camera\.noise\] needs read_noise_e"):
        parse_rig(SIM.replace("read_noise_e = 2.5 ", "# read_noise_e = 2.5 "), "r.toml")
    with pytest.raises(ConfigError, match=r"needs source .*'EMVA 1288 report'"):
        parse_rig(SIM.replace('source = "simulator"', ""), "r.toml")
    with pytest.raises(ConfigError, match=r"\[devices\.camera\.noise\] must be a table") as exc:
        parse_rig(SIM_NO_NOISE.replace("pixel_mm = 0.05", "pixel_mm = 0.05\nnoise = 5.0"), "r.toml")
    assert exc.value.line is not None


def _laid_out(spec, rig_config, path=None):
    rig = open_rig(rig_config, session_kind=spec.session_kind)
    try:
        return start_session(spec, rig, path, operator_name="t", memory=path is None)
    finally:
        rig.close()


def test_a_session_records_the_rigs_calibration_at_its_start() -> None:
    spec = load_protocol("polarization-pair")
    s = _laid_out(spec, load_rig("sim"))
    cal = s.calibration("camera")
    assert cal["e_per_count"] == 5.0 and cal["read_noise_e"] == 2.5 and cal["source"] == "simulator"
    assert "reference" not in cal  # None values are not stored
    # a rig that states none records nothing
    assert _laid_out(spec, parse_rig(SIM_NO_NOISE, "r.toml")).calibration("camera") is None


def test_a_session_that_has_a_camera_calibration_keeps_it() -> None:
    s = MemorySession(protocol="p", protocol_text="", operator="t", rig_toml=SIM, steps=[])
    measured = {"e_per_count": 4.8, "read_noise_e": 2.6, "source": "photon transfer"}
    s.set_calibration("camera", measured)
    assert record_camera_noise(s, load_rig("sim")) is False
    assert s.calibration("camera") == measured


def test_resume_records_it_where_the_start_was_cut_and_keeps_it(tmp_path: Path, monkeypatch) -> None:
    spec = load_protocol("polarizer-calibration")
    cut = tmp_path / "cut.h5"
    with monkeypatch.context() as m:  # killed after the layout, before the calibration was written
        m.setattr(run_mod, "record_camera_noise", lambda *a: False)
        _laid_out(spec, load_rig("sim"), cut).close()
    with open_session(cut) as s:
        assert s.calibration("camera") is None
    resumed = resume_protocol(cut, progress=False, handle_sigint=False)
    assert resumed.status == "complete" and resumed.calibration("camera")["source"] == "simulator"
    resumed.close()
    # an aborted run's resume keeps what the session recorded (here changed by hand to a measured one)
    part = tmp_path / "part.h5"
    s = _laid_out(spec, load_rig("sim"), part)
    s.set_calibration("camera", {"e_per_count": 4.9, "read_noise_e": 2.4, "source": "photon transfer"})
    s.close()
    resumed = resume_protocol(part, progress=False, handle_sigint=False)
    assert resumed.status == "complete"
    assert resumed.calibration("camera") == {"e_per_count": 4.9, "read_noise_e": 2.4, "source": "photon transfer"}
    resumed.close()


@pytest.mark.parametrize("stated", [True, False])
def test_labrig_run_then_translucency_says_the_noise_model(tmp_path: Path, capsys, stated: bool) -> None:
    from labrig.ui.cli import main

    rig = tmp_path / "rig.toml"
    rig.write_text(SIM if stated else SIM_NO_NOISE, encoding="utf-8")
    out = tmp_path / "s.h5"
    run_protocol(load_protocol("polarization-pair"), parse_rig(rig.read_text(), str(rig)), out,
                 progress=False, handle_sigint=False).close()
    capsys.readouterr()
    assert main(["translucency", str(out), "--sample", "skin", "-o", str(tmp_path / "o.tif"), "--source-psf", PSF,
                 "--scale", "1.5", "--basis", "default"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("noise model: ")]
    assert len(lines) == 1, lines
    if stated:
        assert lines[0].startswith("noise model: the sensor's noise per pixel from the session's camera calibration "
                                   "(5 e-/count at unit gain, read noise 2.5 e-; source: simulator)"), lines
    else:
        assert "camera calibration" not in lines[0], lines  # the image's own a x + b, or the white level
    # --mask all takes one white level per map, and says that it does not use the calibration
    assert main(["translucency", str(out), "--sample", "skin", "--mask", "all", "-o", str(tmp_path / "a.tif"),
                 "--source-psf", PSF, "--scale", "1.5", "--basis", "default"]) == 0
    text = capsys.readouterr().out
    assert "noise model: one white level per map, estimated from the map itself (--mask all)" in text
    assert ("is not used on this path" in text) == stated


def test_the_simulator_as_source_must_state_the_worlds_sensor(tmp_path: Path) -> None:
    import dataclasses
    import json

    from labrig.errors import RigOpenError
    from labrig.sim.config import WorldConfig

    cfg = WorldConfig()
    cfg = dataclasses.replace(cfg, sensor=dataclasses.replace(cfg.sensor, width=64, height=48, e_per_count=2.0))
    world = tmp_path / "world.toml"
    world.write_text(cfg.to_toml(), encoding="utf-8")
    text = SIM.replace("instant = true", f"instant = true\nworld_config = {json.dumps(str(world))}", 1)
    with pytest.raises(RigOpenError, match=r"camera.noise: e_per_count = 5 .* sensor has 2 e-/count .*make them"):
        open_rig(parse_rig(text, "r.toml")).close()
    # a datasheet's values on the simulated rig are the user's to state (e.g. to try a wrong one)
    open_rig(parse_rig(text.replace('source = "simulator"', 'source = "datasheet"'), "r.toml")).close()
    open_rig(parse_rig(text.replace("e_per_count = 5.0 ", "e_per_count = 2.0 "), "r.toml")).close()
