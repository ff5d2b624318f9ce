"""Contract tests: the Elliptec driver against its simulator, through sim:// URLs and pyserial."""

from __future__ import annotations

import pytest
import serial

from labrig.drivers import elliptec
from labrig.drivers._serial import SerialTransport
from labrig.errors import ConfigError, DeviceNotFound, DeviceTimeout


def url(world, **keys) -> str:
    q = "&".join(f"{k}={v}" for k, v in {"world": world.name, **keys}.items())
    return f"sim://elliptec?{q}"


def open_rot(world, name="analyzer", address=0, **keys):
    return elliptec.from_config(name, {"port": url(world, **keys), "address": address, "timeout_s": 0.2,
                                       "move_timeout_s": 0.3, "retries": 2, "kind": "rotator"})


def test_identity_comes_from_the_simulated_in_reply(world):
    with open_rot(world, serial="11400999", pulses=262144) as r:
        ident = r.identity()
        assert ident.serial == "11400999" and ident.model == "ELL14"
        assert ident.extra["pulses"] == 262144 and r.pulses_per_deg == pytest.approx(262144 / 360)
        assert ident.port.startswith("sim://elliptec")


def test_home_move_position_and_the_world_follows(world):
    with open_rot(world) as r:
        assert r.home() == 0.0
        assert r.move_to(90) == pytest.approx(90.0, abs=1 / r.pulses_per_deg)
        assert world.rotator("analyzer") == pytest.approx(90.0, abs=0.01)
        assert r.move_by(-135) == pytest.approx(315.0, abs=0.01)  # modular
        assert r.position() == pytest.approx(315.0, abs=0.01)
        assert world.rotator("analyzer") == pytest.approx(315.0, abs=0.01)


def test_moves_take_motor_time_on_the_sim_clock(world):
    with open_rot(world, speed=90, settle=0.1) as r:
        t0 = world.clock.now()
        r.move_to(90)  # 90 deg at 90 deg/s + 0.1 s settle
        assert world.clock.now() - t0 == pytest.approx(1.1)
        r.set_velocity(50)
        t1 = world.clock.now()
        r.move_to(0)  # half speed: 2 s + settle
        assert world.clock.now() - t1 == pytest.approx(2.1)


def test_two_modules_on_one_bus_share_one_transport(world):
    port = url(world, bus="0:ELL14,1:ELL18", key="analyzer,polarizer")
    a = elliptec.from_config("a", {"port": port, "address": 0})
    b = elliptec.from_config("b", {"port": port, "address": 1})
    try:
        assert a.bus is b.bus
        assert b.identity().model == "ELL18" and a.identity().serial != b.identity().serial
        a.move_to(45)
        b.move_to(10)
        assert world.rotator("analyzer") == pytest.approx(45, abs=0.01)
        assert world.rotator("polarizer") == pytest.approx(10, abs=0.01)
        with pytest.raises(elliptec.ElliptecFault) as info:
            b.stop()  # ELL18: st is "command error or not supported"
        assert info.value.code == 3
        a.stop()
        assert b.status() == 0  # the fault was cleared by the driver's gs
    finally:
        a.close()
        assert b.bus.transport.is_open
        b.close()
        assert not b.bus.transport.is_open


def test_missing_address_is_a_timeout(world):
    with pytest.raises(DeviceTimeout):
        open_rot(world, address=5)


def test_reject_range_mode_answers_out_of_range(world):
    with open_rot(world, range="reject") as r:
        r.move_to(350)
        with pytest.raises(elliptec.ElliptecFault) as info:
            r.move_by(20)  # 370 deg is past the travel
        assert info.value.code == 0x0C
        assert r.position() == pytest.approx(350, abs=0.01)


def test_interim_busy_mode(world):
    with open_rot(world, interim_busy="true") as r:
        assert r.move_to(30) == pytest.approx(30, abs=0.01)


def test_simulator_framing_byte_for_byte(world):
    ser = serial.serial_for_url(url(world, bus="0:ELL14,2:ELL14"), timeout=0.05)
    try:
        ser.write(b"0gs\r\n")  # a trailing CR LF is accepted
        assert ser.read_until(b"\r\n") == b"0GS00\r\n"
        ser.write(b"0ma0000")  # partial command ...
        ser.write(b"\r")  # ... cancelled by CR
        ser.write(b"2gp")
        assert ser.read_until(b"\r\n") == b"2PO00000000\r\n"
        ser.write(b"7gp")  # no module at 7: silence
        assert ser.read_until(b"\r\n") == b""
        ser.write(b"0zz")  # unknown command
        assert ser.read_until(b"\r\n") == b"0GS03\r\n"
        ser.write(b"0gs")  # the stored error is reported once, then cleared
        assert ser.read(7) == b"0GS03\r\n"
        ser.write(b"0gs")
        assert ser.read(7) == b"0GS00\r\n"
        ser.write(b"0i1")
        assert ser.read_until(b"\r\n") == b"0I1100428FFFFFFFF00BD008B\r\n"  # manual example [MAN §MOTOR1INFO]
        ser.write(b"0ca3")
        assert ser.read_until(b"\r\n") == b"3GS00\r\n"  # acknowledged from the new address
        assert ser.in_waiting == 0
    finally:
        ser.close()


def test_sim_url_errors_name_the_key(world):
    with pytest.raises(ConfigError, match="bogus"):
        SerialTransport(url(world, bogus=1), device="x")
    with pytest.raises(ConfigError, match="address"):
        SerialTransport(url(world, bus="Q:ELL14"), device="x")
    with pytest.raises(ConfigError, match="model"):
        SerialTransport(url(world, bus="0:ELL99"), device="x")


def test_unopenable_port_is_device_not_found():
    with pytest.raises(DeviceNotFound) as info:
        SerialTransport("/dev/does-not-exist-labrig", device="analyzer")
    assert info.value.device == "analyzer" and info.value.port == "/dev/does-not-exist-labrig"


def test_missing_port_in_config():
    with pytest.raises(ConfigError, match="port"):
        elliptec.from_config("analyzer", {"address": 0})


def test_real_time_clock_moves_take_wall_time_and_answer_busy_meanwhile():
    import time

    from labrig.sim.clock import SimClock
    from labrig.sim.world import World, drop_world, register_world

    w = register_world("serialtest-realtime", World(clock=SimClock(instant=False)))
    w.name = "serialtest-realtime"
    try:
        ser = serial.serial_for_url(url(w, speed=900, settle=0), timeout=1.0)
        try:
            t0 = time.monotonic()
            ser.write(b"0ma00008C00")  # 90 deg at 900 deg/s: 0.1 s
            ser.write(b"0gp")  # while moving
            assert ser.read_until(b"\r\n") == b"0GS09\r\n"
            assert ser.read_until(b"\r\n") == b"0PO00008C00\r\n"
            assert time.monotonic() - t0 >= 0.09
        finally:
            ser.close()
    finally:
        drop_world("serialtest-realtime")


def test_simulator_drops_a_partial_command_after_two_seconds_of_silence():
    from labrig.sim.clock import SimClock
    from labrig.sim.elliptec import ElliptecBusModel, ElliptecUnit

    m = ElliptecBusModel([ElliptecUnit("0", "ELL14", "11400517", 143360, "analyzer")], clock=SimClock())
    assert m.feed(b"0ma0000", 10.0) == []
    assert m.feed(b"0gp", 12.5) == ["0gp"]  # MAN §3: the partial packet was dropped
    assert m.feed(b"0ma0000", 20.0) == [] and m.feed(b"4600", 21.0) == ["0ma00004600"]


@pytest.mark.parametrize("cfg", [{"timeout_s": "soon"}, {"retries": -1}, {"retries": 1.5},
                                 {"move_timeout_s": float("nan")}])
def test_bad_config_values_are_config_errors(world, cfg):
    with pytest.raises(ConfigError, match=next(iter(cfg))):
        elliptec.from_config("analyzer", {"port": url(world), **cfg})


def test_unknown_fault_plan_in_the_url_is_a_config_error(world):
    with pytest.raises(ConfigError, match="register_plan"):
        SerialTransport(url(world, faults="nope"), device="x")
