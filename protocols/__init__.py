"""Capture protocols: TOML files of steps, validated before any device moves, run over a Rig into a session.

Shipped protocols (``labrig run NAME``): polarizer-calibration, dark-white, polarization-pair, psf-spot,
phantom-series, subject-calibration.
"""

from labrig.protocols._operator import Operator, TerminalOperator, WorldOperator
from labrig.protocols._run import check_simulated_devices, resume_protocol, run_protocol, start_session
from labrig.protocols._runner import Progress, Runner, dry_run
from labrig.protocols._spec import (
    ProtocolSpec,
    StepSpec,
    check_against_devices,
    check_against_rig,
    load_protocol,
    parse_protocol,
    shipped_protocols,
)

__all__ = [
    "Operator", "Progress", "ProtocolSpec", "Runner", "StepSpec", "TerminalOperator", "WorldOperator",
    "check_against_devices", "check_against_rig", "check_simulated_devices", "dry_run", "load_protocol",
    "parse_protocol", "resume_protocol", "run_protocol", "shipped_protocols", "start_session",
]
