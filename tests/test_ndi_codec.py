"""NDI codec: CRC, command encoding, reply framing and TX/BX parsing against the spec's vectors."""

from __future__ import annotations

import contextlib
import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs

from devices.ndi import state as st
from devices.ndi.commands import Command, parse_command_line
from devices.ndi.connection import NEED_DATA, ConnState, NdiConnection
from devices.ndi.crc import crc16
from devices.ndi.errors import NdiDeviceError, NdiLocalError, NdiProtocolError, NdiRemoteError
from devices.ndi.events import (
    DeviceErrorReply,
    HandleList,
    HandleReply,
    Okay,
    PortStatus,
    Reset,
    SystemStatus,
    TextReply,
    TrackingReply,
    WarningReply,
)
from devices.ndi.tracking import DeviceSample, format_bx_body, format_tx, parse_bx, parse_tx

# -- spec §1.3 CRC vectors ----------------------------------------------------------------------
CRC_VECTORS = [
    (b"123456789", 0xBB3D),
    (b"INIT:", 0xE3A5),
    (b"OKAY", 0xA896),
    (b"RESET", 0xBE6F),
    (b"WARNING", 0x7423),
    (b"VER:0", 0x65EE),
    (b"GETINFO:Features.Firmware.Version", 0x0492),
    (b"APIREV:", 0x443E),
    (b"G.001.005", 0x6001),
    (b"D.001.004", 0x50D4),
    (b"TSTART:", 0x5423),
    (b"TSTOP:", 0x2C14),
    (b"PHSR:01", 0xE03E),
    (b"PHRQ:*********1****", 0xA4C1),
    (b"COMM:50000", 0x0048),
    (b"TX:0801", 0xC19B),
    (b"BX:0801", 0x00EC),
    (b"BEEP:1", 0x8404),
    (b"ERROR01", 0x6BC2),
    (b"ERROR04", 0x6802),
    (b"ERROR0C", 0x4E42),
]


@pytest.mark.parametrize(("data", "crc"), CRC_VECTORS)
def test_crc16_matches_spec_vectors(data: bytes, crc: int) -> None:
    assert crc16(data) == crc


@pytest.mark.parametrize(
    ("cmd", "wire"),
    [
        (Command("INIT"), b"INIT:E3A5\r"),
        (Command("TX", "0801"), b"TX:0801C19B\r"),
        (Command("BX", "0801"), b"BX:080100EC\r"),
        (Command("APIREV"), b"APIREV:443E\r"),
        (Command("PHSR", "01"), b"PHSR:01E03E\r"),
        (Command("COMM", "50000"), b"COMM:500000048\r"),
        (Command("PHRQ", "*********1****"), b"PHRQ:*********1****A4C1\r"),
        (Command("TSTART"), b"TSTART:5423\r"),
        (Command("TSTOP"), b"TSTOP:2C14\r"),
    ],
)
def test_command_encoding_matches_spec_bytes(cmd: Command, wire: bytes) -> None:
    assert cmd.encode() == wire


@pytest.mark.parametrize("bad", [Command("tx", "0801"), Command("TX", "08\r1"), Command("TX", "é")])
def test_unencodable_commands_are_local_errors(bad: Command) -> None:
    with pytest.raises(NdiLocalError):
        bad.encode()


def test_device_side_command_parsing_both_forms() -> None:
    assert parse_command_line(b"INIT:E3A5") == parse_command_line(b"INIT:e3a5")
    pc = parse_command_line(b"INIT:E3A5")
    assert pc is not None and pc.name == "INIT" and pc.crc_ok is True
    bad = parse_command_line(b"INIT:E3A6")
    assert bad is not None and bad.crc_ok is False
    sp = parse_command_line(b"PHSR 01")
    assert sp is not None and (sp.name, sp.params, sp.crc_ok) == ("PHSR", "01", None)
    assert parse_command_line(b"") is None


# -- spec §4.7 worked TX example ----------------------------------------------------------------
TX_PAYLOAD = (
    b"020A+07071+00000-07071+00000+012345-000678-150025+00250000000310001A2B3\n"
    b"0BMISSING000000310001A2B3\n0000"
)
TX_WIRE = TX_PAYLOAD + b"C22E\r"


def _check_worked_example(r: TrackingReply) -> None:
    assert len(r.tools) == 2
    a, b = r.tools
    assert a.handle == 0x0A and a.state == "valid"
    n = math.sqrt(2 * 0.7071**2)
    assert a.quaternion_xyzw == pytest.approx((0.0, -0.7071 / n, 0.0, 0.7071 / n), abs=1e-9)
    assert a.position_m == pytest.approx((0.12345, -0.00678, -1.50025), abs=1e-9)
    assert a.error_m == pytest.approx(0.025e-3, abs=1e-6)
    assert a.port_status.raw == 0x31 and a.frame_number == 0x1A2B3
    assert b.handle == 0x0B and b.state == "missing" and b.matrix() is None
    assert b.port_status.raw == 0x31 and b.frame_number == 0x1A2B3
    assert r.system_status.raw == 0
    T = a.matrix()
    assert T is not None
    # q = (w=0.7071, y=-0.7071): a rotation of -90 degrees about y maps x to +z
    assert T[:3, 0] == pytest.approx((0.0, 0.0, 1.0), abs=1e-4)


def test_tx_worked_example_payload_is_102_bytes_with_spec_crc() -> None:
    assert len(TX_PAYLOAD) == 102
    assert crc16(TX_PAYLOAD) == 0xC22E


def test_tx_worked_example_parses() -> None:
    _check_worked_example(parse_tx(TX_PAYLOAD, 0x0801))


def test_tx_worked_example_through_the_connection() -> None:
    c = NdiConnection()
    c.mode = st.Mode.TRACKING
    assert c.send(Command("TX", "0801"), 0.0) == b"TX:0801C19B\r"
    c.receive_data(TX_WIRE)
    ev = c.next_event()
    assert isinstance(ev, TrackingReply)
    _check_worked_example(ev)
    assert c.next_event() is NEED_DATA and c.state is ConnState.IDLE


# -- spec §4.8 BX example, built by hand from the layout (not with our encoder) ------------------
def _bx_example() -> bytes:
    body = bytes([0x02, 0x0A, 0x01])
    body += struct.pack("<8f", 0.7071, 0.0, -0.7071, 0.0, 123.45, -6.78, -1500.25, 0.025)
    body += bytes.fromhex("31000000B3A20100")
    body += bytes.fromhex("0B02") + bytes.fromhex("31000000B3A20100")
    body += b"\x00\x00"
    return body


def test_bx_example_header_and_crcs_match_spec() -> None:
    body = _bx_example()
    assert len(body) == 55 == 1 + 42 + 10 + 2
    head = b"\xc4\xa5" + struct.pack("<H", len(body))
    assert head + struct.pack("<H", crc16(head)) == bytes.fromhex("C4A537003B23")
    assert struct.pack("<H", crc16(body)) == bytes.fromhex("38F2")


def test_bx_example_parses_through_the_connection() -> None:
    wire = bytes.fromhex("C4A537003B23") + _bx_example() + bytes.fromhex("38F2")
    c = NdiConnection()
    c.mode = st.Mode.TRACKING
    assert c.send(Command("BX", "0801"), 0.0) == b"BX:080100EC\r"
    c.receive_data(wire)
    ev = c.next_event()
    assert isinstance(ev, TrackingReply) and ev.command == "BX"
    a = ev.tool(0x0A)
    assert a is not None and a.position_m == pytest.approx((0.12345, -0.00678, -1.50025), abs=1e-6)
    assert a.error_m == pytest.approx(0.025e-3, abs=1e-9)
    b = ev.tool(0x0B)
    assert b is not None and b.state == "missing" and b.frame_number == 0x1A2B3


def test_bx_body_may_contain_cr_bytes() -> None:
    # a float whose bytes include 0x0D must not end the frame
    s = DeviceSample(1, "valid", 0x31, 0x0D0D, (1.0, 0.0, 0.0, 0.0), (13.0, 0.0, -1500.0), 0.1)
    body = format_bx_body([s])
    assert b"\r" in body
    r = parse_bx(body, 0x0801)
    assert r.tools[0].frame_number == 0x0D0D


def test_bx_disabled_and_nan_records() -> None:
    body = bytes([2, 1, 0x04, 2, 0x01]) + struct.pack("<8f", *([math.nan] * 8))
    body += struct.pack("<II", 0x31, 7) + b"\x00\x00"
    r = parse_bx(body, 0x0001)
    assert r.tools[0].state == "disabled"
    assert r.tools[1].state == "missing"  # NaN data is "missing", not an error (spec §5)


def test_tx_disabled_forms_and_status_words() -> None:
    p = b"0201DISABLED\n02DISABLED000000010000000A\n0041"
    r = parse_tx(p, 0x0001)
    assert [t.state for t in r.tools] == ["disabled", "disabled"]
    assert r.tools[1].frame_number == 10
    assert r.system_status.flags() == ("communication_sync_error", "port_occupied")


def test_port_status_bits() -> None:
    ps = PortStatus(0x000002F1)
    assert ps.occupied and ps.initialized and ps.enabled
    assert ps.out_of_volume and ps.partially_out_of_volume and ps.ir_interference
    assert ps.flags() == (
        "occupied",
        "initialized",
        "enabled",
        "out_of_volume",
        "partially_out_of_volume",
        "ir_interference",
    )
    assert SystemStatus(0x0600).flags() == (
        "temperature_out_of_range",
        "hardware_configuration_changed",
    )


def test_tx_stray_markers_option_1000() -> None:
    # 3 strays, flags "4" = 0b100: marker 0 out of volume (SAW's bit order); without 0800 its
    # position is not sent
    p = b"00" + b"034" + b"+001000-002000-150000" + b"+000000+000000-100000" + b"0000"
    r = parse_tx(p, 0x1001)
    assert [s.out_of_volume for s in r.strays] == [True, False, False]
    assert r.strays[0].position_m is None
    assert r.strays[1].position_m == pytest.approx((0.01, -0.02, -1.5))


def test_encoder_round_trip_with_strays_bx_and_tx() -> None:
    samples = [
        DeviceSample(1, "valid", 0x31, 5, (0.5, 0.5, -0.5, 0.5), (10.0, 20.0, -1400.0), 0.2),
        DeviceSample(2, "missing", 0xB1, 5),
    ]
    strays = [((1.0, 2.0, -1500.0), False), ((3.0, 4.0, -1600.0), True)]
    for opts in (0x0801, 0x1801):
        for r in (
            parse_tx(format_tx(samples, 0x40, opts, strays), opts),
            parse_bx(format_bx_body(samples, 0x40, opts, strays), opts),
        ):
            assert r.tools[0].position_m == pytest.approx((0.01, 0.02, -1.4), abs=1e-6)
            assert r.tools[1].port_status.partially_out_of_volume
            assert r.system_status.raw == 0x40
            if opts & 0x1000:
                assert [s.out_of_volume for s in r.strays] == [False, True]


# -- reply table: whole, byte by byte, and with trailing garbage --------------------------------
def _wire(payload: bytes) -> bytes:
    return payload + b"%04X\r" % crc16(payload)


REPLY_CASES = [
    ("INIT", "", st.Mode.RESET, _wire(b"OKAY"), Okay),
    ("INIT", "", st.Mode.RESET, b"WARNING7423\r", WarningReply),
    ("PINIT", "01", st.Mode.SETUP, _wire(b"WARNING02"), WarningReply),
    ("INIT", "", st.Mode.RESET, b"ERROR016BC2\r", DeviceErrorReply),
    ("TSTART", "", st.Mode.SETUP, b"ERROR0C4E42\r", DeviceErrorReply),
    ("APIREV", "", st.Mode.SETUP, b"G.001.0056001\r", TextReply),
    ("PHRQ", "*********1****", st.Mode.SETUP, _wire(b"0A"), HandleReply),
    ("PHSR", "02", st.Mode.SETUP, b"020100102001C741\r", HandleList),
    ("PHSR", "00", st.Mode.SETUP, b"001414\r", HandleList),
    ("RESET", "", st.Mode.SETUP, b"RESETBE6F\r", Reset),
    ("TX", "0801", st.Mode.TRACKING, TX_WIRE, TrackingReply),
    ("BX", "0801", st.Mode.TRACKING, b"ERROR0C4E42\r", DeviceErrorReply),
]


def _feed(c: NdiConnection, data: bytes, bytewise: bool) -> list[object]:
    out: list[object] = []
    chunks = [data[i : i + 1] for i in range(len(data))] if bytewise else [data]
    for ch in chunks:
        c.receive_data(ch)
        while (ev := c.next_event()) is not NEED_DATA:
            out.append(ev)
    return out


@pytest.mark.parametrize("bytewise", [False, True])
@pytest.mark.parametrize(("name", "params", "mode", "wire", "kind"), REPLY_CASES)
def test_reply_table(
    name: str, params: str, mode: st.Mode, wire: bytes, kind: type, bytewise: bool
) -> None:
    c = NdiConnection()
    c.mode = mode
    c.send(Command(name, params), 0.0)
    evs = _feed(c, wire, bytewise)
    assert len(evs) == 1 and isinstance(evs[0], kind)
    assert c.state is ConnState.IDLE


@pytest.mark.parametrize(("name", "params", "mode", "wire", "kind"), REPLY_CASES)
def test_reply_table_with_trailing_garbage_is_a_remote_error(
    name: str, params: str, mode: st.Mode, wire: bytes, kind: type
) -> None:
    c = NdiConnection()
    c.mode = mode
    c.send(Command(name, params), 0.0)
    c.receive_data(wire + b"\x17junk")
    with pytest.raises(NdiProtocolError):
        while c.next_event() is not NEED_DATA:
            pass
    assert c.state is ConnState.BROKEN
    with pytest.raises(NdiLocalError):
        c.send(Command("INIT"), 1.0)


def test_device_error_meaning() -> None:
    c = NdiConnection()
    c.mode = st.Mode.SETUP
    c.send(Command("TSTART"), 0.0)
    c.receive_data(b"ERROR0C4E42\r")
    ev = c.next_event()
    assert isinstance(ev, DeviceErrorReply)
    e = ev.exception()
    assert isinstance(e, NdiDeviceError) and isinstance(e, NdiRemoteError)
    assert e.code == 0x0C and e.meaning == "command invalid in the current mode"


# -- bad input ----------------------------------------------------------------------------------
def _tracking_conn(cmd: str = "BX") -> NdiConnection:
    c = NdiConnection(max_binary=4096)
    c.mode = st.Mode.TRACKING
    c.send(Command(cmd, "0801"), 0.0)
    return c


def _bx_wire(body: bytes) -> bytes:
    head = b"\xc4\xa5" + struct.pack("<H", len(body))
    return head + struct.pack("<H", crc16(head)) + body + struct.pack("<H", crc16(body))


@pytest.mark.parametrize(
    ("wire", "kind"),
    [
        (b"\x00\xffgarbage\r", "garbage"),
        (TX_WIRE[:-3] + b"0E\r", "bad_crc"),  # for TX
        (b"OKAYA896\r", "unexpected"),
        (b"\xc8\xa5\x00\x00\x00\x00", "unexpected"),
    ],
)
def test_bad_text_replies(wire: bytes, kind: str) -> None:
    c = _tracking_conn("TX")
    c.receive_data(wire)
    with pytest.raises(NdiProtocolError) as ei:
        c.next_event()
    assert ei.value.kind == kind and c.state is ConnState.BROKEN


def test_bad_binary_replies() -> None:
    good = _bx_wire(_bx_example())
    cases = {
        "bad_crc": good[:-1] + bytes([good[-1] ^ 0xFF]),
        "bad header": good[:4] + b"\x00\x00" + good[6:],
        "oversized": b"\xc4\xa5\x00\xf0" + struct.pack("<H", crc16(b"\xc4\xa5\x00\xf0")),
        "short body": _bx_wire(_bx_example()[:-5]),  # CRC-valid frame whose body is truncated
        "long body": _bx_wire(_bx_example() + b"\x00"),  # CRC-valid frame with extra body
    }
    for label, wire in cases.items():
        c = _tracking_conn()
        c.receive_data(wire)
        with pytest.raises(NdiProtocolError):
            c.next_event()
        assert c.state is ConnState.BROKEN, label


def test_truncated_reply_times_out_and_breaks() -> None:
    c = _tracking_conn()
    c.receive_data(_bx_wire(_bx_example())[:20])
    assert c.next_event() is NEED_DATA
    assert c.get_timer() == pytest.approx(1.0)
    assert c.handle_timer(0.5) is None
    t = c.handle_timer(1.0)
    assert t is not None and t.command == "BX"
    assert c.state is ConnState.BROKEN


def test_resync_after_break_skips_junk_until_reset() -> None:
    c = _tracking_conn()
    c.receive_data(b"\x00\x01")
    c.handle_timer(5.0)
    c.start_break(5.0)
    assert c.mode is st.Mode.RESET and c.get_timer() == pytest.approx(10.0)
    evs = _feed(c, b"\xff\xfe\x13RES" + b"RESETBE6F\r", bytewise=True)
    assert evs == [Reset(solicited=True)]
    assert c.state is ConnState.IDLE
    c.send(Command("INIT"), 6.0)


def test_unsolicited_bytes_and_reset() -> None:
    c = NdiConnection()
    c.receive_data(b"RESETBE6F\r")
    assert c.next_event() == Reset(solicited=False)
    c.receive_data(b"hello\r")
    with pytest.raises(NdiProtocolError) as ei:
        c.next_event()
    assert ei.value.kind == "unexpected"


def test_closed_port_is_a_remote_error() -> None:
    c = _tracking_conn()
    c.receive_data(b"")
    with pytest.raises(NdiProtocolError):
        c.next_event()


def test_local_errors_for_misuse() -> None:
    c = NdiConnection()
    with pytest.raises(NdiLocalError):
        c.send(Command("TSTART"), 0.0)  # before INIT: the state table forbids it
    c.mode = st.Mode.SETUP
    c.send(Command("PHSR", "00"), 0.0)
    with pytest.raises(NdiLocalError):
        c.send(Command("PHSR", "00"), 0.0)  # one outstanding request
    c2 = NdiConnection()
    c2.mode = st.Mode.TRACKING
    with pytest.raises(NdiLocalError):
        c2.send(Command("BX", "0002"), 0.0)  # an option we cannot parse
    with pytest.raises(NdiLocalError):
        c2.send(Command("PHRQ", "*********1****"), 0.0)  # set-up while tracking


# -- fuzz ---------------------------------------------------------------------------------------
@settings(max_examples=300, deadline=None)
@given(
    data=hs.binary(max_size=300),
    cmd=hs.sampled_from(["BX", "TX", "INIT", "PHSR", "PHRQ", "APIREV"]),
    split=hs.integers(0, 300),
)
def test_any_bytes_give_events_or_remote_errors(data: bytes, cmd: str, split: int) -> None:
    c = NdiConnection()
    c.mode = st.Mode.TRACKING if cmd in ("BX", "TX") else st.Mode.SETUP
    params = {"BX": "0801", "TX": "1801", "PHSR": "00", "PHRQ": "*********1****"}.get(cmd, "")
    c.send(Command(cmd, params), 0.0)
    try:
        for chunk in (data[:split], data[split:]):
            c.receive_data(chunk)
            while c.next_event() is not NEED_DATA:
                pass
    except NdiRemoteError:
        assert c.state is ConnState.BROKEN


@settings(max_examples=200, deadline=None)
@given(body=hs.binary(max_size=200), opts=hs.sampled_from([0x0001, 0x0801, 0x1801, 0x1000]))
def test_bx_parser_fuzz(body: bytes, opts: int) -> None:
    with contextlib.suppress(NdiProtocolError):
        parse_bx(body, opts)


@settings(max_examples=200, deadline=None)
@given(payload=hs.binary(max_size=200), opts=hs.sampled_from([0x0001, 0x0801, 0x1801]))
def test_tx_parser_fuzz(payload: bytes, opts: int) -> None:
    with contextlib.suppress(NdiProtocolError):
        parse_tx(payload, opts)
