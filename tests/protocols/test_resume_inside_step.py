"""A resumed session takes the same captures as an uninterrupted one, after a kill at any moment (issue 13,
item 3): resume continues inside the step that was running, at its next capture.

A phantom series on the small simulated rig (every step kind: polarizer calibration, darks, white, sample
changes, pairs with repeats and one-line PSF brackets) runs once uninterrupted, then again, killed with
SIGKILL right after its k-th journal record (what a kill anywhere until the next record leaves on disk:
inside a bracket, between a dark and the exposure it serves, after a laser's energy was charged) or as its
g-th frame is asked for; then ``labrig resume`` runs it to the end (in the chains, itself killed first). The
resumed session must hold the same captures as the uninterrupted one: names, kinds, steps, exposures, frames,
per-frame metadata (timestamps aside) and attributes; no capture is superseded, since no committed capture is
taken again; and the darks the interrupted attempt took are reused, not taken again.

The runs fork from a warm zygote (helpers/commit_kill_zygote.py), so a kill costs a fork. The sweep over
every other record is marked slow; a spread sample of kill points runs with the quick tests.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _labrig_testing.sessions import session_digest, write_small_world

from labrig.session import open_session

ZYGOTE = Path(__file__).parent / "helpers" / "commit_kill_zygote.py"
SIM_RIG = Path(__file__).resolve().parents[2] / "labrig" / "rigs" / "sim.toml"

PROTOCOL = """[protocol]
name = "resume-inside"
description = "A small phantom series: every step kind, brackets with darks, pairs with repeats."

[[step]]
type = "polarizer_calibration"
sample = "phantom_0.5"
step_deg = 15

[[step]]
type = "dark"
exposure_s = [0.001, 0.004]
frames = 1

[[step]]
type = "white"

[[series]]
samples = ["phantom_0.5", "phantom_0.05"]
steps = [
  { type = "change_sample" },
  { type = "pair", repeats = 2 },
  { type = "psf", lines = ["red"], power_mw = 2.0, max_frames = 4 },
]
"""


class Zygote:
    def __init__(self) -> None:
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
        self.proc = subprocess.Popen([sys.executable, str(ZYGOTE)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True, env=env)
        assert self.proc.stdout is not None
        assert self.proc.stdout.readline().strip() == "ready"

    def run(self, argv: list[str], out: Path, *, commit: int | None = None, grab: int | None = None
            ) -> tuple[int, int, int]:
        """(signal, exit code, journal records committed)."""
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps({"argv": argv, "out": str(out), "commit": commit, "grab": grab}) + "\n")
        self.proc.stdin.flush()
        words = self.proc.stdout.readline().split()
        assert words and words[0] == "exit", words
        return int(words[1]), int(words[2]), int(words[3])

    def close(self) -> None:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.close()
        try:
            self.proc.wait(timeout=20)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            self.proc.stdout.close()


def captures_list(s: Any) -> list[tuple[Any, ...]]:
    """What the issue compares: each capture's name, kind, step and exposures, in order."""
    return [(c.name, c.kind, c.step, tuple(float(x) for x in c.per_frame["exposure_s"])) for c in s.captures()]


class World:
    """The rig, protocol, zygote and uninterrupted reference shared by the tests of this module."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        world = write_small_world(folder)
        text = SIM_RIG.read_text(encoding="utf-8")
        text = text.replace("instant = true", f"instant = true\nworld_config = {json.dumps(str(world))}", 1)
        text = text.replace("pixel_mm = 0.05", "pixel_mm = 0.1")
        self.rig = folder / "rig.toml"
        self.rig.write_text(text, encoding="utf-8")
        self.proto = folder / "resume-inside.toml"
        self.proto.write_text(PROTOCOL, encoding="utf-8")
        self.zygote = Zygote()
        ref = folder / "ref.h5"
        sig, code, self.records = self.zygote.run(self.run_argv(ref), folder / "ref.out")
        assert (sig, code) == (0, 0), (folder / "ref.out").read_text()
        self.grabs = self._count_grabs()
        with open_session(ref, "r") as s:
            assert s.status == "complete" and s.verify() == []
            self.ref_list = captures_list(s)
            self.ref_digest = session_digest(s)
            self.ref_steps = [(r.id, r.status) for r in s.steps]
        self.n = 0

    def run_argv(self, path: Path) -> list[str]:
        return ["run", str(self.proto), "--rig", str(self.rig), "-o", str(path), "--no-progress"]

    def _count_grabs(self) -> int:
        # a run killed at a grab far beyond the end is not killed: it counts nothing, so count in-process
        from labrig.protocols import Runner, parse_protocol
        from labrig.protocols._context import Context
        from labrig.protocols._run import _operator_for, start_session
        from labrig.rig import open_rig, parse_rig

        spec = parse_protocol(PROTOCOL, "resume-inside.toml")
        rig = open_rig(parse_rig(self.rig.read_text(encoding="utf-8"), str(self.rig)), session_kind="phantom")
        count = {"n": 0}
        orig = Context.grab
        try:
            session = start_session(spec, rig, None, operator_name="t", memory=True)
            runner = Runner(spec, rig, session, _operator_for(rig, None, spec), handle_sigint=False)

            def grab(*a: Any, **k: Any) -> Any:
                count["n"] += 1
                return orig(runner.ctx, *a[1:], **k)

            runner.ctx.grab = lambda *a, **k: grab(None, *a, **k)  # type: ignore[method-assign]
            assert runner.run() == "complete"
        finally:
            rig.close()
        return count["n"]

    def kill_and_resume(self, *, commit: int | None = None, grab: int | None = None,
                        again: list[int] | None = None) -> str:
        """Run killed at ``commit`` or ``grab``, resume (killed at each record count of ``again``, counted from
        that resume's start), resume to the end, compare with the reference. Returns what happened."""
        self.n += 1
        path = self.folder / f"k{self.n:03d}.h5"
        out = self.folder / f"k{self.n:03d}"
        sig, code, _ = self.zygote.run(self.run_argv(path), Path(f"{out}.run.out"), commit=commit, grab=grab)
        assert sig == 9, f"not killed at commit={commit} grab={grab}: {(sig, code)}"
        if not path.exists():
            return "before the file"
        with open_session(path, "r") as s:
            assert s.verify() == []
            before = {c.name: c.checksum for c in s.captures(superseded=True)}
            step = s.current_step
        for i, k in enumerate(again or []):
            sig, code, _ = self.zygote.run(["resume", str(path), "--no-progress"], Path(f"{out}.again{i}.out"),
                                           commit=k)
            if sig == 0:
                break
        sig, code, _ = self.zygote.run(["resume", str(path), "--no-progress"], Path(f"{out}.resume.out"))
        assert (sig, code) == (0, 0), Path(f"{out}.resume.out").read_text()
        with open_session(path, "r") as s:
            assert s.status == "complete" and s.verify() == []
            where = f"killed at commit={commit} grab={grab} again={again} in step {step}"
            assert captures_list(s) == self.ref_list, where
            assert session_digest(s) == self.ref_digest, where
            assert [(r.id, r.status) for r in s.steps] == self.ref_steps, where
            # nothing committed was taken again: every capture the kill left is kept, none superseded
            assert [c.name for c in s.captures(superseded=True)] == [c.name for c in s.captures()], where
            kept = {c.name: c.checksum for c in s.captures()}
            assert all(kept.get(n) == sha for n, sha in before.items()), where
        return str(step)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[World]:
    w = World(tmp_path_factory.mktemp("resume-inside"))
    try:
        yield w
    finally:
        w.zygote.close()


def _spread(total: int, n: int) -> list[int]:
    return sorted({int(round(x)) for x in np.linspace(1, total - 1, n)})


def test_reference_covers_every_step_kind(world: World) -> None:
    kinds = {c[1] for c in world.ref_list}
    assert {"polarizer_sweep", "dark", "white", "pair", "psf"} <= kinds
    assert len(world.ref_list) >= 12 and world.records > 40


def test_kill_at_spread_records_then_resume_takes_the_same_captures(world: World) -> None:
    steps = {world.kill_and_resume(commit=k) for k in _spread(world.records, 10)}
    assert len(steps) >= 5, steps


def test_kill_inside_brackets_and_while_a_laser_is_on_then_resume(world: World) -> None:
    for g in _spread(world.grabs, 6):
        world.kill_and_resume(grab=g)


def test_resume_killed_again_then_resumed_takes_the_same_captures(world: World) -> None:
    for k, again in ((world.records // 3, [12, 7]), (2 * world.records // 3, [9])):
        world.kill_and_resume(commit=k, again=again)


@pytest.mark.slow
def test_kill_after_every_other_record_then_resume_takes_the_same_captures(world: World) -> None:
    # Every second record (the odd ones: about 200 s for all 84 kills was a quarter of the suite's time); the
    # quick tests above kill at spread records and frame grabs besides, and the sweep over all of them passed.
    for k in range(1, world.records, 2):
        world.kill_and_resume(commit=k)
