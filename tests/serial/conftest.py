"""Fixtures for the serial tests: the byte-script helper (``serial_wire``) and simulated worlds."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location("serial_wire", Path(__file__).with_name("wire.py"))
assert _spec is not None and _spec.loader is not None
serial_wire = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("serial_wire", serial_wire)
_spec.loader.exec_module(serial_wire)

import labrig.sim  # noqa: E402,F401 - registers the sim:// scheme with pyserial
from labrig.sim import world as sim_world  # noqa: E402


@pytest.fixture
def world(request: pytest.FixtureRequest):
    """A fresh simulated world (instant clock) registered under a name unique to the test."""
    name = "serialtest-" + request.node.name.replace("[", "-").replace("]", "").replace("/", "-")
    w = sim_world.World()  # the default world configuration
    w.name = name
    sim_world.register_world(name, w)
    yield w
    sim_world.drop_world(name)
