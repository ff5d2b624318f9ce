"""The archive's modules import one another in one direction only: no cycle, not even through a lazy import."""

from __future__ import annotations

import ast
from pathlib import Path

LABRIG = Path(__file__).resolve().parents[2] / "labrig"
ARCHIVE = ["session", "archive.core", "archive.checks", "archive.records", "archive.store_hdf5", "archive.store_memory",
           "archive.h5layout", "archive.wal", "archive.salvage", "archive.h5meta"]


def _imported(name: str) -> set[str]:
    """The archive modules ``labrig.<name>`` imports anywhere in its body (``import`` or ``from``)."""
    tree = ast.parse((LABRIG / f"{name.replace('.', '/')}.py").read_text(encoding="utf-8"))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            mods = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            mods = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        out |= {m.removeprefix("labrig.") for m in mods if m.startswith("labrig.")} & set(ARCHIVE)
    return out - {name}


def test_the_archive_modules_import_without_a_cycle() -> None:
    graph = {name: _imported(name) for name in ARCHIVE}
    order: list[str] = []
    left = dict(graph)
    while left:  # Kahn: take the modules whose imports are all taken
        ready = sorted(n for n, deps in left.items() if deps <= set(order))
        assert ready, f"import cycle among {sorted(left)}: {[(n, sorted(left[n] - set(order))) for n in left]}"
        order += ready
        for n in ready:
            del left[n]
    assert order[-1] == "session"  # the public module is on top; nothing in the archive imports it


def test_the_salvage_reads_parts_without_the_store() -> None:
    assert "archive.store_hdf5" not in _imported("archive.salvage")
