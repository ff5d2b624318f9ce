"""Byte-exact protocol tests of the Elliptec driver: each script is the wire specification."""

from __future__ import annotations

import pytest
import serial_wire as wire

from labrig.drivers.elliptec import (
    ElliptecBus,
    ElliptecBusy,
    ElliptecFault,
    ElliptecMechanicalTimeout,
    ElliptecRotator,
)
from labrig.errors import ConfigError, DeviceBusy, DeviceDisconnected, DeviceTimeout, ReplyError

IN0 = (b"0in", b"0IN0E1140051720231701016800023000\r\n")  # a real ELL14's reply [docs/devices.md §1.4 FIELD]


def rotator(transport, address=0, retries=2):
    return ElliptecRotator(ElliptecBus(transport, retries=retries, timeout_s=0.05, move_timeout_s=0.05),
                           address, name="analyzer")


def test_identify_reads_every_field_from_the_reply():
    with wire.expected_protocol([IN0]) as t:
        r = rotator(t)
        ident = r.identity()
    assert (ident.model, ident.serial, ident.firmware) == ("ELL14", "11400517", "17")
    assert ident.extra["year"] == 2023 and ident.extra["travel"] == 360 and ident.extra["pulses"] == 143360
    assert r.pulses_per_deg == pytest.approx(143360 / 360)


def test_pulses_come_from_the_reply_not_a_table():
    # the manual's 262144 pulses per turn: 45 deg is then 0x8000 pulses [docs/devices.md §1.6]
    script = [(b"0in", b"0IN0E1140051720231701016800040000\r\n"),
              (b"0ma00008000", b"0PO00008000\r\n")]
    with wire.expected_protocol(script) as t:
        assert rotator(t).move_to(45.0) == pytest.approx(45.0)


def test_home_move_absolute_relative_and_position():
    script = [IN0,
              (b"0ho0", b"0PO00000000\r\n"),
              (b"0ma00008C00", b"0PO00008C00\r\n"),  # 90 deg = 35840 pulses [docs/devices.md §1.6]
              (b"0mrFFFFBA00", b"0PO00004600\r\n"),  # -45 deg relative
              (b"0gp", b"0PO00004600\r\n")]
    with wire.expected_protocol(script) as t:
        r = rotator(t)
        assert r.home() == 0.0
        assert r.move_to(90.0) == pytest.approx(90.0)
        assert r.move_by(-45.0) == pytest.approx(45.0)
        assert r.position() == pytest.approx(45.0)


def test_move_to_is_modular():
    script = [IN0, (b"0ma00004600", b"0PO00004600\r\n"), (b"0ma00000000", b"0PO00000000\r\n")]
    with wire.expected_protocol(script) as t:
        r = rotator(t)
        assert r.move_to(405.0) == pytest.approx(45.0)  # 405 = 45 (mod 360)
        assert r.move_to(-360.0) == 0.0


def test_negative_positions_are_reported_modulo_one_turn():
    script = [IN0, (b"0gp", b"0POFFFFBA00\r\n")]  # -17920 pulses = -45 deg
    with wire.expected_protocol(script) as t:
        assert rotator(t).position() == pytest.approx(315.0)


def test_velocity_get_set_and_stop():
    script = [IN0, (b"0gv", b"0GV64\r\n"), (b"0sv32", b"0GS00\r\n"), (b"0st", b"0GS00\r\n")]
    with wire.expected_protocol(script) as t:
        r = rotator(t)
        assert r.velocity() == 100
        r.set_velocity(50)
        r.stop()


def test_bad_velocity_is_refused_before_anything_is_sent():
    with wire.expected_protocol([IN0]) as t:
        r = rotator(t)
        with pytest.raises(ConfigError, match="velocity"):
            r.set_velocity(101)


def test_stop_on_an_ell18_is_a_typed_fault_and_the_code_is_cleared():
    script = [(b"1in", b"1IN121140051820231701016800023000\r\n"),
              (b"1st", b"1GS03\r\n"), (b"1gs", b"1GS03\r\n")]
    with wire.expected_protocol(script) as t:
        r = rotator(t, address=1)
        assert r.identity().model == "ELL18"
        with pytest.raises(ElliptecFault) as info:
            r.stop()
    assert info.value.code == 3 and "not supported" in info.value.meaning
    assert info.value.device == "analyzer" and info.value.port == "script://"


def test_out_of_range_move_raises_with_code_then_clears_with_gs():
    script = [IN0, (b"0ma00004600", b"0GS0C\r\n"), (b"0gs", b"0GS0C\r\n")]
    with wire.expected_protocol(script) as t:
        r = rotator(t)
        with pytest.raises(ElliptecFault) as info:
            r.move_to(45)
    assert info.value.code == 0x0C and info.value.meaning == "out of range"


def test_stall_raises_mechanical_timeout_with_the_stop_position():
    script = [IN0, (b"0ma00008C00", b"0GS02\r\n"), (b"0gs", b"0GS02\r\n"), (b"0gp", b"0PO00004600\r\n")]
    with wire.expected_protocol(script) as t:
        r = rotator(t)
        with pytest.raises(ElliptecMechanicalTimeout) as info:
            r.move_to(90)
    assert info.value.code == 2 and info.value.position_deg == pytest.approx(45.0)


def test_unsolicited_button_frames_are_skipped():
    script = [IN0, (b"0gp", b"0BS09\r\n0BO00004600\r\n0PO00004600\r\n")]
    with wire.expected_protocol(script) as t:
        r = rotator(t)
        assert r.position() == pytest.approx(45.0)
        assert [f.command for f in r.bus.unsolicited] == ["BS", "BO"]


def test_interim_busy_during_a_move_is_waited_through():
    script = [IN0, (b"0ma00004600", b"0GS09\r\n0PO00004600\r\n")]
    with wire.expected_protocol(script) as t:
        assert rotator(t).move_to(45) == pytest.approx(45.0)


def test_garbled_query_is_retried_after_a_parser_reset():
    script = [IN0, (b"0gp", b"0PO0#004600\r\n"), (b"\r", b""), (b"0gp", b"0PO00004600\r\n")]
    with wire.expected_protocol(script) as t:
        assert rotator(t).position() == pytest.approx(45.0)


def test_lost_query_reply_is_retried_then_raises_timeout():
    script = [IN0, (b"0gp", b""), (b"\r", b""), (b"0gp", b""), (b"\r", b"")]
    with wire.expected_protocol(script) as t:
        r = rotator(t, retries=1)
        with pytest.raises(DeviceTimeout, match="failed 2 times"):
            r.position()


def test_busy_query_is_retried_then_raises_device_busy():
    script = [IN0, (b"0gp", b"0GS09\r\n"), (b"0gp", b"0GS09\r\n")]
    with wire.expected_protocol(script) as t:
        r = rotator(t, retries=1)
        with pytest.raises(ElliptecBusy) as info:
            r.position()
    assert isinstance(info.value, DeviceBusy) and info.value.retryable


def test_lost_move_reply_is_recovered_by_reading_the_position_not_by_moving_again():
    script = [IN0, (b"0ma00004600", b""), (b"\r", b""), (b"0gp", b"0PO00004600\r\n")]
    with wire.expected_protocol(script) as t:
        assert rotator(t).move_to(45) == pytest.approx(45.0)


def test_lost_move_reply_with_the_mount_elsewhere_raises_and_says_where():
    script = [IN0, (b"0ma00004600", b"0PO000"), (b"\r", b""), (b"0gp", b"0PO00001000\r\n")]
    with wire.expected_protocol(script) as t:
        with pytest.raises(DeviceTimeout, match="not re-sent"):
            rotator(t).move_to(45)


def test_garbled_move_reply_is_a_reply_error_when_the_target_was_not_reached():
    script = [IN0, (b"0ma00004600", b"0PO00%04600\r\n"), (b"\r", b""), (b"0gp", b"0PO00000000\r\n")]
    with wire.expected_protocol(script) as t:
        with pytest.raises(ReplyError, match="not re-sent"):
            rotator(t).move_to(45)


def test_reply_from_the_wrong_address_is_not_accepted():
    script = [IN0, (b"0gp", b"1PO00004600\r\n"), (b"\r", b""), (b"0gp", b"0PO00004600\r\n")]
    with wire.expected_protocol(script) as t:
        assert rotator(t).position() == pytest.approx(45.0)


def test_two_modules_share_one_bus():
    script = [IN0, (b"1in", b"1IN121140051820231701016800023000\r\n"),
              (b"0ma00004600", b"0PO00004600\r\n"), (b"1ma00008C00", b"1PO00008C00\r\n")]
    with wire.expected_protocol(script) as t:
        bus = ElliptecBus(t, timeout_s=0.05)
        a, b = ElliptecRotator(bus, 0, name="a"), ElliptecRotator(bus, "1", name="b")
        assert a.move_to(45) == pytest.approx(45.0)
        assert b.move_to(90) == pytest.approx(90.0)


def test_closed_rotator_refuses_commands():
    with wire.expected_protocol([IN0]) as t:
        r = rotator(t)
        r.close()
        r.close()  # idempotent
        with pytest.raises(Exception, match="closed"):
            r.position()


def test_closed_port_raises_disconnected():
    with wire.expected_protocol([IN0]) as t:
        r = rotator(t)
        t.close()
        with pytest.raises(DeviceDisconnected):
            r.position()


@pytest.mark.parametrize("address", [16, -1, "G", "10", True])
def test_bad_address_names_the_fix(address):
    with wire.expected_protocol([]) as t:
        with pytest.raises(ConfigError, match="0-15"):
            ElliptecRotator(ElliptecBus(t), address)
