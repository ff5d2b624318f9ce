"""A zygote for the resume-inside-a-step test: warm imports once, then fork one ``labrig`` CLI run per request,
killed with SIGKILL at a chosen point of its own progress rather than after a delay.

Run as a script. For each JSON line on stdin ``{"argv": [...], "out": PATH, "commit": K, "grab": G}`` it forks a
child that runs ``labrig.ui.cli.main(argv)`` with stdout and stderr sent to ``out``. The child kills itself
with SIGKILL right after its K-th journal record is committed (``Session._commit`` returned: what a kill
at any moment until the next record leaves on disk), or as its G-th camera frame is asked for (in the middle
of a step: a laser may be on, a bracket half taken); null: never. The zygote reaps it and prints
``exit <signal or 0> <exit code or -1> <records committed>``; the count of records comes from a file the
child appends one byte to per record, so a run that is not killed says how many records it made.
"""

from __future__ import annotations

import json
import os
import signal
import sys

sys.path.insert(0, os.path.dirname(__file__))

from cli_zygote import _warm


def _child(job: dict) -> int:
    fd = os.open(job["out"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    sys.stdout = os.fdopen(1, "w", buffering=1, closefd=False)
    sys.stderr = os.fdopen(2, "w", buffering=1, closefd=False)
    tally = os.open(job["out"] + ".records", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)

    import labrig.ui.cli
    from labrig.protocols._context import Context
    from labrig.session import Session

    commit_at, grab_at = job.get("commit"), job.get("grab")
    n = {"commit": 0, "grab": 0}
    commit = Session._commit
    grab = Context.grab

    def counted_commit(self, rec):  # type: ignore[no-untyped-def]
        commit(self, rec)
        n["commit"] += 1
        os.write(tally, b".")
        if n["commit"] == commit_at:
            os.kill(os.getpid(), signal.SIGKILL)

    def counted_grab(self, exposure_s, gain, n_frames=1):  # type: ignore[no-untyped-def]
        n["grab"] += 1
        if n["grab"] == grab_at:
            os.kill(os.getpid(), signal.SIGKILL)
        return grab(self, exposure_s, gain, n_frames)

    Session._commit = counted_commit  # type: ignore[method-assign]
    Context.grab = counted_grab  # type: ignore[method-assign]
    return labrig.ui.cli.main(job["argv"])


def main() -> None:
    _warm()
    print("ready", flush=True)
    for line in sys.stdin:
        job = json.loads(line)
        pid = os.fork()
        if pid == 0:
            code = 1
            try:
                code = _child(job)
            except BaseException as err:  # report, never fall back into the zygote's loop
                print(f"child error: {type(err).__name__}: {err}", file=sys.stderr, flush=True)
            finally:
                try:
                    sys.stdout.flush()
                    sys.stderr.flush()
                finally:
                    os._exit(code)
        _, status = os.waitpid(pid, 0)
        sig = os.WTERMSIG(status) if os.WIFSIGNALED(status) else 0
        code = os.WEXITSTATUS(status) if os.WIFEXITED(status) else -1
        records = os.path.getsize(job["out"] + ".records") if os.path.exists(job["out"] + ".records") else 0
        print(f"exit {sig} {code} {records}", flush=True)


if __name__ == "__main__":
    main()
