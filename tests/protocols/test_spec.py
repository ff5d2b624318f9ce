"""Protocol files are validated before any device moves: shipped ones parse; mistakes name line and fix."""

from __future__ import annotations

import pytest

from labrig.errors import ConfigError
from labrig.protocols import dry_run, load_protocol, parse_protocol, shipped_protocols

BASE = """[protocol]
name = "t"

[[step]]
type = "pair"
sample = "skin"
repeats = 2

[[series]]
samples = ["a", "b"]
steps = [
  { type = "change_sample" },
  { type = "psf", lines = ["red"], power_mw = 1.0 },
]
"""


def test_shipped_protocols_parse_and_plan() -> None:
    names = set(shipped_protocols())
    assert {"polarizer-calibration", "dark-white", "polarization-pair", "psf-spot", "phantom-series",
            "subject-calibration"} <= names
    for n in names:
        spec = load_protocol(n)
        lines, frames, seconds = dry_run(spec)
        assert len(lines) == len(spec.steps) and frames > 0 and seconds > 0


def test_series_expands_per_sample_in_file_order() -> None:
    spec = parse_protocol(BASE, "t.toml")
    assert [s.id for s in spec.steps] == ["skin:pair", "a:change_sample", "a:psf", "b:change_sample", "b:psf"]
    assert spec.steps[2].params["sample"] == "a"
    assert spec.steps[2].params["factor"] == 4.0  # defaults filled in


def test_phantom_series_is_the_papers_five() -> None:
    spec = load_protocol("phantom-series")
    assert [s.sample for s in spec.steps if s.type == "psf"] == [
        "phantom_0.5", "phantom_0.2", "phantom_0.15", "phantom_0.1", "phantom_0.05"]


def test_subject_protocol_has_code_budget_and_sites() -> None:
    spec = load_protocol("subject-calibration")
    assert spec.session_kind == "subject" and spec.budget_mj and spec.subject_code == "S001"
    assert all(s.kind in ("subject", "reference") for s in spec.samples.values())


@pytest.mark.parametrize(("old", "new", "line", "words"), [
    ('type = "pair"', 'type = "pear"', 4, "unknown step type"),
    ("repeats = 2", "repeats = 0", 7, "at least 1"),
    ("repeats = 2", 'repeats = "2"', 7, "must be a int"),
    ("repeats = 2", "repeatz = 2", 7, "has no field 'repeatz'"),
    ('sample = "skin"\n', "", 4, "needs sample"),
    ("power_mw = 1.0", "power_mw = -1.0", 13, "positive"),
    ('name = "t"', 'name = "t"\n[extra]', 3, "unknown table"),
    ('name = "t"', 'name = "t"\ndescriptoin = "x"', 3, "no key 'descriptoin'; did you mean 'description'?"),
    ("power_mw = 1.0", "powr_mw = 1.0", 13, "no field 'powr_mw'; did you mean 'power_mw'?"),
])
def test_mistakes_name_line_and_fix(old: str, new: str, line: int, words: str) -> None:
    text = BASE.replace(old, new, 1)
    assert text != BASE
    with pytest.raises(ConfigError) as exc:
        parse_protocol(text, "p.toml")
    assert exc.value.source == "p.toml" and exc.value.line == line, str(exc.value)
    assert words in str(exc.value)


def test_subject_protocol_refuses_names() -> None:
    text = load_protocol("subject-calibration").text.replace('code = "S001"', 'code = "S001"\nname = "Jane Doe"')
    with pytest.raises(ConfigError, match="no names or birth dates"):
        parse_protocol(text, "s.toml")


def test_subject_code_must_be_pseudonymous() -> None:
    text = load_protocol("subject-calibration").text.replace('code = "S001"', 'code = "Jane Doe 1980-01-01"')
    with pytest.raises(ConfigError, match="pseudonymous"):
        parse_protocol(text, "s.toml")


def test_subject_table_keys_are_checked() -> None:
    text = load_protocol("subject-calibration").text.replace("budget_mj = 60.0", "budget_mJ = 60.0", 1)
    with pytest.raises(ConfigError, match="no key 'budget_mJ'; did you mean 'budget_mj'"):
        parse_protocol(text, "s.toml")


@pytest.mark.parametrize(("power", "words"), [("6.0", "exceeds the phantom cap of line red (5 mW"),
                                              ("nan", "must be a finite number"),
                                              ("inf", "must be a finite number")])
def test_dry_run_checks_laser_power_against_the_rig(tmp_path, capsys, power: str, words: str) -> None:
    from labrig.ui.cli import main

    proto = tmp_path / "p.toml"
    proto.write_text(BASE.replace("power_mw = 1.0", f"power_mw = {power}"), encoding="utf-8")
    assert main(["run", str(proto), "--rig", "sim", "--dry-run"]) == 1
    err = capsys.readouterr().err
    assert words in err and f"{proto}:" in err


def test_subject_cap_applies_to_subject_protocols() -> None:
    from labrig.protocols import check_against_rig
    from labrig.rig import load_rig

    text = load_protocol("subject-calibration").text.replace("power_mw = 0.5", "power_mw = 2.0")
    with pytest.raises(ConfigError, match="exceeds the subject cap"):
        check_against_rig(parse_protocol(text, "s.toml"), load_rig("sim"))
