"""The devices' own limits, for checking each step's request before anything moves.

Two sources: what the rig file states (a camera table's ``exposure_range_s``), which the dry run can read
without opening anything; and what the opened devices report (the camera's exposure and gain range, a
laser's power range: an OBIS head's ``SOUR:POW:LIM:LOW?``/``HIGH?`` as its identity carries them, a CLD101x
line's power at the current limit the rig file sets). A limit no driver reports is left unchecked; the
rig file's safety caps are checked separately (:meth:`~labrig.protocols._step.Step.check_rig`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from labrig.rig import Rig, RigConfig


@dataclass(frozen=True)
class Range:
    """A device's range for one setting, and who says so (for the message)."""

    lo: float
    hi: float
    by: str

    def holds(self, value: float) -> bool:
        return self.lo <= value <= self.hi


@dataclass(frozen=True)
class DeviceLimits:
    exposure_s: Range | None = None  # the camera's
    gain: Range | None = None  # the camera's
    power_mw: Mapping[str, Range] = field(default_factory=dict)  # laser line -> its laser's


def _range(pair: Any, by: str) -> Range | None:
    try:
        lo, hi = (float(x) for x in pair)
    except (TypeError, ValueError):
        return None
    return Range(lo, hi, by) if math.isfinite(lo) and math.isfinite(hi) and lo <= hi else None


def stated_limits(config: RigConfig) -> DeviceLimits:
    """The limits the rig file states (no device is opened)."""
    cam = config.devices.get(config.camera)
    stated = None if cam is None else cam.options.get("exposure_range_s")
    exposure = None if stated is None else _range(stated, f"as {config.source} states it")
    return DeviceLimits(exposure_s=exposure)


def reported_limits(rig: Rig) -> DeviceLimits:
    """The limits the opened devices report (identities and properties read at open: nothing is sent)."""
    cfg = rig.config
    cam = rig.devices[cfg.camera]
    who = "as the camera reports it"
    exposure = _range(cam.exposure_range, who)
    gain = _range(getattr(cam, "gain_range", None), who)  # not every camera reports one
    power: dict[str, Range] = {}
    for line, ll in cfg.lines.items():
        guard = rig.lasers.get(line)
        if guard is None:
            continue
        ident = guard.identity()
        by = f"as {ident.model} s/n {ident.serial} reports it"
        if "max_mw" in ident.extra:
            r = _range((ident.extra.get("min_mw", 0.0), ident.extra["max_mw"]), by)
        elif hasattr(guard.source, "power_for_current_mw") and "current_limit_ma" in cfg.devices[ll.device].options:
            # A current-driven diode: the most it gives is its power at the limit the driver sets at open.
            limit = float(cfg.devices[ll.device].options["current_limit_ma"])
            r = _range((0.0, guard.source.power_for_current_mw(limit)), f"{by}, at the {limit:g} mA current limit")
        else:
            r = None
        if r is not None:
            power[line] = r
    return DeviceLimits(exposure_s=exposure, gain=gain, power_mw=power)
