"""Helpers shared by several test areas (importable because pytest's ``pythonpath`` holds ``tests/``)."""
