"""OBIS driver: byte-exact protocol scripts, contract tests against the simulator, and faults."""

from __future__ import annotations

import itertools

import pytest
import serial
import serial_wire as wire
from _labrig_testing.serial_sims import OBIS_CLOSE, OK, obis_open_script

from labrig.drivers import obis
from labrig.errors import (
    ConfigError,
    DeviceBusy,
    DeviceDisconnected,
    DeviceTimeout,
    LaserSafetyError,
    ReplyError,
)
from labrig.sim import faults

OPEN = obis_open_script(idn=b"Coherent, Inc - OBIS 637nm 100mW - 1.0.5", firmware=b"1.0.5")
CLOSE = OBIS_CLOSE


def laser(t, retries=1):
    return obis.ObisLaser(t, name="laser_red", line="red", retries=retries)


# -- byte-exact scripts ---------------------------------------------------------------------------------
def test_open_identifies_and_leaves_the_laser_dark():
    with wire.expected_protocol(OPEN + CLOSE) as t:
        las = laser(t)
        ident = las.identity()
        las.close()
        las.close()  # idempotent: nothing more on the wire
    assert (ident.model, ident.serial, ident.firmware) == ("OBIS 637nm LX 100mW", "12345", "1.0.5")
    assert las.wavelength_nm == 637 and las.max_mw == pytest.approx(100.0)


def test_power_in_mw_at_the_api_and_watts_on_the_wire():
    script = OPEN + [(b"SOUR:POW:LEV:IMM:AMPL 0.02500\r\n", OK),
                     (b"SOUR:AM:STAT ON\r\n", OK),
                     (b"SOUR:AM:STAT?\r\n", b"ON\r\nOK\r\n"),
                     (b"SOUR:POW:LEV?\r\n", b"0.02498\r\nOK\r\n"),
                     (b"SOUR:POW:LEV:IMM:AMPL?\r\n", b"0.02500\r\nOK\r\n"),
                     (b"SOUR:AM:STAT OFF\r\n", OK)] + CLOSE
    with wire.expected_protocol(script) as t:
        las = laser(t)
        las.set_power_mw(25.0)
        las.on()
        assert las.is_on()
        assert las.power_mw() == pytest.approx(24.98)
        assert las.setpoint_mw() == pytest.approx(25.0)
        las.off()
        las.close()


def test_power_outside_the_head_range_is_refused_before_anything_is_sent():
    with wire.expected_protocol(OPEN + CLOSE) as t:
        las = laser(t)
        for bad in (100.5, -1.0, float("nan"), float("inf")):
            with pytest.raises(LaserSafetyError, match="power"):
                las.set_power_mw(bad)
        las.close()


def test_error_reply_is_a_typed_fault():
    script = OPEN + [(b"SOUR:POW:LEV:IMM:AMPL 0.05000\r\n", b"ERR-220\r\n")] + CLOSE
    with wire.expected_protocol(script) as t:
        las = laser(t, retries=0)
        with pytest.raises(obis.ObisError) as info:
            las.set_power_mw(50)
        assert info.value.code == 220 and info.value.meaning == "invalid parameter"
        las.close()


def test_on_with_the_interlock_open_is_a_laser_safety_error():
    script = OPEN + [(b"SOUR:AM:STAT ON\r\n", b"ERR-221\r\n"), (b"SYST:LOCK?\r\n", b"OFF\r\nOK\r\n")] + CLOSE
    with wire.expected_protocol(script) as t:
        las = laser(t)
        with pytest.raises(LaserSafetyError, match="interlock"):
            las.on()
        las.close()


def test_lost_on_acknowledgement_is_checked_not_resent():
    script = OPEN + [(b"SOUR:AM:STAT ON\r\n", b""), (b"SOUR:AM:STAT?\r\n", b"ON\r\nOK\r\n")] + CLOSE
    with wire.expected_protocol(script) as t:
        las = laser(t)
        las.on()
        las.close()


def test_lost_on_acknowledgement_with_emission_off_raises():
    script = OPEN + [(b"SOUR:AM:STAT ON\r\n", b"O"), (b"SOUR:AM:STAT?\r\n", b"OFF\r\nOK\r\n")] + CLOSE
    with wire.expected_protocol(script) as t:
        las = laser(t)
        with pytest.raises(DeviceTimeout, match="not re-sent"):
            las.on()
        las.close()


def test_garbled_query_is_retried_and_off_is_resent_until_acknowledged():
    script = OPEN + [(b"SOUR:POW:LEV?\r\n", b"0.0\x0710\r\nOK\r\n"), (b"SOUR:POW:LEV?\r\n", b"0.00000\r\nOK\r\n"),
                     (b"SOUR:AM:STAT OFF\r\n", b"OQ\r\n"), (b"SOUR:AM:STAT OFF\r\n", OK)] + CLOSE
    with wire.expected_protocol(script) as t:
        las = laser(t)
        assert las.power_mw() == 0.0
        las.off()
        las.close()


def test_faults_reads_interlock_and_fault_word():
    script = OPEN + [(b"SYST:LOCK?\r\n", b"OFF\r\nOK\r\n"), (b"SYST:FAUL?\r\n", b"00000021\r\nOK\r\n")] + CLOSE
    with wire.expected_protocol(script) as t:
        las = laser(t)
        assert las.faults() == ["interlock open", "base plate temperature out of range", "diode over current"]
        las.close()


def test_busy_is_retried_then_raised_as_device_busy():
    script = OPEN + [(b"SYST:STAT?\r\n", b"ERR-241\r\n"), (b"SYST:STAT?\r\n", b"ERR-241\r\n")] + CLOSE
    with wire.expected_protocol(script) as t:
        las = laser(t, retries=1)
        with pytest.raises(DeviceBusy):
            las.status_word()
        las.close()


# -- against the simulator ------------------------------------------------------------------------------
_names = itertools.count()


def sim_url(world, **keys) -> str:
    q = "&".join(f"{k}={v}" for k, v in {"world": world.name, "line": "red", **keys}.items())
    return f"sim://obis?{q}"


def open_sim(world, plan=None, **keys):
    if plan is not None:
        name = f"obistest{next(_names)}"
        faults.register_plan(name, plan)
        keys["faults"] = name
    return obis.from_config("laser_red", {"port": sim_url(world, **keys), "line": "red", "timeout_s": 0.1,
                                          "wavelength_nm": keys.get("wavelength", 637), "channels": ["R"]})


def test_sim_contract_on_power_off_and_world(world):
    with open_sim(world, max_mw=50, serial="OB-7") as las:
        assert las.identity().serial == "OB-7" and las.max_mw == pytest.approx(50)
        las.set_power_mw(5.0)
        assert world.laser("red").on is False and world.laser("red").power_mw == pytest.approx(5.0)
        assert las.power_mw() == 0.0  # dark until switched on
        las.on()
        assert las.is_on() and world.laser("red").on
        assert las.power_mw() == pytest.approx(5.0)
        assert las.faults() == []
        assert las.state()["on"] is True
    assert world.laser("red").on is False  # close switched it off


def test_sim_interlock_refuses_emission_and_reports_it(world):
    with open_sim(world, interlock="open") as las:
        with pytest.raises(LaserSafetyError):
            las.on()
        assert not world.laser("red").on and las.faults() == ["interlock open"]


def test_sim_wavelength_mismatch_is_a_config_error(world):
    with pytest.raises(ConfigError, match="wavelength"):
        obis.from_config("l", {"port": sim_url(world, wavelength=520), "wavelength_nm": 637})


def test_sim_scpi_forms_and_error_replies_byte_for_byte(world):
    ser = serial.serial_for_url(sim_url(world, max_mw=100), timeout=0.05)
    try:
        ser.write(b"source:am:state?\r\n")  # long form, lower case
        assert ser.read(9) == b"OFF\r\nOK\r\n"
        ser.write(b"SOUR:POW:LEV:AMPL 0.2\r\n")  # above the 100 mW limit
        assert ser.read_until(b"\r\n") == b"ERR-220\r\n"
        ser.write(b"SOUR:BOGUS?\r\n")
        assert ser.read_until(b"\r\n") == b"ERR-100\r\n"
        ser.write(b"SYST:COMM:HAND OFF\r\nSOUR:AM:STAT?\r\n")  # without handshake: just the value
        assert ser.read_until(b"\r\n") == b"OFF\r\n"
        assert ser.read_until(b"\r\n") == b""
        ser.write(b"SYST:ERR:COUN?\r")
        assert ser.read_until(b"\r\n") == b"2\r\n"
    finally:
        ser.close()


@pytest.mark.parametrize("kind", ["no_reply", "garble", "truncate", "late_reply"])
def test_sim_faults_on_queries_are_retried(world, kind):
    plan = faults.FaultPlan([faults.FaultRule(kind, match="SOUR:POW:LEV?", delay_s=0.3)], seed=2)
    with open_sim(world, plan) as las:
        assert las.power_mw() == 0.0
        host = las.transport.serial.sim_host
        assert host.faults.hits(kind) == 1
        assert [b for d, b in host.log if d == "rx"].count(b"SOUR:POW:LEV?\r\n") == 2


@pytest.mark.parametrize("kind", ["no_reply", "garble", "truncate"])
def test_sim_fault_on_emission_on_is_verified_not_resent(world, kind):
    plan = faults.FaultPlan([faults.FaultRule(kind, match="SOUR:AM:STAT ON")], seed=4)
    with open_sim(world, plan) as las:
        las.on()
        assert world.laser("red").on
        host = las.transport.serial.sim_host
        assert [b for d, b in host.log if d == "rx"].count(b"SOUR:AM:STAT ON\r\n") == 1


def test_sim_busy_is_retried(world):
    with open_sim(world, faults.FaultPlan([faults.FaultRule("busy", match="SYST:STAT?")])) as las:
        assert las.status_word() & 0x4  # ready


def test_sim_stall_does_not_apply_to_a_laser(world):
    with open_sim(world, faults.FaultPlan([faults.FaultRule("stall", match="SOUR:AM:STAT ON")])) as las:
        las.on()  # not a motion command: the simulator acts normally
        assert las.is_on()


def test_sim_disconnect_raises_and_close_still_works(world):
    las = open_sim(world, faults.FaultPlan([faults.FaultRule("disconnect", match="SOUR:POW:LEV:IMM:AMPL")]))
    with pytest.raises(DeviceDisconnected):
        las.set_power_mw(1.0)
    with pytest.raises(DeviceDisconnected):
        las.off()
    las.close()  # best effort off, then the port is closed without raising
    assert not las.transport.is_open


def test_parsers_reject_bad_values():
    for garbled in ("nan", "inf", "1_0", "\u0661\u0662", " 1", "1 ", "", "1e", "--1", "0x1A", "1.2.3"):
        with pytest.raises(ReplyError):
            obis.parse_float(garbled, "x")
    for text, value in (("0.100", 0.1), ("1.000e-01", 0.1), ("-5", -5.0), (".5", 0.5), ("2.", 2.0), ("+1E+2", 100.0)):
        assert obis.parse_float(text, "x") == value
    with pytest.raises(ReplyError):
        obis.parse_onoff("MAYBE", "x")
    with pytest.raises(ReplyError):
        obis.parse_hex_word("12G", "x")
    assert obis.error_code("ERR-100") == 100 and obis.error_code("ERR100") == 100 and obis.error_code("OK") is None


@pytest.mark.parametrize("cfg", [{"baudrate": "fast"}, {"timeout_s": 0}, {"wavelength_nm": "red"}])
def test_obis_bad_config_values_are_config_errors(world, cfg):
    with pytest.raises(ConfigError):
        obis.from_config("laser", {"port": sim_url(world), **cfg})
