"""Child for the laser-energy kill test: runs a protocol and SIGKILLs itself while a laser is on.

Usage: ``python laser_kill_child.py RIG PROTOCOL SESSION LEDGER KILL_AT [resume]``. Every time a laser line is
switched on, the shot's energy (power x exposure x frames, what ``Context.laser_frames`` plans) is appended
to LEDGER with one ``os.write`` and fsynced *before* the frames are taken: the ledger is what was delivered.
On the KILL_AT-th shot (1-based; 0: never) the process kills itself with SIGKILL while the laser is on, in
the middle of the exposure. With ``resume`` it resumes SESSION instead of starting it.
"""

from __future__ import annotations

import os
import signal
import sys

from labrig.protocols import _context


def main(rig: str, protocol: str, session: str, ledger: str, kill_at: int, resume: bool) -> None:
    shots = 0
    original = _context.Context.grab

    def grab(self, exposure_s, gain, n=1):  # type: ignore[no-untyped-def]
        nonlocal shots
        on = [g for g in self.rig.lasers.values() if g.is_on()]
        if on:
            shots += 1
            mj = sum(float(g.setpoint_mw) for g in on) * exposure_s * n
            fd = os.open(ledger, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            os.write(fd, f"{mj!r}\n".encode())
            os.fsync(fd)
            os.close(fd)
            if shots == kill_at:
                os.kill(os.getpid(), signal.SIGKILL)
        return original(self, exposure_s, gain, n)

    _context.Context.grab = grab  # type: ignore[method-assign]
    from labrig.ui.cli import main as cli

    argv = ["resume", session] if resume else ["run", protocol, "--rig", rig, "-o", session]
    sys.exit(cli([*argv, "--no-progress"]))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], int(sys.argv[5]), sys.argv[6:] == ["resume"])
