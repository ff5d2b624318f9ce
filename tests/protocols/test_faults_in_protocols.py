"""Device faults during a protocol, from the simulators' fault injection (issue 4, "Faults").

Every fault kind of every device (rotator: no_reply, late_reply, garble, truncate, busy, stall, disconnect,
reappear; OBIS and CLD laser: no_reply, garble, busy, disconnect; camera: dropped frame) is injected into
a small protocol run (polarizer calibration, white, one phantom with pair and a two-line PSF) on the rig
``rigs/fault-sim.toml``, whose devices name fault plans. What each test asserts:

- the fault fired (the plan's own log), so the test is not vacuous;
- transient faults are recovered: the session completes, and it equals, capture for capture, the same run
  without faults (a recovered fault changes no data); those the driver cannot absorb itself reach the
  protocol's ``Context.call``, which retries them within limits and records them (``fault_log``,
  ``run_stats`` n_faults / retries / reconnects);
- a device that goes away and comes back (on the same port, or on another one found by serial number) is
  re-identified and its state checked (rotator homed, laser confirmed off and its power set again) before
  the run continues;
- an unrecoverable fault marks the session aborted with the reason, leaves every laser off, and keeps every
  capture completed before it: the aborted session's captures are exactly the first captures of the
  fault-free run;
- ``verify()`` passes on what was kept, every time.
"""

from __future__ import annotations

import json
import sys
import types
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from _labrig_testing.sessions import session_digest, write_small_world

from labrig.errors import DeviceError, LabrigError
from labrig.protocols import Runner, WorldOperator, parse_protocol
from labrig.protocols._run import start_session
from labrig.rig import open_rig, parse_rig
from labrig.session import open_session
from labrig.sim import _serial_host
from labrig.sim.cld101x import SimCLD101x
from labrig.sim.faults import FaultPlan, FaultRule, register_plan, unregister_plan
from labrig.sim.usb_backend import get_backend

RIG = Path(__file__).parent / "rigs" / "fault-sim.toml"
PLANS = ("proto-analyzer", "proto-red", "proto-blue", "proto-camera")
ANALYZER_URL = "sim://elliptec?world=default&bus=0:ELL14&serial=11400517&faults=proto-analyzer"

PROTOCOL = """[protocol]
name = "faults-small"

[[step]]
type = "polarizer_calibration"
sample = "phantom_0.5"
step_deg = 15

[[step]]
type = "white"

[[series]]
samples = ["phantom_0.5"]
steps = [
  { type = "change_sample" },
  { type = "pair" },
  { type = "psf", lines = ["red", "green"], power_mw = 2.0, max_frames = 4 },
]
"""
SPEC = parse_protocol(PROTOCOL, "faults-small.toml")


@pytest.fixture(scope="module")
def rig_text(tmp_path_factory: pytest.TempPathFactory) -> str:
    """The fault rig pointed at a 320 x 240 world (see the rig file's header)."""
    world = write_small_world(tmp_path_factory.mktemp("fault-world"))
    text = RIG.read_text(encoding="utf-8")
    return text.replace("[simulation]\n", f"[simulation]\nworld_config = {json.dumps(str(world))}\n", 1)


@pytest.fixture(autouse=True)
def no_plans() -> Iterator[None]:
    for name in PLANS:
        register_plan(name, FaultPlan())
    yield
    for name in PLANS:
        unregister_plan(name)
    _serial_host.forget_moved()


@dataclass
class Outcome:
    status: str
    reason: str | None
    raised: BaseException | None
    lasers_on: dict[str, bool]
    digest: list[tuple[str, ...]]
    problems: list[str]
    fault_log: list[str]
    stats: dict[str, Any]
    steps: dict[str, str]
    plan: FaultPlan
    ports: dict[str, str] = field(default_factory=dict)


def run(rig_text: str, *, device: str | None = None, rules: tuple[FaultRule, ...] = (), one_shot: bool = False,
        rig_edit: Any = None, path: Path | None = None) -> Outcome:
    """Run the protocol on the fault rig with ``rules`` on ``device``; ``one_shot``: a device opened again
    after the first open gets no faults (a cable pulled once, not a device that fails every time). The
    session is in memory, or an HDF5 file at ``path`` (closed, then read back for the outcome)."""
    plan = FaultPlan(rules, seed=7)
    text = rig_text if rig_edit is None else rig_edit(rig_text)
    serial_plans = {"analyzer": "proto-analyzer", "laser_red": "proto-red", "camera": "proto-camera"}
    if device in serial_plans:
        register_plan(serial_plans[device], plan)
    rig = open_rig(parse_rig(text, str(RIG)))
    session = None
    try:
        live = plan
        if device in ("analyzer", "laser_red"):
            live = rig.devices[device].bus.transport.serial.sim_host.faults if device == "analyzer" else \
                rig.devices[device].transport.serial.sim_host.faults
        elif device == "camera":
            live = rig.camera.faults
        elif device == "laser_green":
            (cld,) = [d for d in get_backend("default").devices() if isinstance(d, SimCLD101x)]
            cld.faults = live = plan
        if one_shot and device in serial_plans:
            register_plan(serial_plans[device], FaultPlan())
        session = start_session(SPEC, rig, path, operator_name="tester", memory=path is None)
        runner = Runner(SPEC, rig, session, WorldOperator(rig.world), handle_sigint=False)
        raised: BaseException | None = None
        try:
            runner.run()
        except (DeviceError, LabrigError) as err:
            raised = err
        lasers = {line: bool(rig.world.laser(line).on) for line in rig.config.lines}
        if path is not None:
            session.close()
            session = open_session(path, "r")
        log = session.calibration("fault_log") or {}
        return Outcome(status=session.status, reason=session.status_reason, raised=raised, lasers_on=lasers,
                       digest=session_digest(session), problems=[str(p) for p in session.verify()],
                       fault_log=[log[k] for k in sorted(log)], stats=session.calibration("run_stats") or {},
                       steps={s.id: s.status for s in session.steps}, plan=live,
                       ports={n: d.identity().port for n, d in rig.devices.items()})
    finally:
        rig.close()
        if path is not None and session is not None:
            session.close()


@pytest.fixture(scope="module")
def reference(rig_text: str) -> list[tuple[str, ...]]:
    for name in PLANS:
        register_plan(name, FaultPlan())
    out = run(rig_text)
    assert out.status == "complete" and out.problems == [] and out.fault_log == []
    assert out.stats["n_faults"] == 0 and out.stats["retries"] == 0 and out.stats["reconnects"] == 0
    assert len(out.digest) >= 8
    return out.digest


def assert_recovered(out: Outcome, reference: list[tuple[str, ...]], kind: str) -> None:
    assert out.plan.hits(kind) >= 1, f"the {kind} fault never fired"
    assert out.raised is None and out.status == "complete", (out.reason, out.fault_log)
    assert out.problems == []
    assert not any(out.lasers_on.values())
    assert out.digest == reference, "a recovered fault must not change the data"
    assert out.stats["n_faults"] == len(out.fault_log)


def assert_aborted(out: Outcome, reference: list[tuple[str, ...]], kind: str, *words: str) -> None:
    assert out.plan.hits(kind) >= 1, f"the {kind} fault never fired"
    assert out.status == "aborted" and out.raised is not None
    assert out.reason is not None and all(w in out.reason for w in words), out.reason
    assert not any(out.lasers_on.values()), out.lasers_on
    assert out.problems == []
    n = len(out.digest)
    assert n >= 1, "the fault was meant to strike after some captures were complete"
    assert out.digest == reference[:n], "every capture completed before the fault must be kept, unchanged"
    failed = [s for s, st in out.steps.items() if st == "failed"]
    assert len(failed) == 1
    assert out.fault_log and out.stats["n_faults"] == len(out.fault_log)


# -- rotator (Elliptec ELL14) --------------------------------------------------------------------------------
# Moves are "0ma<8 hex>". The calibration sweeps twice (13 angles; the first sweep saturates and is repeated
# at a shorter exposure), the white step moves 3 times, the pair step 3 times: after=5 strikes mid-sweep,
# after=29 at the pair step's first move, when the sweep, the white and its dark are archived.

@pytest.mark.parametrize("kind", ["no_reply", "late_reply", "garble", "truncate"])
def test_rotator_lost_or_damaged_move_reply_is_recovered_by_the_driver(rig_text: str, reference: list,
                                                                       kind: str) -> None:
    # The driver never re-sends a move: it reads the position and accepts it if the mount reached the target.
    rule = FaultRule(kind, match="0ma", after=5, count=1, delay_s=2.0 if kind == "late_reply" else 0.0)
    out = run(rig_text, device="analyzer", rules=(rule,))
    assert_recovered(out, reference, kind)


def test_rotator_busy_is_retried_and_recorded(rig_text: str, reference: list) -> None:
    out = run(rig_text, device="analyzer", rules=(FaultRule("busy", match="0ma", after=5, count=1),))
    assert_recovered(out, reference, "busy")
    assert out.stats["retries"] == 1 and out.stats["n_faults"] == 1
    assert "analyzer ElliptecBusy retry" in out.fault_log[0] and "polarizer_calibration" in out.fault_log[0]


def test_rotator_busy_for_ever_aborts_after_the_retries(rig_text: str, reference: list) -> None:
    out = run(rig_text, device="analyzer", rules=(FaultRule("busy", match="0ma", after=29, count=-1),))
    assert_aborted(out, reference, "busy", "ElliptecBusy")
    assert out.stats["retries"] == 3  # Context.max_retries
    assert "gave up" in out.fault_log[-1]


def test_rotator_stall_aborts_with_the_reason_and_keeps_captures(rig_text: str, reference: list,
                                                                 tmp_path: Path) -> None:
    # Into an HDF5 file: what the aborted run kept is read back from disk and verified there.
    out = run(rig_text, device="analyzer", rules=(FaultRule("stall", match="0ma", after=29, count=1),),
              path=tmp_path / "stalled.h5")
    assert_aborted(out, reference, "stall", "ElliptecMechanicalTimeout", "mechanical time out")
    assert "unrecoverable" in out.fault_log[-1]


def test_rotator_disconnect_reopens_reidentifies_and_homes(rig_text: str, reference: list) -> None:
    out = run(rig_text, device="analyzer", rules=(FaultRule("disconnect", match="0ma", after=5, count=1),),
              one_shot=True)
    assert_recovered(out, reference, "disconnect")
    assert out.stats["reconnects"] == 1 and out.stats["retries"] == 0
    (entry,) = out.fault_log
    assert "analyzer DeviceDisconnected reconnect" in entry
    assert "re-identified ELL14 s/n 11400517" in entry and "homed to 0.000 deg" in entry


def test_rotator_disconnected_for_good_aborts(rig_text: str, reference: list) -> None:
    # Every opened port disconnects at its first move: three reconnects, then the run gives up.
    out = run(rig_text, device="analyzer", rules=(FaultRule("disconnect", match="0ma", after=0, count=1),))
    assert out.plan.hits("disconnect") == 1
    assert out.status == "aborted" and "DeviceDisconnected" in (out.reason or "")
    assert out.stats["reconnects"] == 3 and "gave up" in out.fault_log[-1]
    assert not any(out.lasers_on.values()) and out.problems == [] and out.digest == []


class _PortThatVanishes:
    """A test stand-in for a USB serial adapter's port name: it exists until the device is first opened on it
    and is gone afterwards (the adapter came back under another name), while the simulated ELL14 behind it
    is the real simulator."""

    def __init__(self) -> None:
        self.opened = 0

    def model_from_query(self, query: dict[str, str]) -> Any:
        from labrig.sim.elliptec import model_from_query

        self.opened += 1
        if self.opened > 1:
            raise _serial_host.PortGone("no device on this port any more")
        return model_from_query(query)


def _vanishing_analyzer_port(monkeypatch: pytest.MonkeyPatch) -> tuple[_PortThatVanishes, str]:
    """Register a ``sim://usbadapter`` device factory whose port vanishes after the first open; returns the
    port and the analyzer URL that uses it."""
    port = _PortThatVanishes()
    module = types.ModuleType("labrig_test_vanishing_port")
    module.model_from_query = port.model_from_query  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, module.__name__, module)
    monkeypatch.setitem(_serial_host.DEVICE_FACTORIES, "usbadapter", f"{module.__name__}:model_from_query")
    return port, ANALYZER_URL.replace("sim://elliptec", "sim://usbadapter")


def test_rotator_reappearing_on_another_port_is_found_by_serial(rig_text: str, reference: list,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    port, vanishing = _vanishing_analyzer_port(monkeypatch)

    def edit(text: str) -> str:
        assert ANALYZER_URL in text
        return text.replace(f'"{ANALYZER_URL}"', f'"{vanishing}"\ncandidate_ports = ["sim://moved/nothing-here", '
                                                 '"sim://moved/ell14-back"]')

    rule = FaultRule("reappear", match="0ma", after=5, count=1, target="ell14-back")
    out = run(rig_text, device="analyzer", rules=(rule,), rig_edit=edit)
    assert port.opened == 2, "the rig must have tried the configured port first"
    assert_recovered(out, reference, "reappear")
    assert out.ports["analyzer"] == "sim://moved/ell14-back"
    assert out.stats["reconnects"] == 1
    (entry,) = out.fault_log
    assert "at sim://moved/ell14-back (it no longer answers at sim://usbadapter" in entry
    assert "re-identified ELL14 s/n 11400517" in entry


def test_rotator_gone_for_good_aborts_naming_the_ports_tried(rig_text: str, reference: list,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    _, vanishing = _vanishing_analyzer_port(monkeypatch)

    def edit(text: str) -> str:
        return text.replace(f'"{ANALYZER_URL}"', f'"{vanishing}"\ncandidate_ports = ["sim://moved/nothing-here"]')

    out = run(rig_text, device="analyzer", rules=(FaultRule("disconnect", match="0ma", after=29, count=1),),
              rig_edit=edit)
    assert_aborted(out, reference, "disconnect", "does not answer at sim://usbadapter", "sim://moved/nothing-here")
    assert any("reconnect failed" in f for f in out.fault_log)


# -- OBIS laser (serial SCPI) --------------------------------------------------------------------------------
# Emission on is "SOUR:AM:STAT ON": once per PSF bracket frame of the red line.

@pytest.mark.parametrize("kind", ["no_reply", "garble"])
def test_obis_lost_or_garbled_reply_is_recovered_by_the_driver(rig_text: str, reference: list, kind: str) -> None:
    # A lost "on" acknowledgement is checked with SOUR:AM:STAT? instead of being re-sent blindly.
    rules = (FaultRule(kind, match="SOUR:AM:STAT ON", after=1, count=1),
             FaultRule(kind, match="SOUR:POW:LEV:IMM:AMPL", after=1, count=1))
    out = run(rig_text, device="laser_red", rules=rules)
    assert out.plan.hits(kind) == 2
    assert_recovered(out, reference, kind)


def test_obis_busy_is_retried_and_recorded(rig_text: str, reference: list) -> None:
    out = run(rig_text, device="laser_red", rules=(FaultRule("busy", match="SOUR:AM:STAT ON", after=1, count=1),))
    assert_recovered(out, reference, "busy")
    assert out.stats["retries"] == 1
    (entry,) = out.fault_log
    assert "psf laser_red ObisBusy retry" in entry and "ERR-241" in entry


def test_obis_disconnect_while_switching_on_reconnects_off_first(rig_text: str, reference: list) -> None:
    out = run(rig_text, device="laser_red", rules=(FaultRule("disconnect", match="SOUR:AM:STAT ON", after=1,
                                                              count=1),), one_shot=True)
    assert_recovered(out, reference, "disconnect")
    assert out.stats["reconnects"] == 1
    (entry,) = out.fault_log
    assert "laser_red DeviceDisconnected reconnect" in entry
    assert "re-identified OBIS 635nm LX 100mW s/n OBIS-635-A1" in entry
    assert "line red confirmed off, 2 mW set again" in entry


def test_obis_disconnected_for_good_aborts_with_the_laser_off(rig_text: str, reference: list) -> None:
    # Every opened port takes "on" (the laser emits) and then dies: three reconnects, then the run gives up.
    out = run(rig_text, device="laser_red", rules=(FaultRule("disconnect", match="SOUR:AM:STAT ON", after=0,
                                                              count=1),))
    assert_aborted(out, reference, "disconnect", "DeviceDisconnected", "laser_red")
    # ... and opens it once more, only to switch the laser off (it was left emitting when the link died).
    assert out.stats["reconnects"] == 4 and "gave up" in out.fault_log[-1]
    assert "reopened once more to switch its laser off: confirmed off" in out.fault_log[-1]


def test_obis_port_answered_by_another_head_after_a_disconnect_aborts(rig_text: str, reference: list,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    # After the disconnect a different head (another serial number) answers at the port: it is not taken for
    # the one the session was recorded with; the run is aborted with the reason and every laser is off.
    from labrig.sim.obis import model_from_query

    opened = {"n": 0}

    def swapped(query: dict[str, str]) -> Any:
        opened["n"] += 1
        return model_from_query(query if opened["n"] == 1 else {**query, "serial": "OBIS-635-OTHER"})

    module = types.ModuleType("labrig_test_swapped_head")
    module.model_from_query = swapped  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, module.__name__, module)
    monkeypatch.setitem(_serial_host.DEVICE_FACTORIES, "obisport", f"{module.__name__}:model_from_query")

    def edit(text: str) -> str:
        return text.replace('port = "sim://obis?world=default&line=red', 'port = "sim://obisport?world=default&line=red')

    out = run(rig_text, device="laser_red", rules=(FaultRule("disconnect", match="SOUR:AM:STAT ON", after=1,
                                                              count=1),), one_shot=True, rig_edit=edit)
    assert opened["n"] == 2
    assert_aborted(out, reference, "disconnect", "laser_red")
    # The session's reason is the laser guard's failed "off" on the dead link (Context.laser_frames switches
    # the line off in a ``finally`` that replaces the error in flight); the fault log keeps the cause.
    assert any("reconnect failed" in f for f in out.fault_log)
    assert "OBIS-635-OTHER, not OBIS 635nm LX 100mW s/n OBIS-635-A1" in out.fault_log[-1]


# -- CLD101x laser (USBTMC) ----------------------------------------------------------------------------------
# The driver queries OUTP? after every OUTP ON/OFF; SOUR:CURR sets the power.

@pytest.mark.parametrize("kind", ["no_reply", "garble"])
def test_cld_lost_or_garbled_reply_is_recovered_by_the_driver(rig_text: str, reference: list, kind: str) -> None:
    out = run(rig_text, device="laser_green", rules=(FaultRule(kind, match="OUTP?", after=1, count=1),))
    assert_recovered(out, reference, kind)
    # the driver asked again by itself; the session's fault log still says so
    assert out.stats["retries"] == 0 and out.stats["driver_retries"] == 1
    (entry,) = out.fault_log
    assert "laser_green" in entry and "driver retry" in entry and "'OUTP?'" in entry


def test_cld_busy_beyond_the_driver_retry_is_retried_and_recorded(rig_text: str, reference: list) -> None:
    # The driver sends a NAKed command once more by itself; two NAKs in a row reach Context.call.
    out = run(rig_text, device="laser_green", rules=(FaultRule("busy", match="OUTP ON", after=1, count=2),))
    assert out.plan.hits("busy") == 2
    assert_recovered(out, reference, "busy")
    assert out.stats["retries"] == 1 and out.stats["driver_retries"] == 1
    driver, context = out.fault_log
    assert "laser_green DeviceBusy driver retry" in driver and "'OUTP ON'" in driver
    assert "laser_green DeviceBusy retry" in context


def test_cld_disconnect_while_switching_on_reconnects_off_first(rig_text: str, reference: list) -> None:
    # The controller drops off the USB before acting on OUTP ON; reopening finds it again by VID/PID/serial
    # (on the simulated rig a controller with that serial is plugged in again), checks it is off and sets
    # the power again before the frame is taken.
    out = run(rig_text, device="laser_green", rules=(FaultRule("disconnect", match="OUTP ON", after=1, count=1),))
    assert_recovered(out, reference, "disconnect")
    assert out.stats["reconnects"] == 1
    (entry,) = out.fault_log
    assert "laser_green DeviceDisconnected reconnect" in entry and "re-identified CLD1015 s/n M00512345" in entry
    assert "line green confirmed off, 2 mW set again" in entry


# -- camera --------------------------------------------------------------------------------------------------

def test_dropped_frame_is_captured_again_and_recorded(rig_text: str, reference: list) -> None:
    out = run(rig_text, device="camera", rules=(FaultRule("drop_frame", after=5, count=1),
                                                FaultRule("drop_frame", after=30, count=2)))
    assert out.plan.hits("drop_frame") == 3
    assert_recovered(out, reference, "drop_frame")
    assert out.stats["retries"] == 3 and len(out.fault_log) == 3
    assert all("camera DeviceTimeout retry" in e and "dropped frame" in e for e in out.fault_log)


def test_camera_dropping_every_frame_aborts(rig_text: str, reference: list) -> None:
    out = run(rig_text, device="camera", rules=(FaultRule("drop_frame", after=40, count=-1),))
    assert_aborted(out, reference, "drop_frame", "camera", "dropped frame")
    assert out.stats["retries"] == 3 and "gave up" in out.fault_log[-1]
