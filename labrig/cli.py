"""The ``labrig`` command line.

Each subcommand lives in its own module in :mod:`labrig.commands`, which defines
``register(subparsers) -> None``; the module adds its parser and sets ``func`` (a callable taking the
parsed namespace and returning an exit code). Subcommands import their heavy dependencies inside
``func`` so that ``labrig --help`` stays fast.
"""

from __future__ import annotations

import argparse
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
    import labrig.commands as commands

    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"labrig.commands.{info.name}")
        module.register(sub)
    return parser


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
    except KeyboardInterrupt as err:
        advice = getattr(err, "advice", None)  # labrig.protocols' Interrupted: what was saved, how to resume
        print(f"labrig {args.command}: {advice() if advice else 'interrupted'}", file=sys.stderr)
        return int(getattr(err, "exit_code", 130))


if __name__ == "__main__":
    raise SystemExit(main())
