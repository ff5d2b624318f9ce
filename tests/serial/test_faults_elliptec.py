"""Each injected fault kind against the Elliptec driver: a typed error or a safe retry, and which."""

from __future__ import annotations

import itertools

import pytest

from labrig.drivers import elliptec
from labrig.errors import DeviceDisconnected, DeviceNotFound, DeviceTimeout
from labrig.sim import faults
from labrig.sim._serial_host import forget_moved

_names = itertools.count()


@pytest.fixture
def plan_name():
    names: list[str] = []

    def register(*rules: faults.FaultRule, seed: int = 0) -> str:
        name = f"elltest{next(_names)}"
        faults.register_plan(name, faults.FaultPlan(rules, seed=seed))
        names.append(name)
        return name

    yield register
    for n in names:
        faults.unregister_plan(n)
    forget_moved()


def open_rot(world, plan: str, *, retries=2, timeout_s=0.1, **keys):
    q = "&".join(f"{k}={v}" for k, v in {"world": world.name, "faults": plan, **keys}.items())
    return elliptec.from_config("analyzer", {"port": f"sim://elliptec?{q}", "timeout_s": timeout_s,
                                             "move_timeout_s": timeout_s, "retries": retries})


def sent(r) -> list[bytes]:
    """Commands the simulated device received (bytes written by the driver)."""
    return [b for d, b in r.bus.transport.serial.sim_host.log if d == "rx"]


def test_no_reply_to_a_query_is_retried(world, plan_name):
    with open_rot(world, plan_name(faults.FaultRule("no_reply", match="0gp"))) as r:
        assert r.position() == 0.0
        assert sent(r)[-3:] == [b"0gp", b"\r", b"0gp"]
        assert r.bus.transport.serial.sim_host.faults.hits("no_reply") == 1


def test_no_reply_forever_is_a_timeout_after_limited_retries(world, plan_name):
    with open_rot(world, plan_name(faults.FaultRule("no_reply", match="0gp", count=-1)), retries=2) as r:
        with pytest.raises(DeviceTimeout, match="failed 3 times"):
            r.position()
        assert sent(r).count(b"0gp") == 3


def test_no_reply_to_a_move_is_recovered_by_reading_the_position(world, plan_name):
    with open_rot(world, plan_name(faults.FaultRule("no_reply", match="0ma"))) as r:
        assert r.move_to(90) == pytest.approx(90, abs=0.01)
        assert sent(r).count(b"0ma00008C00") == 1  # not re-sent
        assert world.rotator("analyzer") == pytest.approx(90, abs=0.01)


def test_late_reply_within_the_timeout_is_simply_awaited(world, plan_name):
    with open_rot(world, plan_name(faults.FaultRule("late_reply", match="0gp", delay_s=0.05)),
                  timeout_s=0.5) as r:
        assert r.position() == 0.0
        assert sent(r).count(b"0gp") == 1


def test_late_reply_past_the_timeout_is_retried(world, plan_name):
    with open_rot(world, plan_name(faults.FaultRule("late_reply", match="0gp", delay_s=0.3)),
                  timeout_s=0.1) as r:
        assert r.position() == 0.0
        assert sent(r).count(b"0gp") == 2


def test_garbled_query_reply_is_retried(world, plan_name):
    with open_rot(world, plan_name(faults.FaultRule("garble", match="0in"), seed=3)) as r:
        assert r.identity().serial == "11400517"
        assert sent(r).count(b"0in") == 2


def test_garbled_move_reply_is_recovered_without_moving_again(world, plan_name):
    with open_rot(world, plan_name(faults.FaultRule("garble", match="0ma"), seed=5)) as r:
        assert r.move_to(45) == pytest.approx(45, abs=0.01)
        assert sent(r).count(b"0ma00004600") == 1


def test_truncated_reply_is_retried(world, plan_name):
    with open_rot(world, plan_name(faults.FaultRule("truncate", match="0gp", count=2), seed=1)) as r:
        r.move_to(10)
        assert r.position() == pytest.approx(10, abs=0.01)
        assert sent(r).count(b"0gp") == 3


def test_busy_query_is_retried(world, plan_name):
    with open_rot(world, plan_name(faults.FaultRule("busy", match="0gv"))) as r:
        assert r.velocity() == 100
        assert sent(r).count(b"0gv") == 2


def test_busy_move_is_not_resent_and_raises_busy(world, plan_name):
    with open_rot(world, plan_name(faults.FaultRule("busy", match="0ma"))) as r:
        with pytest.raises(elliptec.ElliptecBusy, match="not re-sent") as info:
            r.move_to(45)
        assert info.value.retryable and info.value.code == 9
        assert sent(r).count(b"0ma00004600") == 1
        assert r.move_to(45) == pytest.approx(45, abs=0.01)  # the caller may retry


def test_stall_raises_mechanical_timeout_and_reports_where_the_mount_stopped(world, plan_name):
    with open_rot(world, plan_name(faults.FaultRule("stall", match="0ma"))) as r:
        with pytest.raises(elliptec.ElliptecMechanicalTimeout) as info:
            r.move_to(90)
        assert info.value.code == 2 and info.value.position_deg == pytest.approx(45, abs=0.01)
        assert world.rotator("analyzer") == pytest.approx(45, abs=0.01)
        assert r.status() == 0  # the driver already cleared the stored code


def test_disconnect_mid_command_raises_disconnected_every_time(world, plan_name):
    with open_rot(world, plan_name(faults.FaultRule("disconnect", match="0ma"))) as r:
        with pytest.raises(DeviceDisconnected) as info:
            r.move_to(30)
        assert info.value.device == "analyzer" and info.value.port.startswith("sim://elliptec")
        with pytest.raises(DeviceDisconnected):
            r.position()


def test_reappear_on_another_port_is_found_by_serial(world, plan_name):
    plan = plan_name(faults.FaultRule("reappear", match="0ma", target="usb7"))
    r = open_rot(world, plan, serial="11400777")
    with r:
        with pytest.raises(DeviceDisconnected):
            r.move_to(60)  # the device acted on the command, then vanished
    candidates = ["sim://moved/nothing-here", f"sim://elliptec?world={world.name}&serial=11400001",
                  "sim://moved/usb7"]
    port, address = elliptec.find_port("11400777", candidates, addresses=[0], timeout_s=0.1)
    assert (port, address) == ("sim://moved/usb7", "0")
    with elliptec.from_config("analyzer", {"port": port, "address": address}) as again:
        assert again.identity().serial == "11400777"
        assert again.position() == pytest.approx(60, abs=0.01)  # same device, same state
    with pytest.raises(DeviceNotFound, match="11400778"):
        elliptec.find_port("11400778", candidates, addresses=[0], timeout_s=0.05)


def test_faults_are_reachable_from_the_open_port_and_replay_identically(world, plan_name):
    name = plan_name(faults.FaultRule("garble", match="0gp", count=-1, probability=0.5), seed=42)
    runs = []
    for _ in range(2):
        with open_rot(world, name, retries=10) as r:
            for _ in range(8):
                r.position()
            live = r.bus.transport.serial.sim_host.faults
            runs.append([e.command for e in live.fired])
            assert r.bus.transport.serial.sim_device is r.bus.transport.serial.sim_host.model
    assert runs[0] == runs[1] and 0 < len(runs[0]) < 8 * 11
