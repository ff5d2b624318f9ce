"""Every step value is checked before anything moves: NaN and infinite numbers are refused naming the key and
its line; values whose arithmetic would overflow are refused; each request is checked against the device's own
range where the rig file states it or the driver reports it (issue 13, items 6 and 8)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from labrig.errors import ConfigError
from labrig.protocols import check_against_rig, dry_run, parse_protocol
from labrig.protocols._step import STEP_TYPES
from labrig.rig import load_rig, parse_rig, rig_text

REQUIRED = {"sample": '"s"', "lines": '["red"]', "exposure_s": "[0.01]"}


def _table(stype: str, **values: str) -> str:
    body = {f.name: REQUIRED[f.name] for f in STEP_TYPES[stype].schema if f.required}
    body |= values
    head = f'[protocol]\nname = "t"\n\n[[step]]\ntype = "{stype}"\n'
    return head + "\n".join(f"{k} = {v}" for k, v in body.items())


def _line_of(text: str, key: str) -> int:
    return next(i for i, ln in enumerate(text.splitlines(), 1) if ln.startswith(f"{key} ="))


NUMERIC = [(t, f.name, f.type_name) for t, cls in sorted(STEP_TYPES.items()) for f in cls.schema
           if f.type_name == "number" or f.name in ("exposure_s", "positions_mm")]


@pytest.mark.parametrize(("stype", "key", "kind"), NUMERIC)
@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_nan_and_inf_are_refused_naming_the_key(stype: str, key: str, kind: str, bad: str) -> None:
    value = bad if kind == "number" else {"exposure_s": f"[0.01, {bad}]", "positions_mm": f"[[0.0, {bad}]]"}[key]
    text = _table(stype, **{key: value})
    with pytest.raises(ConfigError) as exc:
        parse_protocol(text, "p.toml")
    assert f"{key} = " in str(exc.value) and "must be a finite number" in str(exc.value), str(exc.value)
    assert exc.value.source == "p.toml" and exc.value.line == _line_of(text, key)


def test_every_number_field_is_covered() -> None:
    assert {"start_deg", "stop_deg", "step_deg", "power_mw", "exposure_s", "positions_mm"} <= {k for _, k, _ in NUMERIC}


@pytest.mark.parametrize("angle", ["start_deg", "stop_deg", "step_deg"])
def test_a_nan_sweep_angle_is_a_named_error_in_the_dry_run(tmp_path: Path, capsys, angle: str) -> None:
    from labrig.ui.cli import main

    proto = tmp_path / "p.toml"
    proto.write_text(_table("polarizer_calibration", sample='"phantom_0.5"', **{angle: "nan"}), encoding="utf-8")
    assert main(["run", str(proto), "--rig", "sim", "--dry-run"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and f"{angle} = nan must be a finite number" in err and f"{proto}:" in err


@pytest.mark.parametrize(("stype", "values", "key", "words"), [
    ("polarizer_calibration", {"start_deg": "-1e308", "stop_deg": "1e308"}, "stop_deg", "at most 360"),
    ("polarizer_calibration", {"stop_deg": "361"}, "stop_deg", "at most 360"),
    ("polarizer_calibration", {"step_deg": "5e-324"}, "step_deg", "more than 3600 angles"),
    ("polarizer_calibration", {"step_deg": "0.04"}, "step_deg", "at least 0.05 degrees"),
    ("psf", {"factor": "1e300"}, "factor", "at most 100"),
    ("psf", {"max_frames": "100000000"}, "max_frames", "at most 64"),
])
def test_values_that_would_overflow_the_plan_are_refused(stype: str, values: dict[str, str], key: str,
                                                          words: str) -> None:
    text = _table(stype, **values)
    with pytest.raises(ConfigError) as exc:
        parse_protocol(text, "p.toml")
    assert words in str(exc.value) and exc.value.line == _line_of(text, key), str(exc.value)


@pytest.mark.parametrize(("stype", "values", "frames"), [
    ("polarizer_calibration", {"start_deg": "-180", "stop_deg": "180", "step_deg": "0.1"}, 3601),
    ("psf", {"factor": "100", "max_frames": "64"}, 64),
])
def test_the_bounds_themselves_plan_finitely(stype: str, values: dict[str, str], frames: int) -> None:
    spec = parse_protocol(_table(stype, **values), "p.toml")
    _, n, seconds = dry_run(spec)
    assert n == frames and math.isfinite(seconds) and seconds > 0


# -- the devices' own limits ------------------------------------------------------------------------------
def _rig_with_caps(tmp_path: Path, cap_mw: float) -> Path:
    """The shipped simulated rig with every line's phantom cap raised to ``cap_mw`` (above the red OBIS head's
    100 mW, the blue's 50 mW and the green diode's 0.25 mW/mA x (60 - 20) mA = 10 mW at its current limit)."""
    text, _ = rig_text("sim")
    path = tmp_path / "rig.toml"
    path.write_text(text.replace("max_mw_phantom = 5.0", f"max_mw_phantom = {cap_mw}"), encoding="utf-8")
    return path


@pytest.mark.parametrize(("line", "power", "ok", "words"), [
    ("red", "150.0", False, "outside the range of the laser of line red (0..100 mW"),
    ("red", "90.0", True, ""),
    ("blue", "60.0", False, "outside the range of the laser of line blue (0..50 mW"),
    ("green", "12.0", False, "outside the range of the laser of line green (0..10 mW"),
    ("green", "9.0", True, ""),
])
def test_the_dry_run_checks_power_against_the_lasers_own_range(tmp_path: Path, capsys, line: str, power: str,
                                                               ok: bool, words: str) -> None:
    from labrig.ui.cli import main

    rig = _rig_with_caps(tmp_path, 200.0)
    proto = tmp_path / "p.toml"
    proto.write_text(_table("psf", sample='"phantom_0.5"', lines=f'["{line}"]', power_mw=power), encoding="utf-8")
    assert main(["run", str(proto), "--rig", str(rig), "--dry-run"]) == (0 if ok else 1)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    if not ok:
        assert words in err and "power_mw" in err and f"{proto}:" in err, err


@pytest.mark.parametrize(("stype", "values", "words"), [
    ("dark", {"exposure_s": "[0.01, 20.0]"}, "exposure_s = 20 s is outside the range of the camera (1e-05..10 s"),
    ("polarizer_calibration", {"sample": '"phantom_0.5"', "exposure_s": "11"}, "exposure_s = 11 s is outside"),
    ("pair", {"sample": '"phantom_0.5"', "gain": "20"}, "gain = 20 is outside the range of the camera (1..16"),
    ("white", {"gain": "0.5"}, "gain = 0.5 is outside the range of the camera (1..16"),
])
def test_camera_requests_are_checked_against_the_camera(tmp_path: Path, capsys, stype: str,
                                                        values: dict[str, str], words: str) -> None:
    from labrig.ui.cli import main

    proto = tmp_path / "p.toml"
    proto.write_text(_table(stype, **values), encoding="utf-8")
    assert main(["run", str(proto), "--rig", "sim", "--dry-run"]) == 1
    err = capsys.readouterr().err
    assert words in err and f"{proto}:" in err, err


def test_a_run_refuses_before_the_session_is_created(tmp_path: Path, capsys) -> None:
    from labrig.ui.cli import main

    rig = _rig_with_caps(tmp_path, 200.0)
    proto = tmp_path / "p.toml"
    proto.write_text(_table("psf", sample='"phantom_0.5"', power_mw="150.0"), encoding="utf-8")
    out = tmp_path / "s.h5"
    assert main(["run", str(proto), "--rig", str(rig), "-o", str(out), "--no-progress"]) == 1
    assert "outside the range of the laser of line red" in capsys.readouterr().err
    assert not out.exists()


def test_the_rig_files_stated_exposure_range_is_checked_without_opening() -> None:
    text, _ = rig_text("bench-template")
    text = text.replace('pattern = "*.dng"', 'pattern = "*.dng"\nexposure_range_s = [0.001, 1.0]', 1)
    rig = parse_rig(text, "bench.toml")
    check_against_rig(parse_protocol(_table("dark", exposure_s="[0.001, 1.0]"), "p.toml"), rig)
    with pytest.raises(ConfigError, match=r"exposure_s = 2 s is outside the range of the camera \(0.001..1 s, as "
                                          r"bench.toml states it\)"):
        check_against_rig(parse_protocol(_table("dark", exposure_s="[0.01, 2.0]"), "p.toml"), rig)
    check_against_rig(parse_protocol(_table("dark", exposure_s="[20.0]"), "p.toml"), load_rig("sim"))  # not stated
