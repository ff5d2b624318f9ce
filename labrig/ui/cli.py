"""The ``labrig`` command line.

Each subcommand lives in its own module in :mod:`labrig.ui.commands`, which defines
``register(subparsers) -> None``; the module adds its parser and sets ``func`` (a callable taking the
parsed namespace and returning an exit code). Subcommands import their heavy dependencies inside
``func`` so that ``labrig --help`` stays fast.
"""

from __future__ import annotations

import sys

try:
    import argparse
    import errno
    import importlib
    import pkgutil
    from collections.abc import Sequence
    from pathlib import Path

    from labrig import __version__
    from labrig.errors import LabrigError
except KeyboardInterrupt:  # Ctrl-C in the first moments, while Python loads the command line
    print("labrig: interrupted (Ctrl-C) while starting; nothing was done", file=sys.stderr)
    raise SystemExit(130) from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="labrig",
        description="Measure and control skin translucency: drive the rig, capture, archive, fit, and edit.",
    )
    parser.add_argument("--version", action="version", version=f"labrig {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    import labrig.ui.commands as commands

    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"labrig.ui.commands.{info.name}")
        module.register(sub)
    return parser


_OS_ADVICE = {
    errno.ENOSPC: "the disk is full: free space, then run the command again",
    errno.EDQUOT: "the disk quota is used up: free space, then run the command again",
    errno.EROFS: "the file system is read-only: write to another folder",
    errno.EACCES: "permission denied: write to a folder you own, or fix the permissions",
    errno.EPERM: "operation not permitted: check the permissions",
    errno.ENOENT: "no such file or folder: check the path",
}


def os_error_message(err: OSError) -> str:
    """An OSError as the user needs it: what, where, and what to do; what was committed is kept."""
    where = " -> ".join(str(p) for p in (err.filename, err.filename2) if p is not None) or "a file"
    advice = _OS_ADVICE.get(err.errno or -1, "check the path and the disk")
    return (f"{err.strerror or err} ({where}); {advice}. Anything a session had committed before is kept "
            "(labrig verify SESSION.h5 says what)")


def main(argv: Sequence[str] | None = None) -> int:
    try:  # Ctrl-C while the commands load (the first moments of start-up)
        parser = build_parser()
        args = parser.parse_args(argv)
    except KeyboardInterrupt:
        print(f"labrig: {interrupted_message()}", file=sys.stderr)
        return 130
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except LabrigError as err:
        print(f"labrig {args.command}: error: {err}", file=sys.stderr)
        return 1
    except OSError as err:  # the file system said no: full disk, read-only, permissions, a vanished file
        print(f"labrig {args.command}: error: {os_error_message(err)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as err:
        advice = getattr(err, "advice", None)  # labrig.protocols' Interrupted: what was saved, how to resume
        print(f"labrig {args.command}: {advice() if advice else interrupted_message(args)}",
              file=sys.stderr)
        return int(getattr(err, "exit_code", 130))


def interrupted_message(args: argparse.Namespace | None = None) -> str:
    """What Ctrl-C outside a running protocol's own handler says (during start-up, while the rig opens, while a
    session closes, in a command that drives no laser). Every laser a guard still holds is switched off again
    here, and the message says so; a run or resume says what its session file holds and how to continue."""
    guards = sys.modules.get("labrig.drivers.laser_guard")
    failed = guards.all_lasers_off() if guards is not None else []  # type: ignore[attr-defined]
    if failed:
        return (f"interrupted (Ctrl-C); the laser line(s) {', '.join(failed)} could not be confirmed off: switch "
                "them off at the controller")
    msg = "interrupted (Ctrl-C); no laser is on"
    command = getattr(args, "command", None)
    path = getattr(args, "output", None) if command == "run" else getattr(args, "session", None)
    if command in ("run", "resume") and path:
        if Path(path).exists():
            msg += (f"; {path} keeps every capture committed before (`labrig verify {path}` says what, "
                    f"`labrig resume {path}` continues it)")
        else:
            msg += "; no session file was created"
    return msg


if __name__ == "__main__":
    raise SystemExit(main())
