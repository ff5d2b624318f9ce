"""Property-based tests: reply parsers fed arbitrary bytes, degree/pulse round trips, fault-plan counting."""

from __future__ import annotations

import math
import types

import pytest
import serial_wire as wire
from hypothesis import given, settings
from hypothesis import strategies as st

from labrig.drivers import elliptec, obis
from labrig.drivers._serial import SerialTransport
from labrig.errors import LabrigError, ReplyError
from labrig.sim import faults
from labrig.sim._serial_host import SerialHost
from labrig.sim.clock import SimClock
from labrig.sim.elliptec import ElliptecBusModel, ElliptecUnit
from labrig.sim.obis import ObisModel

FAST = settings(max_examples=200, deadline=None)
hexchars = st.text(alphabet="0123456789ABCDEF", min_size=0, max_size=40)
frames = st.one_of(st.binary(max_size=60),
                   st.builds(lambda a, c, d: (a + c + d).encode(), st.sampled_from(list("0123456789ABCDEFG")),
                             st.sampled_from(["IN", "GS", "PO", "GV", "BS", "BO", "HO", "I1", "zz", "P"]),
                             hexchars))


@FAST
@given(frames)
def test_elliptec_frame_parser_raises_only_reply_errors(raw):
    try:
        f = elliptec.parse_frame(raw)
    except ReplyError:
        return
    assert f.address in "0123456789ABCDEF" and len(f.command) == 2
    if f.command in elliptec.REPLY_DATA_LENGTH:
        assert len(f.data) == elliptec.REPLY_DATA_LENGTH[f.command]


@FAST
@given(st.one_of(hexchars, st.text(max_size=40)))
def test_elliptec_info_parser_raises_only_reply_errors(data):
    try:
        info = elliptec.parse_info(data)
    except ReplyError:
        return
    assert info.pulses > 0 and info.travel > 0 and math.isfinite(info.pulses_per_deg)


@FAST
@given(st.binary(max_size=80))
def test_elliptec_driver_fed_arbitrary_reply_bytes_raises_only_labrig_errors(reply):
    ser = wire.ScriptedSerial([(b"0in", b"0IN0E1140051720231701016800023000\r\n"), (b"0gp", reply)],
                              strict=False)
    t = SerialTransport.from_serial(ser, url="script://", device="dut", timeout_s=0.01)
    try:
        # the valid handshake gets a timeout no load can miss; the fuzzed reply then gets 10 ms (a reply cut
        # short must time out quickly, and a timeout is a labrig error like any other)
        bus = elliptec.ElliptecBus(t, retries=0, timeout_s=5.0, move_timeout_s=0.01)
        r = elliptec.ElliptecRotator(bus, 0)
        bus.timeout_s = 0.01
        try:
            deg = r.position()
        except LabrigError:
            return
        assert 0.0 <= deg < 360.0
    finally:
        t.close()


@FAST
@given(st.binary(max_size=60))
def test_obis_line_parsers_raise_only_reply_errors(raw):
    try:
        line = obis.decode_line(raw)
    except ReplyError:
        return
    code = obis.error_code(line)
    assert code is None or isinstance(code, int)
    for parse in (obis.parse_float, obis.parse_onoff, obis.parse_hex_word):
        try:
            v = parse(line, "q")
        except ReplyError:
            continue
        assert not isinstance(v, float) or math.isfinite(v)


@FAST
@given(st.integers(min_value=-(2**31), max_value=2**31 - 1))
def test_s32_hex_round_trip(v):
    h = elliptec.encode_s32(v)
    assert len(h) == 8 and elliptec.decode_s32(h) == v


@FAST
@given(st.integers(min_value=-(2**31) + 1, max_value=2**31 - 1), st.sampled_from([143360, 262144, 65536, 1000]))
def test_pulses_to_degrees_and_back_is_exact(p, per_turn):
    ppd = per_turn / 360
    assert elliptec.deg_to_pulses(elliptec.pulses_to_deg(p, ppd), ppd) == p


@FAST
@given(st.floats(min_value=-1e4, max_value=1e4, allow_nan=False), st.sampled_from([143360, 262144]))
def test_degrees_to_pulses_is_within_half_a_pulse(deg, per_turn):
    ppd = per_turn / 360
    back = elliptec.pulses_to_deg(elliptec.deg_to_pulses(deg, ppd), ppd)
    assert abs(back - deg) <= 0.5 / ppd + 1e-9 * max(1.0, abs(deg))


def test_rounding_is_half_to_even():
    ppd = 2.0  # 0.25 deg = 0.5 pulse -> 0; 0.75 deg = 1.5 pulses -> 2; 1.25 deg = 2.5 pulses -> 2
    assert [elliptec.deg_to_pulses(d, ppd) for d in (0.25, 0.75, 1.25, -0.25)] == [0, 2, 2, 0]
    with pytest.raises(LabrigError):
        elliptec.deg_to_pulses(float("nan"), ppd)


@FAST
@given(st.binary(max_size=200))
def test_elliptec_simulator_survives_any_bytes(data):
    model = ElliptecBusModel([ElliptecUnit("0", "ELL14", "11400517", 143360, "analyzer")],
                             clock=SimClock(instant=True))
    host = SerialHost(model)
    host.write(data)
    out = host.read(10_000, 0)
    assert out == b"" or out.endswith(b"\r\n")


@FAST
@given(st.binary(max_size=200))
def test_obis_simulator_survives_any_bytes(data):
    host = SerialHost(ObisModel(clock=SimClock(instant=True), world=None))
    host.write(data + b"\r\n")
    out = host.read(10_000, 0)
    assert out == b"" or out.endswith(b"\r\n")


@FAST
@given(st.integers(0, 5), st.integers(-1, 5), st.integers(0, 12))
def test_fault_rule_fires_after_skipping_and_count_times(after, count, n):
    plan = faults.FaultPlan([faults.FaultRule("garble", match="0gp", after=after, count=count)])
    fired = [plan.check("garble", "0gp") is not None for _ in range(n)]
    expect = max(n - after, 0) if count == -1 else min(max(n - after, 0), count)
    assert sum(fired) == expect and not any(fired[:after])
    assert plan.check("garble", "0ma") is None and plan.check("busy", "0gp") is None


def test_fault_plan_is_seeded_and_fresh_copies_replay():
    rule = faults.FaultRule("no_reply", match="re:^0(gp|ma)", count=-1, probability=0.3)
    a, b, c = faults.FaultPlan([rule], seed=7), faults.FaultPlan([rule], seed=7), faults.FaultPlan([rule], seed=8)
    cmds = ["0gp", "0ma00000000", "0in"] * 30
    seq = [[p.check("no_reply", x) is not None for x in cmds] for p in (a, b, c)]
    assert seq[0] == seq[1] and seq[0] != seq[2] and 0 < sum(seq[0]) < 60
    again = a.fresh()
    assert [again.check("no_reply", x) is not None for x in cmds] == seq[0]


def test_drop_frame_is_available_to_camera_simulators():
    plan = faults.FaultPlan([faults.FaultRule("drop_frame", match="capture", after=1, count=2)])
    assert [plan.check("drop_frame", "capture") is not None for _ in range(4)] == [False, True, True, False]
    assert plan.hits("drop_frame") == 2


def test_bad_rules_and_names_are_config_errors():
    from labrig.errors import ConfigError

    for bad in (dict(kind="explode"), dict(kind="garble", count=-2), dict(kind="garble", probability=1.5),
                dict(kind="garble", match="re:("), dict(kind="late_reply", delay_s=float("nan"))):
        with pytest.raises(ConfigError):
            faults.FaultRule(**bad)
    with pytest.raises(ConfigError, match="register_plan"):
        faults.get_plan("no-such-plan")
    with pytest.raises(ConfigError):
        faults.register_plan("bad name!", faults.FaultPlan())
    with pytest.raises(ConfigError):
        faults.FaultPlan([types.SimpleNamespace(kind="garble")])
