"""Rig files: the shipped ones parse, and each kind of mistake is refused with its line and the fix."""

from __future__ import annotations

import pytest

from labrig.errors import ConfigError
from labrig.rig import load_rig, parse_rig, shipped_rigs

GOOD = """
[rig]
name = "t"

[devices.analyzer]
kind = "rotator"
driver = "elliptec"
port = "/dev/ttyUSB0"

[devices.laser_red]
kind = "laser"
driver = "obis"
port = "/dev/ttyACM0"
line = "red"
wavelength_nm = 637
channels = ["R"]
max_mw_phantom = 5.0
max_mw_subject = 1.0

[devices.camera]
kind = "camera"
driver = "opencv"
pixel_mm = 0.02
"""


def test_shipped_rigs_parse() -> None:
    assert {"sim", "bench-template"} <= set(shipped_rigs())
    sim = load_rig("sim")
    assert sim.simulated and sim.rotator == "analyzer" and sim.camera == "camera"
    assert set(sim.lines) == {"red", "green", "blue"}
    assert sim.lines["red"].cap_mw("subject") < sim.lines["red"].cap_mw("phantom")
    tmpl = load_rig("bench-template")
    assert not tmpl.simulated


def test_good_file() -> None:
    cfg = parse_rig(GOOD, "good.toml")
    assert cfg.pixel_mm == 0.02
    assert cfg.lines["red"].channels == ("R",)


@pytest.mark.parametrize(("old", "new", "line", "words"), [
    ('driver = "obis"', 'driver = "obsi"', 12, "known drivers"),
    ('kind = "rotator"', 'kind = "rotor"', 6, "kind"),
    ("max_mw_subject = 1.0", "max_mw_subject = 9.0", 18, "max_mw_subject <= max_mw_phantom"),
    ('channels = ["R"]', 'channels = ["X"]', 16, "channels"),
    ("pixel_mm = 0.02", "pixel_mm = -1", 23, "pixel scale"),
    ("wavelength_nm = 637", "wavelength_nm = 6370", 15, "wavelength"),
    ('[rig]\nname = "t"', '[rig]\nname = "t"\n[bogus]', 4, "unknown table"),
])
def test_mistakes_name_line_and_fix(old: str, new: str, line: int, words: str) -> None:
    text = GOOD.replace(old, new)
    assert text != GOOD
    with pytest.raises(ConfigError) as exc:
        parse_rig(text, "bad.toml")
    assert exc.value.source == "bad.toml"
    assert exc.value.line == line
    assert words in str(exc.value)


def test_toml_syntax_error_has_line() -> None:
    with pytest.raises(ConfigError) as exc:
        parse_rig(GOOD.replace('name = "t"', 'name = "t'), "bad.toml")
    assert exc.value.line == 3


def test_unknown_rig_name_lists_shipped() -> None:
    with pytest.raises(ConfigError, match="sim"):
        load_rig("no-such-rig")


@pytest.mark.parametrize(("extra", "words"), [
    ('[rig]\nname = "t"\nanalyser = "analyzer"\n', "no key 'analyser'; did you mean 'analyzer'?"),
    ('[simulation]\nseed = "abc"\n', "seed = 'abc' must be a int"),
    ('[simulation]\nsed = 3\n', "no key 'sed'; did you mean 'seed'?"),
])
def test_unknown_or_mistyped_keys_name_the_nearest(extra: str, words: str) -> None:
    text = GOOD.replace('[rig]\nname = "t"\n', "", 1) + extra
    with pytest.raises(ConfigError) as exc:
        parse_rig(text, "r.toml")
    assert words in str(exc.value) and exc.value.line is not None
