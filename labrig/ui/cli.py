"""The ``labrig`` command line.

Each subcommand lives in its own module in :mod:`labrig.ui.commands`, which defines
``register(subparsers) -> None``; the module adds its parser and sets ``func`` (a callable taking the
parsed namespace and returning an exit code). Subcommands import their heavy dependencies inside
``func`` so that ``labrig --help`` stays fast.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import pkgutil
import sys
from collections.abc import Sequence

from labrig import __version__
from labrig.errors import LabrigError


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
    parser = build_parser()
    args = parser.parse_args(argv)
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
        print(f"labrig {args.command}: {advice() if advice else 'interrupted'}", file=sys.stderr)
        return int(getattr(err, "exit_code", 130))


if __name__ == "__main__":
    raise SystemExit(main())
