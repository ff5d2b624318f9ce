"""Subcommands of the ``labrig`` CLI, one module each (see :mod:`labrig.ui.cli`)."""
