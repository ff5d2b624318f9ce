"""Guardrails of the package layout (docs/design.md, "Layout"): one distribution, subpackages from top-level folders."""

from __future__ import annotations

import ast
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
FOLDERS = {"drivers": "labrig.drivers", "protocols": "labrig.protocols", "analysis": "labrig.analysis",
           "sim": "labrig.sim", "labrig": "labrig"}


def _imports(path: Path) -> list[tuple[str, int]]:
    """Module names a file imports at module level or inside functions (static imports only)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.module, node.lineno))
    return out


def _files(folder: str) -> list[Path]:
    return sorted((ROOT / folder).rglob("*.py"))


@pytest.mark.parametrize("folder", ["analysis"])
def test_analysis_imports_nothing_of_the_rig(folder: str) -> None:
    bad = [f"{p.relative_to(ROOT)}:{ln}: {m}" for p in _files(folder) for m, ln in _imports(p)
           if m.startswith(("labrig.drivers", "labrig.protocols", "labrig.sim", "labrig.session", "labrig.rig",
                            "serial", "usb", "h5py", "cv2", "rawpy"))]
    assert not bad, "analysis must stay arrays in, arrays out:\n" + "\n".join(bad)


def _named_modules(path: Path) -> list[tuple[str, int]]:
    """Dotted module names written as strings (``import_module("labrig.sim.x")``, ``"labrig.sim.x:attr"``):
    imports the static scan does not see."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return [(node.value.split(":")[0], node.lineno) for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str)
            and node.value.startswith("labrig.") and " " not in node.value]


def _below_the_roof(folder: str) -> list[Path]:
    roof = ROOT / "labrig" / "ui"
    return [p for p in _files(folder) if roof not in p.parents]


#: The only places below the roof that name the simulator, and why: the rig's registry of drivers loads a
#: simulated camera and the simulated world by name, for rigs with a [simulation] table (the transports
#: sim:// and the fake pyusb backend come from there); resuming a simulated session rebuilds its world.
SIM_BY_NAME = {("labrig/rig.py", "labrig.sim.camera"), ("labrig/rig.py", "labrig.sim.setup"),
               ("protocols/_run.py", "labrig.sim.config")}


@pytest.mark.parametrize("folder", ["drivers", "protocols", "labrig", "analysis"])
def test_runtime_code_never_imports_the_simulator(folder: str) -> None:
    bad = [f"{p.relative_to(ROOT)}:{ln}: {m}" for p in _below_the_roof(folder) for m, ln in _imports(p)
           if m.startswith("labrig.sim")]
    assert not bad, "reach simulated devices through transports, never by import:\n" + "\n".join(bad)
    named = [f"{p.relative_to(ROOT)}:{ln}: {m}" for p in _below_the_roof(folder) for m, ln in _named_modules(p)
             if m.startswith("labrig.sim") and (str(p.relative_to(ROOT)), m) not in SIM_BY_NAME]
    assert not named, "a module named by string is an import too; add it to SIM_BY_NAME with its reason:\n" + \
        "\n".join(named)


#: Aliases kept for the paths people use (labrig.cli, labrig.demo, python -m labrig).
ROOF_ALIASES = {"labrig/cli.py", "labrig/demo.py", "labrig/__main__.py"}


@pytest.mark.parametrize("folder", ["drivers", "protocols", "labrig", "analysis", "sim"])
def test_nothing_below_the_roof_imports_it(folder: str) -> None:
    """Directions: core < archive, drivers, analysis < pipeline, protocols, sim < roof (labrig.ui)."""
    bad = [f"{p.relative_to(ROOT)}:{ln}: {m}" for p in _below_the_roof(folder)
           if str(p.relative_to(ROOT)) not in ROOF_ALIASES
           for m, ln in _imports(p) + _named_modules(p) if m.startswith("labrig.ui")]
    assert not bad, "the roof (labrig.ui) imports the rest, never the other way:\n" + "\n".join(bad)


def test_analysis_imports_no_archive_or_roof() -> None:
    bad = [f"{p.relative_to(ROOT)}:{ln}: {m}" for p in _files("analysis") for m, ln in _imports(p)
           if m.startswith(("labrig.pipeline", "labrig.ui", "labrig.protocols", "labrig.archive", "labrig.session"))]
    assert not bad, "\n".join(bad)


def test_drivers_never_import_protocols_or_cli() -> None:
    bad = [f"{p.relative_to(ROOT)}:{ln}: {m}" for p in _files("drivers") for m, ln in _imports(p)
           if m.startswith(("labrig.protocols", "labrig.ui", "labrig.session"))]
    assert not bad, "\n".join(bad)


def test_no_bare_top_level_imports() -> None:
    bare = set(FOLDERS) - {"labrig"}
    bad = [f"{p.relative_to(ROOT)}:{ln}: {m}" for folder in FOLDERS for p in _files(folder)
           for m, ln in _imports(p) if m.split(".")[0] in bare]
    assert not bad, "import labrig.<sub>, never the bare folder:\n" + "\n".join(bad)


def test_import_labrig_stays_light() -> None:
    code = ("import sys, labrig, labrig.errors, labrig.rig, labrig.cli, labrig.ui.cli; "
            "heavy = [m for m in ('cv2', 'rawpy', 'usb', 'serial', 'h5py', 'numba', 'matplotlib') if m in sys.modules]; "
            "print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"import labrig loaded heavy modules: {out.stdout.strip()}"


@pytest.mark.slow
def test_wheel_holds_subpackages_and_no_top_level_folders(tmp_path: Path) -> None:
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp_path), str(ROOT)], check=True, capture_output=True)
    wheel = next(tmp_path.glob("labrig-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith((".dist-info", ".data"))}
    assert tops == {"labrig"}, f"wheel has top-level entries {sorted(tops)}"
    for sub in ("labrig/drivers/__init__.py", "labrig/analysis/__init__.py", "labrig/sim/__init__.py",
                "labrig/protocols/__init__.py", "labrig/rigs/sim.toml", "labrig/protocols/shipped/phantom-series.toml"):
        assert sub in names, f"{sub} missing from the wheel"


def test_the_archive_has_no_import_cycle() -> None:
    """The stores and their helpers import the records (labrig.archive.records), never the session back."""
    parts = ["archive/records.py", "archive/store_hdf5.py", "archive/store_memory.py", "archive/salvage.py",
             "archive/h5meta.py", "archive/h5layout.py", "archive/wal.py", "archive/checks.py", "archive/core.py"]
    bad = [f"labrig/{name}:{ln}: {m}" for name in parts for m, ln in _imports(ROOT / "labrig" / name)
           if m == "labrig.session"]
    assert not bad, "\n".join(bad)
