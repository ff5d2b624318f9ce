"""The free-disk check before a run or a resume captures anything (issue 13, item 6): the disk's free space is
faked (shutil.disk_usage patched) and the refusal names what is needed, what is free and the folder; nothing is
written; --skip-disk-check overrides it."""

from __future__ import annotations

import contextlib
import io
from collections import namedtuple
from pathlib import Path
from unittest import mock

import pytest

from labrig.cli import main
from labrig.ui.commands import _disk

Usage = namedtuple("Usage", "total used free")


def run(argv: list[str], free: int) -> tuple[int, str]:
    out = io.StringIO()
    with mock.patch.object(_disk.shutil, "disk_usage", return_value=Usage(10**12, 10**12 - free, free)), \
            contextlib.redirect_stderr(out), contextlib.redirect_stdout(out):
        rc = main(argv)
    return rc, out.getvalue()


def test_needed_bytes_is_twice_the_raw_frames_plus_the_margin() -> None:
    # 30 frames of 640 x 480 16-bit counts: 18,432,000 bytes raw, twice at the end, plus 64 MiB
    assert _disk.needed_bytes(30, 640, 480) == 2 * 18_432_000 + 67_108_864
    assert _disk.needed_bytes(0, 640, 480) == _disk.MARGIN_BYTES


def test_a_run_the_disk_cannot_hold_is_refused_before_anything_is_written(tmp_path: Path) -> None:
    out = tmp_path / "s.h5"
    rc, msg = run(["run", "polarization-pair", "--rig", "sim", "-o", str(out), "--no-progress"], free=10**7)
    assert rc == 1 and "Traceback" not in msg
    # the dry run plans at most 30 frames; the simulated sensor is 640 x 480
    assert "needs up to 104 MB (30 frames of 640 x 480 pixels" in msg, msg
    assert f"{tmp_path} has 10 MB free" in msg and "--skip-disk-check" in msg, msg
    assert list(tmp_path.iterdir()) == []


def test_just_enough_space_runs_and_the_override_runs_anyway(tmp_path: Path) -> None:
    need = _disk.needed_bytes(30, 640, 480)
    rc, msg = run(["run", "polarization-pair", "--rig", "sim", "-o", str(tmp_path / "a.h5"), "--no-progress"],
                  free=need)
    assert rc == 0 and "complete, 6 captures" in msg, msg
    rc, msg = run(["run", "polarization-pair", "--rig", "sim", "-o", str(tmp_path / "b.h5"), "--no-progress",
                   "--skip-disk-check"], free=need - 1)
    assert rc == 0 and "complete" in msg, msg
    # the session is well inside the estimate (an upper bound)
    assert (tmp_path / "a.h5").stat().st_size < need / 2


def test_a_rig_without_a_frame_size_is_checked_with_the_assumed_sensor(tmp_path: Path) -> None:
    rc, msg = run(["run", "polarization-pair", "--rig", "bench-template", "-o", str(tmp_path / "s.h5")],
                  free=10**9)
    assert rc == 1 and "assumed 6000 x 4000" in msg and "resolution = [WIDTH, HEIGHT]" in msg, msg
    rig = Path(__file__).resolve().parents[2] / "labrig" / "rigs" / "bench-template.toml"
    text = rig.read_text(encoding="utf-8").replace("pixel_mm = 0.02", "pixel_mm = 0.02\nresolution = [100, 100]")
    mine = tmp_path / "rig.toml"
    mine.write_text(text, encoding="utf-8")
    rc, msg = run(["run", "polarization-pair", "--rig", str(mine), "-o", str(tmp_path / "s.h5")], free=10**6)
    assert rc == 1 and "of 100 x 100 pixels, from the rig" in msg, msg


@pytest.mark.parametrize("bad", ["[0, 10]", "[10]", '["a", "b"]', "[1.5, 2]", "100"])
def test_a_bad_resolution_names_its_line(bad: str) -> None:
    from labrig.errors import ConfigError
    from labrig.rig import parse_rig, rig_text

    text = rig_text("bench-template")[0].replace("pixel_mm = 0.02", f"pixel_mm = 0.02\nresolution = {bad}")
    with pytest.raises(ConfigError, match="resolution") as exc:
        parse_rig(text, "r.toml")
    assert text.splitlines()[exc.value.line - 1].startswith("resolution")


def test_a_resume_checks_the_frames_it_has_left(tmp_path: Path) -> None:
    from labrig.protocols import load_protocol, start_session
    from labrig.rig import open_rig

    path = tmp_path / "s.h5"
    with open_rig("sim") as rig:
        start_session(load_protocol("polarization-pair"), rig, path).close()  # created, nothing captured
    before = sorted(p.name for p in tmp_path.iterdir())
    rc, msg = run(["resume", str(path), "--no-progress"], free=10**7)
    assert rc == 1 and "(30 frames of 640 x 480 pixels" in msg and "--skip-disk-check to resume" in msg, msg
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_the_demo_checks_the_disk_before_it_writes(tmp_path: Path) -> None:
    from labrig.protocols import dry_run, load_protocol

    frames = dry_run(load_protocol("demo"))[1]
    out = tmp_path / "demo"
    with mock.patch("labrig.ui.demo.run_demo", side_effect=AssertionError("the demo started")):
        rc, msg = run(["demo", "-o", str(out), "--no-mc", "--no-progress"], free=10**7)
    assert rc == 1 and f"({frames} frames of 640 x 480 pixels" in msg and "--skip-disk-check to run the demo anyway" in msg, msg
    assert not out.exists()
