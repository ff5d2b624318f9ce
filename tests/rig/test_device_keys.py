"""Device tables take only the keys their driver and the rig read, and rig files carry a schema version
(issue 13, item 7): a typo is an error naming the table, the file, the line and the nearest key; a newer schema
is refused naming both versions; a file without ``schema`` reads as schema 1."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from labrig.errors import ConfigError
from labrig.rig import DRIVER_KEYS, DRIVERS, KIND_KEYS, RIG_SCHEMA, parse_rig, rig_text

ROOT = Path(__file__).resolve().parents[2]
SIM, _ = rig_text("sim")
BENCH, _ = rig_text("bench-template")


def _keys_read(path: Path) -> set[str]:
    """The string keys ``from_config`` in ``path`` reads from its ``cfg``: cfg.get("k"), cfg["k"], "k" in cfg,
    config_number(cfg, "k", ...), and the names of a tuple looped over with ``k in cfg`` / ``k not in cfg``."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    fn = next(n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == "from_config")

    def is_cfg(node: ast.AST) -> bool:
        return isinstance(node, ast.Name) and node.id == "cfg"

    def lit(node: ast.AST) -> str | None:
        return node.value if isinstance(node, ast.Constant) and isinstance(node.value, str) else None

    keys: set[str] = set()
    for node in ast.walk(fn):
        if isinstance(node, ast.Call):
            f = node.func
            if isinstance(f, ast.Attribute) and f.attr == "get" and is_cfg(f.value) and node.args:
                keys.add(lit(node.args[0]) or "?")
            if isinstance(f, ast.Name) and f.id == "config_number" and is_cfg(node.args[0]):
                keys.add(lit(node.args[1]) or "?")
        elif isinstance(node, ast.Subscript) and is_cfg(node.value):
            keys.add(lit(node.slice) or "?")
        elif isinstance(node, ast.Compare) and any(is_cfg(c) for c in node.comparators):
            if (k := lit(node.left)) is not None:
                keys.add(k)
        elif isinstance(node, ast.comprehension) and isinstance(node.iter, ast.Tuple):
            if any(isinstance(c, ast.Compare) and any(is_cfg(x) for x in c.comparators) for c in node.ifs):
                keys |= {lit(e) or "?" for e in node.iter.elts}
    return keys


@pytest.mark.parametrize("driver", sorted(set(DRIVERS) - {"sim-camera"}))
def test_the_table_lists_exactly_the_keys_each_driver_reads(driver: str) -> None:
    module = DRIVERS[driver].split(":")[0].removeprefix("labrig.")
    read = _keys_read(ROOT / (module.replace(".", "/") + ".py"))
    assert "?" not in read, f"{driver}: a key read by a computed name; list it in DRIVER_KEYS by hand"
    assert read == DRIVER_KEYS[driver]


def test_the_simulated_camera_allows_the_same_keys() -> None:
    from labrig.sim.camera import _KNOWN_KEYS

    assert DRIVER_KEYS["sim-camera"] | KIND_KEYS["camera"] | {"kind", "driver"} == _KNOWN_KEYS | {"exposure_range_s", "resolution"}


def test_the_shipped_rigs_use_only_known_keys() -> None:
    for text in (SIM, BENCH):
        parse_rig(text, "shipped.toml")


@pytest.mark.parametrize(("text", "old", "new", "table", "near"), [
    (SIM, "address = 0", "adress = 0", "[devices.analyzer]", "address"),
    (SIM, 'channels = ["R"]', 'chanels = ["R"]', "[devices.laser_red]", "channels"),
    (SIM, "slope_mw_per_ma = 0.25", "slope_mw_per_mA = 0.25", "[devices.laser_green]", "slope_mw_per_ma"),
    (SIM, "current_limit_ma = 60.0", "current_limit_ma = 60.0\nmax_mw = 3", "[devices.laser_green]", "max_mw_"),
    (BENCH, 'pattern = "*.dng"', 'patern = "*.dng"', "[devices.camera]", "pattern"),
    (BENCH, "timeout_s = 5.0", "timeout = 5.0", "[devices.analyzer]", "timeout_s"),
    (BENCH, "extinction_ratio = 1e-3", "extinction = 1e-3", "[devices.analyzer]", "extinction_ratio"),
    # a key of another driver: a port means nothing to a USB controller
    (BENCH, 'serial = "M00000000"', 'serial = "M00000000"\nport = "/dev/ttyACM1"', "[devices.laser_green]", None),
])
def test_an_unknown_device_key_names_table_file_line_and_nearest(text, old, new, table, near) -> None:
    assert old in text
    bad = text.replace(old, new, 1)
    bad_key = next(line.split("=")[0].strip() for line in bad.splitlines()
                   if "=" in line and line not in text.splitlines())
    with pytest.raises(ConfigError) as exc:
        parse_rig(bad, "my-rig.toml")
    msg = str(exc.value)
    assert msg.startswith("my-rig.toml:") and table in msg and repr(bad_key) in msg, msg
    lines = bad.splitlines()
    head = next(i for i, line in enumerate(lines, 1) if line.startswith(table))
    assert exc.value.line == next(i for i, line in enumerate(lines, 1) if i > head and re.match(rf"{bad_key} *=", line))
    if near is not None:
        assert f"did you mean '{near}" in msg, msg
    # a session's stored rig is read as the labrig that wrote it accepted it: an unknown key is no error there
    # (a misspelt required key, as chanels for channels, still is: that rig could not have run)
    try:
        parse_rig(bad, "session.h5:/session/rig", stored=True)
    except ConfigError as err:
        assert "has no key" not in str(err) and near == "channels", err


def test_schema_versions() -> None:
    assert RIG_SCHEMA == 1
    for line in ("", "schema = 1\n"):  # a file from before versioning reads as schema 1
        assert parse_rig(line + SIM, "r.toml").name == "labrig simulated bench"
    with pytest.raises(ConfigError) as exc:
        parse_rig(f"schema = {RIG_SCHEMA + 1}\n" + SIM, "new.toml")
    msg = str(exc.value)
    assert exc.value.line == 1 and f"schema {RIG_SCHEMA + 1}" in msg and f"up to schema {RIG_SCHEMA}" in msg
    assert "upgrade labrig" in msg
    for bad in ("0", "-1", '"1"', "1.0", "true", "[1]"):
        with pytest.raises(ConfigError, match="not a schema version") as exc:
            parse_rig(f"schema = {bad}\n" + SIM, "odd.toml")
        assert exc.value.line == 1
