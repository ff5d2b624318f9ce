"""A zygote for the protocol SIGKILL test: warm imports once, then fork one ``labrig`` CLI run per request.

Run as a script. For each JSON line on stdin ``{"argv": [...], "out": PATH, "report": PATH, "delay": S}``
it forks a child that runs ``labrig.ui.cli.main(argv)`` (exactly what ``python -m labrig ...`` runs) with its
stdout and stderr sent to ``out``, prints ``pid <pid>``, SIGKILLs the child ``delay`` seconds after the
fork unless it ended first (``delay`` null: never), reaps it and prints
``exit <pid> <signal or 0> <exit code or -1> <seconds from fork to end>``.

Forking from a warm process makes a kill cost a fork instead of an interpreter start with numpy, scipy,
h5py and pyusb imports (about 2 s on the CI machine), so the test can afford many kill moments. The child
is an ordinary process killed with SIGKILL; it is killed from here, before it is reaped, so its pid cannot
belong to anybody else.

Reporting: the child appends ``CAP <name> <sha256> <step>`` to ``report`` with one ``os.write`` *after*
``Session.add_capture`` returned (the archive's promise: once it returns, the capture survives a kill), so
every reported capture is one the process considered complete before it died.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time


def _warm() -> None:
    """Import what a protocol run loads, so that a forked child starts its run at once."""
    import scipy.ndimage  # noqa: F401
    import usb.core  # noqa: F401

    import labrig.analysis.polarization
    import labrig.archive.store_hdf5
    import labrig.drivers.cld101x
    import labrig.drivers.elliptec
    import labrig.drivers.laser_guard
    import labrig.drivers.obis
    import labrig.protocols
    import labrig.rig
    import labrig.session
    import labrig.sim.camera
    import labrig.sim.cld101x
    import labrig.sim.render
    import labrig.sim.setup
    import labrig.ui.cli
    import labrig.ui.commands.run

    labrig.ui.cli.build_parser()


def _child(argv: list[str], out: str, report: str) -> int:
    fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    sys.stdout = os.fdopen(1, "w", buffering=1, closefd=False)
    sys.stderr = os.fdopen(2, "w", buffering=1, closefd=False)
    rep = os.open(report, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)

    import labrig.ui.cli
    from labrig.session import Session

    original = Session.add_capture

    def add_capture(self, kind, frames, per_frame, **kw):
        name = original(self, kind, frames, per_frame, **kw)
        os.write(rep, f"CAP {name} {self.capture(name).checksum} {kw.get('step')}\n".encode())
        return name

    Session.add_capture = add_capture  # type: ignore[method-assign]
    return labrig.ui.cli.main(argv)


def main() -> None:
    _warm()
    print("ready", flush=True)
    for line in sys.stdin:
        job = json.loads(line)
        t0 = time.monotonic()
        pid = os.fork()
        if pid == 0:
            code = 1
            try:
                code = _child(job["argv"], job["out"], job["report"])
            except BaseException as err:  # report, never fall back into the zygote's loop
                print(f"child error: {type(err).__name__}: {err}", file=sys.stderr, flush=True)
            finally:
                try:
                    sys.stdout.flush()
                    sys.stderr.flush()
                finally:
                    os._exit(code)
        print(f"pid {pid}", flush=True)
        delay = job.get("delay")
        deadline = None if delay is None else t0 + float(delay)
        while True:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            if deadline is None:
                _, status = os.waitpid(pid, 0)
                break
            left = deadline - time.monotonic()
            if left <= 0:
                os.kill(pid, signal.SIGKILL)
                _, status = os.waitpid(pid, 0)
                break
            time.sleep(min(left, 0.0005))
        elapsed = time.monotonic() - t0
        sig = os.WTERMSIG(status) if os.WIFSIGNALED(status) else 0
        code = os.WEXITSTATUS(status) if os.WIFEXITED(status) else -1
        print(f"exit {pid} {sig} {code} {elapsed:.6f}", flush=True)


if __name__ == "__main__":
    main()
