"""A session survives SIGKILL at any moment (issue 4): kill a writer at >= 50 seeded random moments.

Each chain of kills works on one session file: a writer (forked by the zygote in _sigkill_writer.py) creates
or resumes the session and writes steps and captures until it is SIGKILLed after a random delay; then this
test opens the file and checks that it opens, verify() finds nothing, every capture the writer logged as
complete is there with the same sha256, nothing else is presented but at most the one capture committed
just before the kill (complete and verified), finished steps are done and the step recorded as running is
the one the writer was in. The next writer of the chain resumes the file where the last was killed, so
resumption is killed too. At the end of each chain the session is resumed at the archive level and closed;
one chain is run to completion and compared capture for capture with a session that was never interrupted.
Every fourth chain checksums at close (checksum="close"), so that mode is killed too; the writers log the
sha256 of what they passed in, computed on their side, and the test recomputes it from what it reads.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from labrig.session import frames_checksum, open_session

WRITER = Path(__file__).with_name("_sigkill_writer.py")
_spec = importlib.util.spec_from_file_location("_sigkill_writer", WRITER)
assert _spec is not None and _spec.loader is not None
W = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(W)

N_CHAINS = 12
KILLS_PER_CHAIN = 5
MAX_DELAY_S = 0.4


class Zygote:
    """The helper process; ``run`` forks one writer and kills it after ``delay`` seconds (if still alive)."""

    def __init__(self) -> None:
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
        self.proc = subprocess.Popen([sys.executable, str(WRITER)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, env=env)

    def run(self, path: Path, log: Path, *, durable: bool, mode: str, delay: float,
            checksum: str = "capture") -> tuple[int, int]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(f"{path} {log} {int(durable)} {mode} {delay:.6f} {checksum}\n")
        self.proc.stdin.flush()
        first = self.proc.stdout.readline().split()
        assert first and first[0] == "pid", f"zygote said {first}"
        last = self.proc.stdout.readline().split()
        assert last and last[0] == "exit", f"zygote said {last}"
        return int(last[2]), int(last[3])  # signal, exit code

    def close(self) -> None:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.close()
        try:
            self.proc.wait(timeout=10)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            self.proc.stdout.close()


@pytest.fixture
def zygote():
    z = Zygote()
    yield z
    z.close()


def _events(logs: list[Path]) -> list[list[str]]:
    out: list[list[str]] = []
    for log in logs:
        if log.exists():
            for line in log.read_text().splitlines():
                out.append(line.split())
    return out


def check_survivor(path: Path, logs: list[Path]) -> str:
    """Check the file against what the writers logged; returns the last logged event."""
    ev = _events(logs)
    last = ev[-1][0] if ev else "NOTHING"
    if not any(e[0] == "CREATED" for e in ev):
        # killed before create_session returned: there may be no file; if there is one it must open.
        if not path.exists():
            return last
    reported = {e[1]: e[2] for e in ev if e[0] == "CAP"}
    done = {e[1] for e in ev if e[0] == "END"}
    running = None
    for e in ev:
        if e[0] == "BEGIN":
            running = e[1]
        elif e[0] == "END":
            running = None
    with open_session(path, "r") as s:
        assert s.verify() == []
        caps = {c.name: c for c in s.captures(superseded=True)}
        for name, sha in reported.items():
            assert name in caps, f"logged capture {name} lost"
            assert frames_checksum(caps[name].frames) == sha
            assert caps[name].checksum in (sha, None)  # None: checksum="close", not consolidated yet
        # A writer killed inside add_capture may have committed that capture without logging it: at most one
        # per such writer, and a later writer that redid the step superseded it.
        killed_inside = [lg for lg in logs if lg.exists() and lg.read_text().rsplit("\n", 2)[-2:][0]
                         .startswith("CAPSTART")]
        extra = set(caps) - set(reported)
        assert len(extra) <= len(killed_inside), f"unlogged captures {extra}"
        live = [x for x in extra if not caps[x].superseded]
        assert len(live) <= 1
        if live:
            assert last == "CAPSTART", f"{live} present but the writer was not inside add_capture ({last})"
            assert caps[live[0]].seq == max(c.seq for c in caps.values())
        steps = {r.id: r for r in s.steps}
        for sid in done:
            assert steps[sid].status == "done"
        # Steps run in order, so a step begun (logged BEGIN) means every step before it was finished, logged or
        # not: a writer killed between finish_step's return and its END line leaves that step done in the file
        # and not in the log, and the next writer goes on from the step after it. (Taking the first step without
        # an END as the next one read such a chain as 's04' against {'s00', None}: seen once, 2026-12-25, in a
        # fresh clone's suite at load 10.)
        begun = [W.STEPS.index(e[1]) for e in ev if e[0] == "BEGIN"]
        finished = done | set(W.STEPS[:max(begun, default=0)])
        nxt = next((sid for sid in W.STEPS if sid not in finished), None)
        if running is not None:  # that step may have finished unlogged, and the next one begun unlogged
            after = W.STEPS.index(running) + 1
            allowed = {running, None, W.STEPS[after] if after < len(W.STEPS) else None}
        else:
            allowed = {None, nxt}
        assert s.current_step in allowed, (s.current_step, allowed, last, {r.id: r.status for r in s.steps},
                                           sorted(caps), [(lg.name, lg.read_text() if lg.exists() else None)
                                                          for lg in logs])
        if s.status == "complete":
            assert any(e[0] == "COMPLETE" for e in ev) or last == "END"
    return last


def _signature(path: Path) -> list[tuple]:
    with open_session(path, "r") as s:
        assert s.verify() == []
        assert s.status == "complete" and all(r.status == "done" for r in s.steps)
        return [(c.kind, c.step, c.sample, c.checksum, c.n_frames, c.frame_shape, sorted(c.attrs.items()),
                 {k: v.tolist() for k, v in c.per_frame.items()}) for c in s.captures()]


@pytest.mark.slow
def test_sigkill_at_random_moments(tmp_path, zygote):
    rng = np.random.default_rng(20261213)
    kills = 0
    last_events: list[str] = []
    for chain in range(N_CHAINS):
        path = tmp_path / f"chain{chain}.h5"
        logs: list[Path] = []
        for k in range(KILLS_PER_CHAIN):
            log = tmp_path / f"chain{chain}-{k}.log"
            logs.append(log)
            delay = float(rng.uniform(0.0, MAX_DELAY_S))
            sig, code = zygote.run(path, log, durable=chain % 2 == 0, mode="kill", delay=delay,
                                   checksum="close" if chain % 4 == 3 else "capture")
            assert code in (0, -1), f"writer failed (exit {code}) in chain {chain} after {k} kills"
            kills += sig == 9
            last_events.append(check_survivor(path, logs))
        # resume at the archive level: continue, close, and the file verifies with everything in it
        if not path.exists():  # every writer of the chain was killed before create_session returned
            assert not any(e[0] == "CREATED" for e in _events(logs))
            continue
        with open_session(path, "a") as s:
            n_before = len(s.captures(superseded=True))
            step = s.next_step
            s.add_sample("P01", "phantom", concentration_pct=0.5)  # a no-op unless the kill came first
            if step is not None:
                s.begin_step(step)
                for j in range(W.CAPS_PER_STEP):
                    kind, frames, pf = W.capture_for(step, j)
                    s.add_capture(kind, frames, pf, sample="P01", step=step, attrs={"j": j})
                s.finish_step(step)
        with open_session(path, "r") as s:
            assert s.verify() == []
            assert len(s.captures(superseded=True)) == n_before + W.CAPS_PER_STEP * (step is not None)
            assert not s.path.with_name(s.path.name + ".wal").exists()
            caps = {c.name: frames_checksum(c.frames) for c in s.captures(superseded=True)}
            assert all(c.checksum == caps[c.name] for c in s.captures(superseded=True))
            assert {e[1]: e[2] for e in _events(logs) if e[0] == "CAP"}.items() <= caps.items()
    from collections import Counter

    print(f"\n{kills} SIGKILLs; last event logged before each kill: {dict(Counter(last_events))}")
    assert kills >= 50, f"only {kills} writers were actually killed"
    # where random moments land depends on the machine's speed; inside add_capture is where most time goes
    # (test_sigkill_inside_consolidation kills close() at each of its stages deterministically)
    inside = last_events.count("CAPSTART")
    # How much of the run is spent inside add_capture depends on the machine (a fast disk leaves most of the
    # time to close(); a loaded one, to creating the session). Aim extra kills, in fresh sessions, inside add_capture: the delay counted from the writer's first CAPSTART
    # line (mode "killcap"), so the machine's load before it (the session's creation) does not move the aim; the
    # span shrinks while kills land after the capture returned
    span = 0.02
    extra = 0
    while inside < 10 and extra < 200:
        delay = float(rng.uniform(0.0, span))
        path = tmp_path / f"aimed{extra}.h5"
        log = tmp_path / f"aimed{extra}.log"
        sig, code = zygote.run(path, log, durable=True, mode="killcap", delay=delay)
        assert code in (0, -1), f"writer failed (exit {code}) in aimed kill {extra}"
        event = check_survivor(path, [log])
        last_events.append(event)
        if event == "CAPSTART":
            inside += 1
        elif sig == 9:
            span = max(span * 0.7, 1e-4)
        extra += 1
    print(f"{extra} aimed kills; {inside} kills inside add_capture in all")
    assert inside >= 10, f"only {inside} kills landed inside add_capture ({extra} aimed): {last_events}"

    # one chain, resumed to the end, equals an uninterrupted session capture for capture
    ref = tmp_path / "reference.h5"
    assert zygote.run(ref, tmp_path / "ref.log", durable=False, mode="finish", delay=60.0) == (0, 0)
    resumed = tmp_path / "chain1.h5"
    assert zygote.run(resumed, tmp_path / "fin.log", durable=False, mode="finish", delay=60.0) == (0, 0)
    a, b = _signature(ref), _signature(resumed)
    assert [x[:2] for x in a] == [x[:2] for x in b]
    assert a == b


@pytest.mark.parametrize(("point", "checksum"), [
    ("after_copy", "capture"), ("mid_write", "capture"), ("before_replace", "capture"),
    ("after_replace", "capture"), ("mid_drop", "capture"), ("mid_write", "close"), ("after_replace", "close")])
def test_sigkill_inside_consolidation(tmp_path, zygote, point, checksum):
    """Deterministic kills at each stage of close(): the old file or the new one, never a broken one."""
    path, log = tmp_path / "s.h5", tmp_path / "w.log"
    sig, _ = zygote.run(path, log, durable=True, mode=f"dieclose:{point}", delay=60.0, checksum=checksum)
    assert sig == 9
    assert log.read_text().splitlines()[-1] == "CLOSESTART"
    check_survivor(path, [log])
    with open_session(path, "a", checksum=checksum) as s:
        assert [r.status for r in s.steps[:2]] == ["done", "done"] and len(s.captures()) == 4
    with open_session(path) as s:
        assert s.verify() == [] and not s.interrupted and len(s.captures()) == 4
        assert all(c.checksum == frames_checksum(c.frames) for c in s.captures())
    assert not path.with_name("s.h5.wal").exists()
    assert not path.with_name("s.h5.consolidating.tmp").exists()


def test_a_step_finished_but_not_logged_before_a_kill(tmp_path):
    """The checker's own reading of a chain: a writer killed between finish_step's return and its END line
    leaves the step done in the file and absent from the log; the next writer goes on from the step after it.
    Here s00 is finished without its END, s01-s03 are run and logged, and s04 is begun without its BEGIN (a
    kill right after begin_step): the file is right, and the checker must accept it (it read s00 as the next
    step, 's04' against {'s00', None}: the failure seen once in a fresh clone's suite)."""
    path, log = tmp_path / "s.h5", tmp_path / "w.log"
    W.writer(str(path), str(log), False, True, max_steps=4)  # s00-s03, logged, then closed
    lines = log.read_text().splitlines()
    lines.remove("END s00")
    log.write_text("\n".join(lines) + "\n")
    with open_session(path, "a") as s:
        s.begin_step("s04")
    assert check_survivor(path, [log]) == "CLOSED"
    # s00 finished unlogged and s01 begun unlogged (the next writer killed right after its begin_step)
    path, log = tmp_path / "t.h5", tmp_path / "t.log"
    W.writer(str(path), str(log), False, True, max_steps=1)
    log.write_text("".join(f"{ln}\n" for ln in log.read_text().splitlines() if ln != "END s00"))
    with open_session(path, "a") as s:
        s.begin_step("s01")
    assert check_survivor(path, [log]) == "CLOSED"
