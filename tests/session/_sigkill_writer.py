"""Session writers to be killed, for test_sigkill.py.

Run as a script, this is a zygote: it imports numpy, h5py and labrig once, then for each line on stdin
``<path> <log> <durable 0|1> <mode kill|killcap|finish> <delay s> <checksum capture|close>`` it forks a writer child, prints ``pid <pid>``,
SIGKILLs the child after ``delay`` seconds unless it ended first, reaps it and prints
``exit <pid> <signal or 0> <exit code or -1>``. Forking from a warm process makes a kill cost milliseconds
instead of an interpreter start, so the test can afford many kill moments; the child is an ordinary process
that the test kills with SIGKILL.

The writer creates the session (or resumes it with ``open_session(path, "a")``), then runs its steps from
``session.next_step``: each step begins, adds CAPS_PER_STEP captures of deterministic frames, and finishes;
every fifth step it closes (consolidates) and reopens the session. It logs each event to ``log`` with one
``os.write`` *after* the call returned (so a logged capture is a committed one): CREATED, OPENED,
BEGIN step, CAPSTART step, CAP name sha256 step, END step, CLOSESTART, CLOSED, COMPLETE.
"""

from __future__ import annotations

import os
import signal
import sys
import time

import numpy as np

from labrig.session import create_session, frames_checksum, open_session

STEPS = [f"s{i:02d}" for i in range(30)]
CAPS_PER_STEP = 2


def capture_for(step: str, j: int) -> tuple[str, np.ndarray, dict[str, list]]:
    """Deterministic frames and metadata of capture j of a step (so resumed and uninterrupted runs match)."""
    i = STEPS.index(step)
    rng = np.random.default_rng([i, j])
    if i % 6 == 5:  # big enough for the threaded compressor
        shape: tuple[int, ...] = (2, 512, 1024)
    elif i % 4 == 3:
        shape = (1 + j, 96, 128, 3)
    else:
        shape = (1 + (i + j) % 4, 160, 200)
    frames = rng.integers(0, 4096, shape, dtype=np.uint16)
    n = shape[0]
    per_frame = {"exposure_s": list(rng.uniform(1e-3, 1.0, n)), "gain": [1.0] * n,
                 "laser_on": [bool(j % 2)] * n, "laser_line": ["532nm" if j % 2 else ""] * n,
                 "timestamp": list(np.arange(n) + 10.0 * i)}
    return ("psf" if j % 2 else "dark"), frames, per_frame


def header() -> dict:
    return dict(protocol="sigkill", protocol_text="# test protocol\n", operator="test", rig_toml="[rig]\n",
                steps=list(STEPS), seed=7)


def writer(path: str, log: str, durable: bool, finish: bool, checksum: str = "capture",
           max_steps: int = len(STEPS)) -> None:
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)

    def say(*words: str) -> None:
        os.write(fd, (" ".join(words) + "\n").encode())

    if os.path.exists(path):
        s = open_session(path, "a", durable=durable, checksum=checksum)
        say("OPENED")
    else:
        s = create_session(path, **header(), durable=durable, checksum=checksum)
        say("CREATED")
    if s.status != "complete":
        s.add_sample("P01", "phantom", concentration_pct=0.5)  # repeated on resume: a no-op
        done = 0
        while (step := s.next_step) is not None and done < max_steps:
            s.begin_step(step)
            say("BEGIN", step)
            for j in range(CAPS_PER_STEP):
                kind, frames, pf = capture_for(step, j)
                say("CAPSTART", step)
                name = s.add_capture(kind, frames, pf, sample="P01", step=step, attrs={"j": j})
                say("CAP", name, frames_checksum(frames), step)  # computed here, independently
            s.finish_step(step)
            say("END", step)
            done += 1
            if done % 5 == 0 and not finish:
                say("CLOSESTART")
                s.close()
                say("CLOSED")
                s = open_session(path, "a", durable=durable, checksum=checksum)
                say("OPENED")
        if s.next_step is None:
            s.set_status("complete")
            say("COMPLETE")
    say("CLOSESTART")
    s.close()
    say("CLOSED")
    os.close(fd)


def die_inside_close(point: str) -> None:
    """Make this process SIGKILL itself at ``point`` of the next consolidation (deterministic kill moments)."""
    import signal as _signal

    import labrig.archive.store_hdf5 as store

    def die() -> None:
        os.kill(os.getpid(), _signal.SIGKILL)

    copyfile, replace, rmtree = store.shutil.copyfile, store.os.replace, store.shutil.rmtree

    class Shutil:
        @staticmethod
        def copyfile(src, dst):  # type: ignore[no-untyped-def]
            copyfile(src, dst)
            if point == "after_copy":
                die()

        @staticmethod
        def rmtree(p, **kw):  # type: ignore[no-untyped-def]
            if point == "mid_drop":
                os.unlink(os.path.join(p, "journal.jsonl"))
                die()
            rmtree(p, **kw)

    class Os:
        def __getattr__(self, name):  # type: ignore[no-untyped-def]
            return getattr(os, name)

        @staticmethod
        def replace(src, dst):  # type: ignore[no-untyped-def]
            if str(src).endswith(".consolidating.tmp"):
                if point == "before_replace":
                    die()
                replace(src, dst)
                if point == "after_replace":
                    die()
            else:
                replace(src, dst)

    store.shutil, store.os = Shutil, Os()  # type: ignore[assignment]
    if point == "mid_write":
        orig = store.write_header

        def write_header(f, state, *args):  # type: ignore[no-untyped-def]
            orig(f, state, *args)
            if f.filename.endswith(".consolidating.tmp"):  # not the file written at creation
                f.flush()
                die()

        store.write_header = write_header  # type: ignore[assignment]


def _logged(log: str, event: bytes) -> bool:
    try:
        with open(log, "rb") as f:
            return event in f.read()
    except FileNotFoundError:
        return False


def main() -> None:
    for line in sys.stdin:
        path, log, durable, mode, delay, checksum = line.split()
        pid = os.fork()
        if pid == 0:
            code = 0
            try:
                if mode.startswith("dieclose:"):  # two steps, then killed inside close()
                    die_inside_close(mode.split(":", 1)[1])
                    writer(path, log, durable == "1", True, checksum, max_steps=2)
                else:
                    writer(path, log, durable == "1", mode == "finish", checksum)
            except BaseException as err:  # report, never fall back into the zygote's loop
                print(f"writer error: {type(err).__name__}: {err}", file=sys.stderr, flush=True)
                code = 1
            os._exit(code)
        print(f"pid {pid}", flush=True)
        # Kill it from here, before it is reaped, so the pid cannot belong to anybody else. Mode "killcap" counts
        # the delay from the writer's first CAPSTART line in its log (a kill aimed inside add_capture, whatever
        # the machine's load makes of the session's creation before it), else from the fork.
        armed = mode != "killcap"
        deadline = time.monotonic() + float(delay)
        give_up = time.monotonic() + 120.0
        while True:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            if not armed:
                now = time.monotonic()
                if _logged(log, b"CAPSTART") or now > give_up:
                    armed, deadline = True, now + float(delay)
                else:
                    time.sleep(0.0002)
                    continue
            left = deadline - time.monotonic()
            if left <= 0:
                os.kill(pid, signal.SIGKILL)
                _, status = os.waitpid(pid, 0)
                break
            time.sleep(min(left, 0.0005))
        sig = os.WTERMSIG(status) if os.WIFSIGNALED(status) else 0
        code = os.WEXITSTATUS(status) if os.WIFEXITED(status) else -1
        print(f"exit {pid} {sig} {code}", flush=True)


if __name__ == "__main__":
    main()
