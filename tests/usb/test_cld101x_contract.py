"""Contract: the CLD101x driver against the simulated controller through the fake backend, and the
simulator's SCPI behaviour (short/long forms, error queue, limits, protections, world state)."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from labrig.drivers._usbtmc import USBTMCTransport
from labrig.drivers.cld101x import from_config, parse_bool, parse_error_reply, parse_idn, parse_number
from labrig.errors import ConfigError, DeviceFault, LaserSafetyError, ReplyError
from labrig.sim.cld101x import SimCLD101x


@pytest.fixture
def drv(sim_cld, cld_cfg):
    d = from_config("laser_green", cld_cfg)
    yield d
    d.close()


@pytest.fixture
def raw(sim_cld, backend):
    """A bare transport to the simulator, for SCPI-level checks."""
    t = USBTMCTransport(vid=0x1313, pid=0x804F, serial="M00512345", backend=backend)
    yield t
    t.close()


def test_identity_and_limit_written_at_open(drv, sim_cld):
    assert drv.identity().model == "CLD1015" and drv.identity().serial == "M00512345"
    assert sim_cld.limit_a == pytest.approx(0.060)


def test_power_round_trip_and_world_state(drv, sim_cld, world):
    drv.set_power_mw(4.0)  # 20 mA + 4/0.25 = 36 mA
    assert drv.current_ma() == pytest.approx(36.0)
    assert drv.power_mw() == 0.0  # measured current is 0 while off
    assert world.laser("green").on is False
    drv.on()
    assert drv.is_on() and world.laser("green").on is True
    assert drv.power_mw() == pytest.approx(4.0)
    assert world.laser("green").power_mw == pytest.approx(4.0) == sim_cld.emitted_mw
    drv.off()
    assert not drv.is_on() and world.laser("green").on is False and sim_cld.emitted_mw == 0.0


@pytest.mark.parametrize("setup, condition", [
    (lambda s: s.set_tec(False), "TEC off"),
    (lambda s: s.set_interlock(False), "interlock open"),
    (lambda s: s.set_keylock(False), "keylock off"),
])
def test_on_refused_names_the_condition_and_stays_dark(drv, sim_cld, world, setup, condition):
    drv.set_power_mw(1.0)
    setup(sim_cld)
    assert condition in drv.faults()
    with pytest.raises(DeviceFault, match=condition):
        drv.on()
    assert world.laser("green").on is False and "OUTP ON" not in sim_cld.received


def test_simulator_itself_refuses_outp_on_with_minus_221(raw, sim_cld):
    sim_cld.set_interlock(False)
    raw.write("OUTP ON")
    assert raw.query("SYST:ERR?") == '-221,"Settings conflict;interlock open"'
    assert raw.query("OUTP?") == "0"


def test_interlock_opening_while_on_switches_off(drv, sim_cld, world):
    drv.set_power_mw(1.0)
    drv.on()
    sim_cld.set_interlock(False)
    assert world.laser("green").on is False and not drv.is_on()
    assert drv.interlock_open()


def test_tec_off_while_on_switches_the_ld_off(drv, world):
    drv.set_power_mw(1.0)
    drv.on()
    drv.set_tec(False)
    assert not drv.is_on() and world.laser("green").on is False and not drv.tec_on()


def test_device_side_limit_refusal_is_a_device_fault(drv, sim_cld):
    sim_cld.limit_a = 0.030  # lowered on the front panel behind the driver's back
    with pytest.raises(DeviceFault, match="-222") as info:
        drv.set_current_ma(40.0)
    assert info.value.code == -222
    assert drv.current_ma() == 0.0  # setpoint unchanged


def test_clamp_mode_clamps_and_reports_the_trip(backend, world, cld_cfg):
    sim = backend.attach(SimCLD101x(serial="M00CLAMP", world=world, over_limit="clamp"))
    t = USBTMCTransport(vid=0x1313, pid=0x804F, serial="M00CLAMP", backend=backend)
    try:
        t.write("SOUR:CURR:LIM 0.05")
        t.write("SOUR:CURR 0.08")
        assert parse_number(t.query("SOUR:CURR?")) == pytest.approx(0.05)
        assert t.query("SOUR:CURR:LIM:TRIP?") == "1"
        assert t.query("SYST:ERR?") == '+0,"No error"'
    finally:
        t.close()
    assert sim.setpoint_a == pytest.approx(0.05)


def test_undefined_header_is_minus_113(drv):
    with pytest.raises(DeviceFault, match="-113") as info:
        drv.command("FOO:BAR 1")
    assert info.value.code == -113


@pytest.mark.parametrize("cmd", ["SOUR:CURR 0.02", "SOURCE:CURRENT 0.02", "SOUR1:CURR:LEV:IMM:AMPL 0.02",
                                 ":source1:current:level 20mA", "CURR 20000UA", "sour:curr:lev:imm 2.0E-2A"])
def test_short_long_and_optional_forms_are_accepted(raw, sim_cld, cmd):
    raw.write(cmd)
    assert raw.query("SYST:ERR?") == '+0,"No error"'
    assert sim_cld.setpoint_a == pytest.approx(0.02)


@pytest.mark.parametrize("cmd, code", [("SOURC:CURR 0.02", -113), ("SOUR:CURR", -109), ("SOUR:CURR abc", -104),
                                       ("SOUR:CURR NAN", -104), ("OUTP MAYBE", -224), ("*IDN? 1", -108),
                                       ("SOUR:CURR -0.01", -222), ("OUTP3 ON", -113)])
def test_bad_commands_queue_the_scpi_error(raw, cmd, code):
    raw.write(cmd)
    code_got, _ = parse_error_reply(raw.query("SYST:ERR?"))
    assert code_got == code
    assert raw.query("SYST:ERR?") == '+0,"No error"'


def test_several_queries_in_one_message(raw):
    assert raw.query("OUTP?;OUTP2?;*OPC?") == "0;1;1"


def test_unread_reply_is_discarded_with_minus_410(raw):
    raw.write("*IDN?")
    raw.write("OUTP?")  # a new message before the first reply was read
    assert raw.read() == "0"
    assert raw.query("SYST:ERR?") == '-410,"Query INTERRUPTED"'


def test_read_without_a_query_times_out_and_queues_minus_420(raw):
    from labrig.errors import DeviceTimeout

    with pytest.raises(DeviceTimeout):
        raw.read()
    assert raw.query("SYST:ERR?") == '-420,"Query UNTERMINATED"'


def test_error_queue_overflow_keeps_the_oldest_and_ends_with_minus_350(raw, sim_cld):
    for _ in range(sim_cld.error_queue_size + 5):
        raw.write("NOPE")
    codes = []
    while True:
        code, _ = parse_error_reply(raw.query("SYST:ERR?"))
        if code == 0:
            break
        codes.append(code)
    assert len(codes) == sim_cld.error_queue_size
    assert codes[:-1] == [-113] * (sim_cld.error_queue_size - 1) and codes[-1] == -350


def test_rst_switches_off_and_zeroes_the_setpoint(drv, sim_cld, world):
    drv.set_power_mw(2.0)
    drv.on()
    drv.command("*RST")
    assert not drv.is_on() and drv.current_ma() == 0.0 and world.laser("green").on is False


def test_temperature_queries(raw):
    assert parse_number(raw.query("SENS2:TEMP:DATA?")) == pytest.approx(25.0)
    raw.write("SOUR2:TEMP 22.5C")
    assert parse_number(raw.query("SOUR2:TEMP?")) == pytest.approx(22.5)


def test_from_config_validation(backend, sim_cld, cld_cfg):
    with pytest.raises(ConfigError, match="missing slope_mw_per_ma"):
        from_config("x", {k: v for k, v in cld_cfg.items() if k != "slope_mw_per_ma"})
    with pytest.raises(ConfigError, match="must be resolved"):
        from_config("x", {**cld_cfg, "backend": "sim"})
    with pytest.raises(ConfigError, match="slope_mw_per_ma"):
        from_config("x", {**cld_cfg, "slope_mw_per_ma": 0})
    with pytest.raises(ConfigError, match="vid"):
        from_config("x", {**cld_cfg, "vid": "0x1313"})
    assert backend.open_handles == 0  # a refused configuration leaves nothing open


def test_guarded_power_is_the_same_on_the_simulated_diode(drv, sim_cld):
    """Independent check of the L-I conversion: the simulator computes the emitted power from its own
    copy of the diode parameters (same slope and threshold here) and must agree with the driver."""
    for mw in (0.5, 1.0, 5.0, 9.9):
        drv.set_power_mw(mw)
        drv.on()
        assert sim_cld.emitted_mw == pytest.approx(mw, rel=1e-6, abs=2.5e-4)  # 1 uA wire resolution
        drv.off()


def test_refused_power_above_limit_sends_nothing(drv, sim_cld):
    n = len(sim_cld.received)
    with pytest.raises(LaserSafetyError):
        drv.set_power_mw(100.0)
    assert len(sim_cld.received) == n


# -- reply parsers fed arbitrary text: only ReplyError escapes ---------------------------------------------
@given(st.text(max_size=40))
@example("0\x1f")  # a separator str.strip() takes as space but float() does not (found by hypothesis)
@example("\u0663")  # a non-ASCII digit
@example("1\n")
def test_reply_parsers_on_arbitrary_text(text):
    for parse in (parse_error_reply, parse_number, parse_bool, parse_idn):
        try:
            value = parse(text)
        except ReplyError:
            continue
        if parse is parse_number:
            assert value == value and abs(value) != float("inf")


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(msg=st.binary(max_size=60))
def test_simulator_takes_arbitrary_messages_without_crashing(sim_cld, msg):
    before = sim_cld.output
    sim_cld._output.clear()
    sim_cld.handle_message(msg)
    assert len(sim_cld.errors) <= sim_cld.error_queue_size
    if b"OUTP" not in msg.upper() and b"RST" not in msg.upper() and b"OUTPUT" not in msg.upper():
        assert sim_cld.output == before
