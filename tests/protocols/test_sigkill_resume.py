"""A protocol run survives SIGKILL at any moment, and resume completes it exactly (issue 4, "Done when").

``labrig run PROTOCOL --rig RIG -o S.h5 --no-progress`` runs a small protocol (polarizer calibration, a
white, two phantoms with pair and a one-line PSF) on a small-world simulated rig and is killed with SIGKILL
at seeded random moments spread over the whole run (the run time is measured first, on an uninterrupted
reference run). Each killed session is then checked as it lies on disk (it opens, ``verify()`` finds no
damage, every capture the process reported complete before the kill is there with the same sha256, and the
step the file says was running is the one the last reported capture belongs to), resumed with
``labrig resume S.h5`` (which is itself killed at a random moment, up to three times per chain, then resumed
to the end), and the completed session is compared capture for capture with the reference: kind, sample, step,
frame sha256, per-frame metadata except timestamps (after a resume the mount starts from home, so moves
take other times), and attributes, with references between captures (a PSF frame's dark) by position.

Kills that land before the session file exists (argument parsing, opening the rig) are counted apart: the
resume of such a path must fail cleanly (exit 1, a ``labrig resume: error:`` line, no traceback). Kills that
come after the process already ended are counted apart too. At least 50 kills must land during a run.

The runs are forked from a warm zygote (helpers/cli_zygote.py) that calls ``labrig.ui.cli.main`` with the
command line above, so that a kill costs a fork, not an interpreter start; two zygotes run chains side by
side. One reference run and one resume also go through a real ``python -m labrig`` subprocess.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _labrig_testing.sessions import session_digest, write_small_world

from labrig.session import open_session

pytestmark = pytest.mark.slow

ZYGOTE = Path(__file__).parent / "helpers" / "cli_zygote.py"
SIM_RIG = Path(__file__).resolve().parents[2] / "labrig" / "rigs" / "sim.toml"
SEED = 20261213
MIN_KILLS_DURING = 50
MIN_KILLS_DURING_FIRST_RUN = 16  # of those, kills of a first run (spread over the whole protocol)
MAX_CHAINS = 48
WORKERS = 2
RESUME_KILLS = 3  # kills of the resumed run per chain, each at a random moment

PROTOCOL = """[protocol]
name = "kill-small"
description = "A small protocol for the SIGKILL test: calibration, white, two phantoms with pair and PSF."

[[step]]
type = "polarizer_calibration"
sample = "phantom_0.5"
step_deg = 15

[[step]]
type = "white"

[[series]]
samples = ["phantom_0.5", "phantom_0.05"]
steps = [
  { type = "change_sample" },
  { type = "pair" },
  { type = "psf", lines = ["red"], power_mw = 2.0, max_frames = 4 },
]
"""


def write_small_rig(folder: Path) -> tuple[Path, Path]:
    """A small world (:data:`SMALL_SENSOR` at 0.1 mm per pixel: the shipped field of view at a quarter of
    the pixels) and the shipped sim rig pointed at it. Returns (rig path, protocol path)."""
    world = write_small_world(folder)
    text = SIM_RIG.read_text(encoding="utf-8")
    assert "instant = true" in text and "pixel_mm = 0.05" in text
    text = text.replace("instant = true", f"instant = true\nworld_config = {json.dumps(str(world))}", 1)
    text = text.replace("pixel_mm = 0.05", "pixel_mm = 0.1")
    rig = folder / "small-rig.toml"
    rig.write_text(text, encoding="utf-8")
    proto = folder / "kill-small.toml"
    proto.write_text(PROTOCOL, encoding="utf-8")
    return rig, proto


class Zygote:
    """The helper process; ``run`` forks one CLI run and kills it after ``delay`` s (None: lets it end)."""

    def __init__(self) -> None:
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
        self.proc = subprocess.Popen([sys.executable, str(ZYGOTE)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, env=env)
        assert self.proc.stdout is not None
        first = self.proc.stdout.readline().strip()
        assert first == "ready", f"zygote said {first!r}"

    def run(self, argv: list[str], out: Path, report: Path, delay: float | None) -> tuple[int, int, float]:
        """Returns (signal, exit code, seconds from fork to end)."""
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps({"argv": argv, "out": str(out), "report": str(report),
                                          "delay": delay}) + "\n")
        self.proc.stdin.flush()
        first = self.proc.stdout.readline().split()
        assert first and first[0] == "pid", f"zygote said {first}"
        last = self.proc.stdout.readline().split()
        assert last and last[0] == "exit", f"zygote said {last}"
        return int(last[2]), int(last[3]), float(last[4])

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


def reported(report: Path) -> list[tuple[str, str, str]]:
    """(name, sha256, step) of every capture the killed processes reported complete, in order."""
    if not report.exists():
        return []
    return [tuple(line.split()[1:4]) for line in report.read_text().splitlines()  # type: ignore[misc]
            if line.startswith("CAP ")]


def check_killed(path: Path, report: Path) -> str:
    """What lies on disk after a kill is sound; returns the session status."""
    s = open_session(path, "r")
    try:
        assert s.verify() == [], f"{path}: {[str(p) for p in s.verify()]}"
        present = {c.name: c.checksum for c in s.captures(superseded=True)}
        caps = reported(report)
        for name, sha, _step in caps:
            assert present.get(name) == sha, f"{path}: capture {name} was reported complete but is " \
                                             f"{'missing' if name not in present else 'different'}"
        steps = {r.id: r.status for r in s.steps}
        if s.status != "complete" and caps and steps[caps[-1][2]] not in ("done", "skipped", "failed"):
            # the last capture's step had not finished: the file must say that it was running
            assert s.current_step == caps[-1][2], (s.current_step, caps[-1])
        order = [r.id for r in s.steps]
        if s.current_step is not None:
            before = order[:order.index(s.current_step)]
            assert all(steps[i] in ("done", "skipped") for i in before), steps
        return s.status
    finally:
        s.close()


class Tally:
    """Counts of kill outcomes, and the durations of the runs and resumes that ended (for the schedule)."""

    def __init__(self, t_ref: float) -> None:
        self.durations: dict[str, list[float]] = {"run": [t_ref], "resume": [0.6 * t_ref]}
        self.lock = threading.Lock()
        self.during_run = 0
        self.during_resume = 0
        self.before_file = 0
        self.after_end = 0
        self.chains = 0
        self.compared = 0
        self.errors: list[BaseException] = []

    def expected(self, what: str) -> float:
        with self.lock:
            return float(np.median(self.durations[what]))

    @property
    def during(self) -> int:
        return self.during_run + self.during_resume


def chain(z: Zygote, i: int, folder: Path, rig: Path, proto: Path, ref: list[Any], tally: Tally) -> None:
    """One session: run killed at a random moment, resume killed at random moments, resume to the end."""
    rng = np.random.default_rng([SEED, i])
    path = folder / f"c{i:02d}.h5"
    report = folder / f"c{i:02d}.report"
    run_argv = ["run", str(proto), "--rig", str(rig), "-o", str(path), "--no-progress"]
    resume_argv = ["resume", str(path), "--no-progress"]
    # Kill moments are seeded fractions of the expected duration, which is the median of the runs (and
    # resumes) that ended so far on this machine: the load of a shared machine changes how long a run takes.
    d1 = float(rng.uniform(0.0, 1.0)) * tally.expected("run")
    sig, code, elapsed = z.run(run_argv, folder / f"c{i:02d}.run.out", report, d1)
    if sig == 0:  # it ended before the kill came
        assert code == 0, (folder / f"c{i:02d}.run.out").read_text()
        with tally.lock:
            tally.after_end += 1
            tally.durations["run"].append(elapsed)
        return
    assert sig == 9
    if not path.exists():
        # Killed before the session file was laid out: there is nothing to resume, and resume says so.
        out = folder / f"c{i:02d}.noresume.out"
        sig, code, _ = z.run(resume_argv, out, report, None)
        text = out.read_text()
        assert (sig, code) == (0, 1) and "labrig resume: error:" in text and "Traceback" not in text, text
        assert reported(report) == []
        with tally.lock:
            tally.before_file += 1
        return
    check_killed(path, report)
    with tally.lock:
        tally.during_run += 1
    for k in range(RESUME_KILLS):
        out = folder / f"c{i:02d}.resume{k}.out"
        sig, code, elapsed = z.run(resume_argv, out, report, float(rng.uniform(0.0, 1.0)) * tally.expected("resume"))
        if sig == 0:
            with tally.lock:
                tally.durations["resume"].append(elapsed)
            break
        check_killed(path, report)
        with tally.lock:
            tally.during_resume += 1
    else:
        out = folder / f"c{i:02d}.resume.out"
        sig, code, elapsed = z.run(resume_argv, out, report, None)
        with tally.lock:
            tally.durations["resume"].append(elapsed)
    assert (sig, code) == (0, 0), out.read_text()
    s = open_session(path, "r")
    try:
        assert s.status == "complete" and s.verify() == []
        assert session_digest(s) == ref, f"chain {i}: the resumed session differs from the uninterrupted one"
        present = {c.name: c.checksum for c in s.captures(superseded=True)}
        for name, sha, _step in reported(report):
            assert present.get(name) == sha, f"chain {i}: reported capture {name} is gone after resume"
    finally:
        s.close()
    with tally.lock:
        tally.compared += 1


def test_sigkill_at_random_moments_then_resume_equals_uninterrupted(tmp_path: Path) -> None:
    rig, proto = write_small_rig(tmp_path)
    zygotes = [Zygote() for _ in range(WORKERS)]
    try:
        ref_path = tmp_path / "reference.h5"
        sig, code, t_ref = zygotes[0].run(["run", str(proto), "--rig", str(rig), "-o", str(ref_path),
                                           "--no-progress"], tmp_path / "ref.out", tmp_path / "ref.report", None)
        assert (sig, code) == (0, 0), (tmp_path / "ref.out").read_text()
        with open_session(ref_path, "r") as s:
            assert s.status == "complete" and s.verify() == []
            ref = session_digest(s)
        assert len(ref) >= 10, "the protocol must produce enough captures to kill between"

        tally = Tally(t_ref)
        counter = iter(range(MAX_CHAINS))
        next_lock = threading.Lock()

        def worker(z: Zygote) -> None:
            while True:
                with tally.lock:
                    if tally.errors or (tally.during >= MIN_KILLS_DURING
                                        and tally.during_run >= MIN_KILLS_DURING_FIRST_RUN):
                        return
                with next_lock:
                    i = next(counter, None)
                if i is None:
                    return
                try:
                    chain(z, i, tmp_path, rig, proto, ref, tally)
                except BaseException as err:  # re-raised in the test's thread
                    with tally.lock:
                        tally.errors.append(err)
                    return
                with tally.lock:
                    tally.chains += 1

        t0 = time.monotonic()
        threads = [threading.Thread(target=worker, args=(z,)) for z in zygotes]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if tally.errors:
            raise tally.errors[0]
        wall = time.monotonic() - t0
        print(f"\nreference run {t_ref:.2f} s; {tally.chains} chains in {wall:.1f} s: kills during a run "
              f"{tally.during_run}, during a resume {tally.during_resume}, before the session file "
              f"{tally.before_file}, after the end {tally.after_end}; {tally.compared} resumed sessions equal "
              "the reference")
        assert tally.during >= MIN_KILLS_DURING, vars(tally)
        assert tally.during_run >= MIN_KILLS_DURING_FIRST_RUN, vars(tally)
        assert tally.compared == tally.during_run
    finally:
        for z in zygotes:
            z.close()


def test_real_cli_subprocess_killed_then_resumed(tmp_path: Path) -> None:
    """The same through real ``python -m labrig`` processes: one kill in the middle, one resume."""
    rig, proto = write_small_rig(tmp_path)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    ref_path = tmp_path / "ref.h5"
    done = subprocess.run([sys.executable, "-m", "labrig", "run", str(proto), "--rig", str(rig), "-o",
                           str(ref_path), "--no-progress"], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    with open_session(ref_path, "r") as s:
        ref = session_digest(s)
    path = tmp_path / "killed.h5"
    proc = subprocess.Popen([sys.executable, "-m", "labrig", "run", str(proto), "--rig", str(rig), "-o",
                             str(path), "--no-progress"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=env)
    try:
        # Kill once the run is under way: after its third capture is committed (the journal grows).
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            if path.exists():
                with open_session(path, "r") as s:
                    if len(s.captures(superseded=True)) >= 3:
                        break
            time.sleep(0.02)
        proc.kill()
    finally:
        proc.wait()
    assert proc.returncode == -9, "the run ended before it could be killed"
    with open_session(path, "r") as s:
        assert s.status == "running"
        assert [str(p) for p in s.verify()] == []
        assert len(s.captures(superseded=True)) >= 3
    resumed = subprocess.run([sys.executable, "-m", "labrig", "resume", str(path), "--no-progress"],
                             capture_output=True, text=True, env=env, timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    with open_session(path, "r") as s:
        assert s.status == "complete" and s.verify() == []
        assert session_digest(s) == ref
