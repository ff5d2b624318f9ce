"""USBTMC framing: every header field, padding, bTag cycling, and the bulk-IN header checks."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from labrig.drivers._usbtmc import (
    BulkInHeader,
    next_btag,
    pack_dev_dep_msg_out,
    pack_request_dev_dep_msg_in,
    parse_bulk_in_header,
)
from labrig.errors import ConfigError, ReplyError


def test_idn_frame_matches_the_worked_example_in_devices_md():
    # docs/devices.md §2.2, worked by hand from the USBTMC tables: *IDN?\n with bTag 1, 20 bytes
    want = bytes.fromhex("01 01 FE 00 06 00 00 00 01 00 00 00 2A 49 44 4E 3F 0A 00 00")
    assert pack_dev_dep_msg_out(1, b"*IDN?\n") == want


def test_request_frame_matches_the_worked_example_in_devices_md():
    want = bytes.fromhex("02 02 FD 00 00 04 00 00 00 00 00 00")
    assert pack_request_dev_dep_msg_in(2, 1024) == want


@pytest.mark.parametrize("n", range(0, 9))
def test_dev_dep_msg_out_fields_and_padding(n):
    msg = bytes(range(65, 65 + n))
    frame = pack_dev_dep_msg_out(7, msg, eom=True)
    assert len(frame) % 4 == 0
    assert len(frame) == 12 + n + (-n) % 4
    assert frame[0] == 1  # MsgID DEV_DEP_MSG_OUT
    assert frame[1] == 7 and frame[2] == 0xF8  # bTag and its inverse
    assert frame[3] == 0  # reserved
    assert struct.unpack_from("<I", frame, 4)[0] == n  # TransferSize excludes header and padding
    assert frame[8] == 0x01  # EOM
    assert frame[9:12] == b"\x00\x00\x00"
    assert frame[12:12 + n] == msg
    assert frame[12 + n:] == b"\x00" * ((-n) % 4)


def test_eom_bit_clear_when_more_transfers_follow():
    assert pack_dev_dep_msg_out(3, b"AB", eom=False)[8] == 0x00


def test_transfer_size_is_little_endian_for_large_messages():
    frame = pack_dev_dep_msg_out(1, b"x" * 0x1234)
    assert frame[4:8] == bytes([0x34, 0x12, 0x00, 0x00])


def test_request_with_term_char_sets_bit_1_and_byte_9():
    frame = pack_request_dev_dep_msg_in(9, 64, term_char=0x0A)
    assert frame[8] == 0x02 and frame[9] == 0x0A
    assert frame[4:8] == bytes([64, 0, 0, 0])


def test_btag_cycles_1_to_255_and_never_0():
    seen, tag = [], 0
    for _ in range(600):
        tag = next_btag(tag)
        seen.append(tag)
    assert 0 not in seen
    assert seen[:3] == [1, 2, 3]
    assert seen[254] == 255 and seen[255] == 1  # wrap-around after 255
    assert sorted(set(seen)) == list(range(1, 256))


@pytest.mark.parametrize("bad", [0, 256, -1])
def test_pack_refuses_btag_outside_1_255(bad):
    with pytest.raises(ConfigError, match="bTag"):
        pack_dev_dep_msg_out(bad, b"x")


def _in_header(tag, size, eom=True, msg_id=2, inv=None, reserved=0):
    inv = (~tag & 0xFF) if inv is None else inv
    return struct.pack("<BBBBIBBBB", msg_id, tag, inv, reserved, size, 1 if eom else 0, 0, 0, 0)


def test_parse_header_accepts_a_good_reply():
    h = parse_bulk_in_header(_in_header(5, 3, eom=False) + b"abc\x00", expected_btag=5, max_size=1024)
    assert h == BulkInHeader(msg_id=2, btag=5, transfer_size=3, eom=False)


@pytest.mark.parametrize("raw, what", [
    (b"\x02\x05\xfa", "shorter than"),
    (_in_header(5, 1, msg_id=1), "MsgID"),
    (_in_header(5, 1, inv=0x00), "corrupt"),
    (_in_header(5, 1, reserved=1), "corrupt"),
    (_in_header(4, 1), "stale reply"),
    (_in_header(5, 2000), "more than"),
])
def test_parse_header_rejects(raw, what):
    with pytest.raises(ReplyError, match=what) as info:
        parse_bulk_in_header(raw, expected_btag=5, max_size=1024)
    assert info.value.reply  # the raw bytes travel with the error


@given(st.binary(max_size=40), st.integers(1, 255), st.integers(1, 4096))
def test_parse_header_on_arbitrary_bytes_only_raises_reply_error(raw, tag, max_size):
    try:
        h = parse_bulk_in_header(raw, expected_btag=tag, max_size=max_size)
    except ReplyError:
        return
    assert h.btag == tag and h.transfer_size <= max_size and h.msg_id == 2
    assert raw[2] == (~tag & 0xFF)


@given(st.binary(max_size=300), st.integers(1, 255), st.booleans())
def test_out_frame_round_trip(msg, tag, eom):
    frame = pack_dev_dep_msg_out(tag, msg, eom=eom)
    msg_id, t, inv, _, size, attrs = struct.unpack_from("<BBBBIB", frame)
    assert (msg_id, t, inv, size, bool(attrs & 1)) == (1, tag, 255 - tag, len(msg), eom)
    assert frame[12:12 + size] == msg and len(frame) % 4 == 0 and len(frame) - 12 - size < 4
