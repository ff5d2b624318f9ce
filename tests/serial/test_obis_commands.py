"""The OBIS host command set: the simulator answers every command public OBIS clients send, as the manual's
command index gives it, over its real transport; the driver's read-backs parse strictly; and third-party
clients (``obis-laser-controller``, python-microscope), where installed, drive ``labrig sim serve obis``.
"""

from __future__ import annotations

import importlib.util
import itertools
import json
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
import serial
import serial_wire as wire
from _labrig_testing.serial_sims import OBIS_CLOSE, obis_open_script, served

from labrig.drivers import obis
from labrig.errors import ReplyError

HEX8 = rb"[0-9A-F]{8}"
W5 = rb"[0-9]+\.[0-9]{5}"
TEMP = rb"-?[0-9]+\.[0-9]C"
DATE = rb"[0-9]{8}"

#: (query in the short form, the value line it answers on a fresh default head: 637 nm, 100 mW, dark)
QUERIES = [
    ("*IDN?", rb"Coherent, Inc - OBIS 637nm LX 100mW Laser - OBIS-SIM-0001 - V1\.0\.5 - [0-9]{8}"),
    ("*TST?", rb"00000000"),
    ("SYST:STAT?", rb"0000100C"),  # laser power voltage | standby | ready
    ("SYST:FAUL?", rb"00000000"),
    ("SYST:ERR:COUN?", rb"0"),
    ("SYST:ERR:NEXT?", rb'0,"no error"'),
    ("SYST:INF:AMOD:TYP?", rb"1"),
    ("SYST:INF:MOD?", rb"OBIS 637nm LX 100mW"),
    ("SYST:INF:MDAT?", DATE),
    ("SYST:INF:CDAT?", DATE),
    ("SYST:INF:SNUM?", rb"OBIS-SIM-0001"),
    ("SYST:INF:PNUM?", rb"[0-9]+"),
    ("SYST:INF:FVER?", rb"V1\.0\.5"),
    ("SYST:INF:PVER?", rb"[0-9.]+"),
    ("SYST:INF:WAV?", rb"637"),
    ("SYST:INF:POW?", rb"0\.10000"),
    ("SYST:INF:TYP?", rb"DDL"),
    ("SYST:INF:USER? 0", rb""),
    ("SYST:INF:FCD?", rb""),
    ("SOUR:POW:NOM?", rb"0\.10000"),
    ("SOUR:POW:LIM:HIGH?", rb"0\.10000"),
    ("SOUR:POW:LIM:LOW?", rb"0\.00000"),
    ("SYST:CYCL?", rb"[0-9]+"),
    ("SYST:HOUR?", rb"[0-9]+\.[0-9]{2}"),
    ("SYST:DIOD:HOUR?", rb"[0-9]+\.[0-9]{2}"),
    ("SOUR:POW:LEV?", rb"0\.00000"),
    ("SOUR:POW:CURR?", rb"0\.00000"),
    ("SYST:LOCK?", rb"ON"),
    ("SYST:NOIS?", rb"0"),
    ("SOUR:CURR:LIM:LOW?", rb"0\.04000"),
    ("SOUR:CURR:LIM:HIGH?", W5),
    ("SOUR:TEMP:BAS?", rb"28\.4C"),
    ("SOUR:TEMP:DIOD?", rb"25\.0C"),
    ("SOUR:TEMP:DSET?", rb"25\.0C"),
    ("SOUR:TEMP:DIOD:DSET?", rb"25\.0C"),
    ("SOUR:TEMP:INT?", TEMP),
    ("SOUR:TEMP:PROT:BAS:LOW?", TEMP),
    ("SOUR:TEMP:PROT:BAS:HIGH?", TEMP),
    ("SOUR:TEMP:PROT:DIOD:LOW?", TEMP),
    ("SOUR:TEMP:PROT:DIOD:HIGH?", TEMP),
    ("SOUR:TEMP:PROT:INT:LOW?", TEMP),
    ("SOUR:TEMP:PROT:INT:HIGH?", TEMP),
    ("SOUR:AM:SOUR?", rb"CWP"),
    ("SOUR:POW:LEV:IMM:AMPL?", rb"0\.00000"),
    ("SOUR:AM:STAT?", rb"OFF"),
    ("SYST:COMM:HAND?", rb"ON"),
    ("SYST:COMM:PROM?", rb"OFF"),
    ("SYST:AUT?", rb"OFF"),
    ("SYST:CDRH?", rb"OFF"),
    ("SYST:IND:LAS?", rb"ON"),
    ("SYST:DIOD:WARM?", rb"ON"),
    ("SOUR:AM:BLANK?", rb"OFF"),
    ("SOUR:TEMP:APR?", rb"ON"),
]

#: short -> long node names, as the manual spells them (capitals = the short form)
LONG = {"SYST": "SYSTem", "STAT": "STATus", "FAUL": "FAULt", "ERR": "ERRor", "COUN": "COUNt", "NEXT": "NEXT",
        "INF": "INFormation", "AMOD": "AMODulation", "TYP": "TYPe", "MOD": "MODel", "MDAT": "MDATe",
        "CDAT": "CDATe", "SNUM": "SNUMber", "PNUM": "PNUMber", "FVER": "FVERsion", "PVER": "PVERsion",
        "WAV": "WAVelength", "POW": "POWer", "USER": "USER", "FCD": "FCDate", "SOUR": "SOURce",
        "NOM": "NOMinal", "LIM": "LIMit", "HIGH": "HIGH", "LOW": "LOW", "CYCL": "CYCLes", "HOUR": "HOURs",
        "DIOD": "DIODe", "LEV": "LEVel", "CURR": "CURRent", "LOCK": "LOCK", "NOIS": "NOISe",
        "TEMP": "TEMPerature", "BAS": "BASeplate", "DSET": "DSETpoint", "INT": "INTernal",
        "PROT": "PROTection", "AM": "AModulation", "IMM": "IMMediate", "AMPL": "AMPLitude",
        "COMM": "COMMunicate", "HAND": "HANDshaking", "PROM": "PROMpt", "AUT": "AUTostart", "CDRH": "CDRH",
        "IND": "INDicator", "LAS": "LASer", "WARM": "WARMup", "BLANK": "BLANKing", "APR": "APRobe",
        "*IDN": "*IDN", "*TST": "*TST"}

_names = itertools.count()


def sim_url(world, **keys) -> str:
    q = "&".join(f"{k}={v}" for k, v in {"world": world.name, "line": "red", **keys}.items())
    return f"sim://obis?{q}"


@contextmanager
def port(world, **keys) -> Iterator[serial.SerialBase]:
    ser = serial.serial_for_url(sim_url(world, **keys), timeout=0.05)
    try:
        yield ser
    finally:
        ser.close()


def ask(ser: serial.SerialBase, command: str | bytes, end: bytes = b"\r\n") -> list[bytes]:
    """Send one command; the reply lines (CR LF kept) up to OK or an error, or until the port goes quiet."""
    ser.write((command.encode() if isinstance(command, str) else command) + end)
    lines = []
    while True:
        line = ser.read_until(b"\r\n")
        if not line:
            return lines
        lines.append(line)
        if line == b"OK\r\n" or line.startswith(b"ERR"):
            return lines


def value(ser: serial.SerialBase, query: str) -> bytes:
    lines = ask(ser, query)
    assert len(lines) == 2 and lines[1] == b"OK\r\n", (query, lines)
    return lines[0][:-2]


def long_form(command: str) -> str:
    header, sep, arg = command.partition(" ")
    q = "?" if header.endswith("?") else ""
    nodes = header.rstrip("?").split(":")
    words = ["STATe" if n == "STAT" and prev == "AM" else LONG[n] for prev, n in zip(["", *nodes[:-1]], nodes, strict=True)]
    return ":".join(words) + q + sep + arg


# -- every query, its reply format, and the SCPI forms ----------------------------------------------------
def test_every_query_answers_its_value_then_ok(world):
    with port(world) as ser:
        for query, fmt in QUERIES:
            lines = ask(ser, query)
            assert len(lines) == 2 and lines[1] == b"OK\r\n", (query, lines)
            assert re.fullmatch(fmt + rb"\r\n", lines[0]), (query, lines[0])


def test_long_short_and_any_case_forms_answer_alike(world):
    with port(world) as ser:
        for query, _ in QUERIES:
            if query.startswith("SYST:ERR:NEXT"):
                continue  # pops the queue
            short = value(ser, query)
            long_ = long_form(query)
            for form in (long_, long_.upper(), long_.lower(), query.lower(), ":" + query):
                assert value(ser, form) == short, (query, form)
        # [:IMMediate] may be left out
        assert value(ser, "SOUR:POW:LEV:AMPL?") == value(ser, "source:power:level:immediate:amplitude?")


@pytest.mark.parametrize("terminator", [b"\r\n", b"\r", b"\n"])
def test_any_line_terminator_is_accepted(world, terminator):
    with port(world) as ser:
        assert ask(ser, "SYST:INF:WAV?", terminator) == [b"637\r\n", b"OK\r\n"]


@pytest.mark.parametrize("command", ["SOURC:AM:STAT?", "SYSTE:STAT?", "SOUR:AM:STA?", "SOUR:BOGUS?", "?IDN",
                                     "SYST:INF:MOD", "SYST:ERR:CLE?", "SOUR:POW:CURR 0.1", "SOUR:POW:LEVEL:IMM?",
                                     "SOUR:AM:STAT:ON", "SOUR2:BOGUS?"])
def test_unknown_commands_answer_err_100_only(world, command):
    with port(world) as ser:
        assert ask(ser, command) == [b"ERR-100\r\n"]
        assert ser.read(10) == b""  # no OK after an error
        assert value(ser, "SYST:ERR:COUN?") == b"1"
        assert value(ser, "SYST:ERR:NEXT?") == b'-100,"unrecognized command/query"'


@pytest.mark.parametrize(("command", "code"), [
    ("SOUR:AM:STAT", -109), ("SOUR:POW:LEV:IMM:AMPL", -109), ("SOUR:AM:INT", -109), ("SYST:INF:USER?", -109),
    ("SYST:INF:USER 1", -109), ("SOUR:AM:STAT MAYBE", -220), ("SOUR:AM:INT DIGITAL", -220),
    ("SOUR:AM:EXT CWP", -220), ("SOUR:AM:EXT DIGI", -220), ("SOUR:POW:LEV:IMM:AMPL 0.2", -220),
    ("SOUR:POW:LEV:IMM:AMPL -0.001", -220), ("SOUR:POW:LEV:IMM:AMPL nan", -220),
    ("SOUR:POW:LEV:IMM:AMPL abc", -220), ("SOUR:TEMP:BAS? K", -220), ("SYST:INF:USER? 4", -220),
    ("SYST:INF:USER 0," + "x" * 32, -220), ("SYST:INF:AMOD:TYP 3", -220), ("SOUR1:AM:STAT?", -241),
    ("SYST2:INF:WAV?", -241), ("SOUR::AM:STAT?", -102),
])
def test_bad_parameters_and_other_devices_answer_the_manuals_error(world, command, code):
    with port(world) as ser:
        assert ask(ser, command) == [f"ERR{code}\r\n".encode()]
        assert int(value(ser, "SYST:STAT?"), 16) & 0x40  # an error is queued
        assert value(ser, "SYST:ERR:NEXT?").startswith(f"{code},".encode())
        assert value(ser, "SYST:ERR:COUN?") == b"0"


def test_device_zero_is_this_head(world):
    with port(world) as ser:
        assert value(ser, "SOUR0:AM:STAT?") == b"OFF" and value(ser, "SYST0:INF:WAV?") == b"637"
        assert ask(ser, "SOUR0:AM:STAT OFF") == [b"OK\r\n"]


def test_error_queue_keeps_order_and_clears(world):
    with port(world) as ser:
        for command in ("SOUR:BOGUS?", "SOUR:AM:STAT MAYBE", "SOUR:AM:STAT"):
            ask(ser, command)
        assert value(ser, "SYST:ERR:COUN?") == b"3"
        assert value(ser, "SYST:ERR:NEXT?") == b'-100,"unrecognized command/query"'
        assert value(ser, "SYST:ERR:NEXT?") == b'-220,"invalid parameter"'
        assert ask(ser, "SYST:ERR:CLE") == [b"OK\r\n"]
        assert value(ser, "SYST:ERR:COUN?") == b"0" and not int(value(ser, "SYST:STAT?"), 16) & 0x40


# -- settings --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("setting", "query", "reply"), [
    ("SYST:AUT ON", "SYST:AUT?", b"ON"), ("SYST:CDRH ON", "SYST:CDRH?", b"ON"),
    ("SYST:IND:LAS OFF", "SYST:IND:LAS?", b"OFF"), ("SYST:DIOD:WARM OFF", "SYST:DIOD:WARM?", b"OFF"),
    ("SOUR:AM:BLANK ON", "SOUR:AM:BLANK?", b"ON"), ("SOUR:AM:BLAN ON", "SOURCE:AMODULATION:BLANKING?", b"ON"), ("SOUR:TEMP:APR OFF", "SOUR:TEMP:APR?", b"OFF"),
    ("SOUR:TEMP:APR 0", "SOUR:TEMP:APR?", b"OFF"), ("syst:aut on", "SYST:AUT?", b"ON"),
    ("SOUR:AM:INT CWC", "SOUR:AM:SOUR?", b"CWC"), ("SOUR:AM:INT cwp", "SOUR:AM:SOUR?", b"CWP"),
    ("SOUR:AM:EXT DIGital", "SOUR:AM:SOUR?", b"DIGITAL"), ("SOUR:AM:EXT dig", "SOUR:AM:SOUR?", b"DIGITAL"),
    ("SOUR:AM:EXT ANALog", "SOUR:AM:SOUR?", b"ANALOG"), ("SOUR:AM:EXT ANA", "SOUR:AM:SOUR?", b"ANALOG"), ("SOUR:AM:EXT MIX", "SOUR:AM:SOUR?", b"MIXED"),
    ("SOUR:AM:EXT DIGSO", "SOUR:AM:SOUR?", b"DIGSO"), ("SOUR:AM:EXT mixso", "SOUR:AM:SOUR?", b"MIXSO"),
    ("SOUR:POW:LEV:IMM:AMPL 0.025", "SOUR:POW:LEV:IMM:AMPL?", b"0.02500"),
    ("SOUR:POW:LEV:AMPL 2.5e-2", "SOUR:POW:LEV:IMM:AMPL?", b"0.02500"),
    ("SYST:INF:USER 2,hello bench", "SYST:INF:USER? 2", b"hello bench"),
    ("SYST:INF:FCD 20250101", "SYST:INF:FCD?", b"20250101"), ("SYST:INF:AMOD:TYP 2", "SYST:INF:AMOD:TYP?", b"2"),
])
def test_settings_are_acknowledged_and_read_back(world, setting, query, reply):
    with port(world) as ser:
        assert ask(ser, setting) == [b"OK\r\n"]
        assert value(ser, query) == reply


def test_external_modes_set_the_status_bit(world):
    with port(world) as ser:
        assert not int(value(ser, "SYST:STAT?"), 16) & 0x400
        ask(ser, "SOUR:AM:EXT DIG")
        assert int(value(ser, "SYST:STAT?"), 16) & 0x400
        ask(ser, "SOUR:AM:INT CWP")
        assert not int(value(ser, "SYST:STAT?"), 16) & 0x400


def test_without_handshaking_settings_are_silent_and_queries_answer_the_value_only(world):
    with port(world) as ser:
        assert ask(ser, "SYST:COMM:HAND OFF") == []
        assert ask(ser, "SOUR:AM:STAT?") == [b"OFF\r\n"]
        assert ask(ser, "SOUR:POW:LEV:IMM:AMPL 0.01") == []
        assert ask(ser, "SOUR:BOGUS?") == [b"ERR-100\r\n"]
        assert ask(ser, "SYST:COMM:HAND ON") == [b"OK\r\n"]
        assert value(ser, "SOUR:POW:LEV:IMM:AMPL?") == b"0.01000"


def test_prompt_follows_each_response_when_on(world):
    with port(world) as ser:
        ser.write(b"SYST:COMM:PROM ON\r\n")
        assert ser.read(100) == b"OK\r\n> "
        ser.write(b"SYST:INF:WAV?\r\n")
        assert ser.read(100) == b"637\r\nOK\r\n> "
        ser.write(b"SYST:COMM:PROM OFF\r\n")
        assert ser.read(100) == b"OK\r\n"


def test_warm_boot_clears_faults_and_errors_and_keeps_the_settings(world):
    with port(world) as ser:
        model = ser.sim_host.model
        ask(ser, "SOUR:POW:LEV:IMM:AMPL 0.03")
        ask(ser, "SOUR:AM:EXT MIX")
        ask(ser, "SOUR:AM:STAT ON")
        ask(ser, "SOUR:BOGUS?")
        model.fault_word = 0x21
        assert value(ser, "SYST:FAUL?") == b"00000021" and value(ser, "*TST?") == b"00000021"
        assert int(value(ser, "SYST:STAT?"), 16) & 0x1
        assert ask(ser, "*RST") == [b"OK\r\n"]
        assert value(ser, "SYST:FAUL?") == b"00000000" and value(ser, "SYST:ERR:COUN?") == b"0"
        assert value(ser, "SOUR:AM:STAT?") == b"OFF" and not world.laser("red").on
        assert value(ser, "SOUR:POW:LEV:IMM:AMPL?") == b"0.03000" and value(ser, "SOUR:AM:SOUR?") == b"MIXED"


# -- the physics behind the read-backs -------------------------------------------------------------------
def test_diode_current_is_threshold_plus_power_over_slope_and_zero_when_dark(world):
    with port(world, threshold_ma=35, slope_w_per_a=1.25) as ser:
        assert value(ser, "SOUR:CURR:LIM:LOW?") == b"0.03500"
        assert value(ser, "SOUR:CURR:LIM:HIGH?") == b"0.12300"  # threshold + 1.1 x 100 mW / slope
        ask(ser, "SOUR:POW:LEV:IMM:AMPL 0.02")
        assert value(ser, "SOUR:POW:CURR?") == b"0.00000"  # set but dark
        ask(ser, "SOUR:AM:STAT ON")
        assert value(ser, "SOUR:POW:CURR?") == b"0.05100" and value(ser, "SOUR:POW:LEV?") == b"0.02000"
        assert value(ser, "SYST:NOIS?") == b"2"
        status = int(value(ser, "SYST:STAT?"), 16)
        assert status & 0x2 and not status & 0x8  # emission, not standby
        ser.sim_host.model.set_interlock(False)
        assert value(ser, "SOUR:POW:CURR?") == b"0.00000" and value(ser, "SOUR:AM:STAT?") == b"OFF"
        assert value(ser, "SYST:LOCK?") == b"OFF" and not int(value(ser, "SYST:STAT?"), 16) & 0x1000
        assert ask(ser, "SOUR:AM:STAT ON") == [b"ERR-221\r\n"]


def test_cdrh_delay_holds_current_and_power_at_zero_for_five_seconds(world):
    with port(world, cdrh="on") as ser:
        ask(ser, "SOUR:POW:LEV:IMM:AMPL 0.05")
        ask(ser, "SOUR:AM:STAT ON")
        assert value(ser, "SOUR:AM:STAT?") == b"ON" and value(ser, "SOUR:POW:CURR?") == b"0.00000"
        status = int(value(ser, "SYST:STAT?"), 16)
        assert status & 0x10 and not status & 0x2
        world.clock.advance(5.0)
        assert value(ser, "SOUR:POW:CURR?") == b"0.10250" and value(ser, "SOUR:POW:LEV?") == b"0.05000"
        assert not int(value(ser, "SYST:STAT?"), 16) & 0x10


def test_temperatures_units_and_sleep_mode(world):
    with port(world) as ser:
        assert value(ser, "SOUR:TEMP:BAS? F") == b"83.1F" and value(ser, "SOUR:TEMP:BAS? c") == b"28.4C"
        ask(ser, "SOUR:POW:LEV:IMM:AMPL 0.1")
        ask(ser, "SOUR:AM:STAT ON")
        assert value(ser, "SOUR:TEMP:BAS?") == b"30.9C"  # warmed by full power
        assert value(ser, "SOUR:TEMP:DIOD?") == b"25.0C"  # held by the TEC
        ask(ser, "SOUR:TEMP:APR OFF")  # sleep: TEC off
        assert value(ser, "SOUR:TEMP:DIOD?") == b"30.9C"


def test_hours_count_simulated_time_and_diode_hours_only_while_emitting(world):
    with port(world) as ser:
        hours, diode = float(value(ser, "SYST:HOUR?")), float(value(ser, "SYST:DIOD:HOUR?"))
        world.clock.advance(3600.0)
        assert float(value(ser, "SYST:HOUR?")) == pytest.approx(hours + 1.0)
        assert float(value(ser, "SYST:DIOD:HOUR?")) == pytest.approx(diode)
        ask(ser, "SOUR:AM:STAT ON")
        world.clock.advance(1800.0)
        ask(ser, "SOUR:AM:STAT OFF")
        world.clock.advance(3600.0)
        assert float(value(ser, "SYST:DIOD:HOUR?")) == pytest.approx(diode + 0.5)
        assert float(value(ser, "SYST:HOUR?")) == pytest.approx(hours + 2.5)


# -- the driver's read-backs -----------------------------------------------------------------------------
def open_sim(world, **keys):
    return obis.from_config("laser_red", {"port": sim_url(world, **keys), "line": "red", "timeout_s": 0.1})


def test_driver_read_backs_against_the_simulator(world):
    with open_sim(world) as las:
        assert las.diode_current_a() == 0.0
        assert las.current_limits_a() == pytest.approx((0.04, 0.1775))
        assert las.nominal_power_mw() == pytest.approx(100.0)
        assert las.operating_mode() == "CWP"  # the driver selects constant power when it opens
        assert (las.baseplate_temperature_c(), las.diode_temperature_c()) == pytest.approx((28.4, 25.0))
        assert las.internal_temperature_c() == pytest.approx(34.4)
        hours, diode = las.operating_hours(), las.diode_hours()
        las.set_power_mw(25.0)
        las.on()
        assert las.diode_current_a() == pytest.approx(0.04 + 0.025 / 0.8, abs=1e-5)
        world.clock.advance(360.0)
        assert las.diode_hours() == pytest.approx(diode + 0.1, abs=0.006)
        assert las.operating_hours() == pytest.approx(hours + 0.1, abs=0.006)
        las.off()
        assert las.diode_current_a() == 0.0


OPEN = obis_open_script(idn=b"Coherent, Inc - OBIS 637nm LX 100mW Laser - 12345 - V1.0.5 - 20240110",
                        firmware=b"V1.0.5")
CLOSE = OBIS_CLOSE


@pytest.mark.parametrize(("method", "command", "reply", "expected"), [
    ("diode_current_a", b"SOUR:POW:CURR?", b"0.06100", 0.061),
    ("baseplate_temperature_c", b"SOUR:TEMP:BAS?", b"28.4C", 28.4),
    ("baseplate_temperature_c", b"SOUR:TEMP:BAS?", b"83.12F", 28.4),
    ("diode_temperature_c", b"SOUR:TEMP:DIOD?", b"25.0", 25.0),
    ("internal_temperature_c", b"SOUR:TEMP:INT?", b"-3.5c", -3.5),
    ("diode_hours", b"SYST:DIOD:HOUR?", b"1234.50", 1234.5),
    ("operating_hours", b"SYST:HOUR?", b"17", 17.0),
    ("nominal_power_mw", b"SOUR:POW:NOM?", b"0.05000", 50.0),
    ("operating_mode", b"SOUR:AM:SOUR?", b"MIXED", "MIXED"),
])
def test_driver_read_backs_parse_the_manuals_formats(method, command, reply, expected):
    with wire.expected_protocol(OPEN + [(command + b"\r\n", reply + b"\r\nOK\r\n")] + CLOSE) as t:
        las = obis.ObisLaser(t, name="laser_red", line="red", retries=0)
        got = getattr(las, method)()
        assert got == (pytest.approx(expected) if isinstance(expected, float) else expected)
        las.close()


@pytest.mark.parametrize(("method", "command", "reply"), [
    ("diode_current_a", b"SOUR:POW:CURR?", b"-0.00100"), ("diode_current_a", b"SOUR:POW:CURR?", b"0.06x00"),
    ("diode_current_a", b"SOUR:POW:CURR?", b"nan"), ("baseplate_temperature_c", b"SOUR:TEMP:BAS?", b"28.4K"),
    ("baseplate_temperature_c", b"SOUR:TEMP:BAS?", b"C"), ("diode_temperature_c", b"SOUR:TEMP:DIOD?", b"25.0CC"),
    ("operating_mode", b"SOUR:AM:SOUR?", b"TURBO"), ("diode_hours", b"SYST:DIOD:HOUR?", b"12h"),
])
def test_driver_read_backs_reject_garbled_replies(method, command, reply):
    with wire.expected_protocol(OPEN + [(command + b"\r\n", reply + b"\r\nOK\r\n")] + CLOSE) as t:
        las = obis.ObisLaser(t, name="laser_red", line="red", retries=0)
        with pytest.raises(ReplyError):
            getattr(las, method)()
        las.close()


def test_driver_reports_an_unknown_command_as_the_manuals_error():
    with wire.expected_protocol(OPEN + [(b"SOUR:POW:CURR?\r\n", b"ERR-100\r\n")] + CLOSE) as t:
        las = obis.ObisLaser(t, name="laser_red", line="red", retries=0)
        with pytest.raises(obis.ObisError) as info:
            las.diode_current_a()
        assert info.value.code == 100 and info.value.meaning == "unrecognized command/query"
        las.close()


# -- third-party clients over labrig sim serve obis --------------------------------------------------------
#: obis-laser-controller (PyPI): pyvisa + easy_scpi, handshake OK after every message; reports JSON.
OLC_CLIENT = """
import json, sys
from obis_laser_controller import ObisLaserController
las = ObisLaserController(None, timeout=5)
las.port_match = False  # a pty is not in pyvisa's resource list
las.port = sys.argv[1]
las.connect()
out = {"idn": las.id, "nominal": las.nominal_power, "max": las.max_power, "min": las.min_power,
       "wavelength": las.wavelength, "rating": las.power_rating, "power_dark": las.power,
       "current_dark": las.current, "enabled_dark": las.enabled}
las.set_power(0.01)
las.on()
out.update(enabled=las.enabled, power=las.power, current=las.current)
las.disconnect()  # switches the laser off
print(json.dumps(out))
"""

#: python-microscope's ObisLaser: reads value + OK, *TST?, SYST:CDRH?, SOUR:TEMP:APR?, SYST:AUT?, ...
MICROSCOPE_CLIENT = """
import json, sys
from microscope.lights.obis import ObisLaser
las = ObisLaser(sys.argv[1], timeout=2.0)
las.enable()
las.power = 0.25
out = {"on": las.get_is_on(), "power": las.power, "status": las.get_status()}
las.disable()
out["off"] = not las.get_is_on()
las.shutdown()
print(json.dumps(out))
"""


def _installed(*modules: str) -> bool:
    return all(importlib.util.find_spec(m) is not None for m in modules)


def run_client(script: str, path: str) -> dict:
    done = subprocess.run([sys.executable, "-c", script, path], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


needs_pty = pytest.mark.skipif(not hasattr(os, "openpty"), reason="pty needs POSIX")


@needs_pty
@pytest.mark.skipif(not _installed("obis_laser_controller", "pyvisa_py"),
                    reason="obis-laser-controller (with pyvisa-py) is not installed")
def test_obis_laser_controller_reads_current_and_power_from_the_served_simulator():
    with served("obis", "--wavelength", "488", "--max-mw", "50") as (path, _proc):
        out = run_client(OLC_CLIENT, path)
    assert out["idn"].startswith("Coherent, Inc - OBIS 488nm LX 50mW Laser - ")
    assert (out["nominal"], out["max"], out["min"], out["rating"]) == (0.05, 0.05, 0.0, 0.05)
    assert out["wavelength"] == 488.0 and out["power_dark"] == 0.0 and out["enabled_dark"] is False
    assert out["current_dark"] == "0.00000"  # the package returns the reply text
    assert out["enabled"] is True and out["power"] == 0.01
    assert out["current"] == "0.05250"  # 40 mA threshold + 10 mW / 0.8 W/A


@needs_pty
@pytest.mark.skipif(not _installed("microscope"), reason="python-microscope is not installed")
def test_python_microscope_drives_the_served_simulator():
    with served("obis", "--max-mw", "100") as (path, _proc):
        out = run_client(MICROSCOPE_CLIENT, path)
    assert out["on"] is True and out["off"] is True and out["power"] == pytest.approx(0.25)
    assert "Measured power: 0.02500" in out["status"] and "Fault code? 00000000" in out["status"]
