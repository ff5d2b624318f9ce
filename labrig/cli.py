"""Alias of :mod:`labrig.ui.cli` (the ``labrig`` command line), kept for the path people use."""

from labrig.ui.cli import build_parser, main, os_error_message

__all__ = ["build_parser", "main", "os_error_message"]

if __name__ == "__main__":
    raise SystemExit(main())
