"""The simulator's hosting: pty packet mode (break heuristic, baud check), TCP, the CLI; fuzz."""

from __future__ import annotations

import os
import select
import socket
import subprocess
import sys
import termios
import time

import serial
from hypothesis import given, settings
from hypothesis import strategies as hs

from devices.ndi.commands import Command
from devices.ndi.sim_server import SimServer
from devices.ndi.simulator import SimConfig, TrackerCore

RESET = b"RESETBE6F\r"
OKAY = b"OKAYA896\r"


def _read(ser: serial.Serial, timeout: float = 3.0, until: bytes = b"\r") -> bytes:
    end = time.monotonic() + timeout
    out = b""
    while time.monotonic() < end and not out.endswith(until):
        r, _, _ = select.select([ser.fileno()], [], [], 0.05)
        if r:
            out += os.read(ser.fileno(), 4096)
    return out


def _quiet(ser: serial.Serial, seconds: float) -> bytes:
    end = time.monotonic() + seconds
    out = b""
    while time.monotonic() < end:
        r, _, _ = select.select([ser.fileno()], [], [], 0.05)
        if r:
            out += os.read(ser.fileno(), 4096)
    return out


def test_tcioflush_then_silence_is_a_break_and_tciflush_is_not() -> None:
    with SimServer(TrackerCore(), break_silence=0.1) as srv:
        ser = serial.Serial(srv.slave_path, 9600, timeout=0)
        try:
            termios.tcflush(ser.fileno(), termios.TCIFLUSH)
            assert _quiet(ser, 0.4) == b""
            termios.tcflush(ser.fileno(), termios.TCIOFLUSH)
            assert _read(ser) == RESET
            termios.tcflush(ser.fileno(), termios.TCIOFLUSH)
            ser.write(Command("INIT").encode())  # bytes within the window: not a break
            assert _read(ser) == OKAY
            assert _quiet(ser, 0.3) == b""
            srv.send_break()  # the out-of-band hook
            assert _read(ser) == RESET
            assert srv.counters["breaks"] == 2
        finally:
            ser.close()


def test_after_comm_only_the_new_rate_is_heard() -> None:
    core = TrackerCore()
    with SimServer(core, break_silence=5.0) as srv:
        ser = serial.Serial(srv.slave_path, 9600, timeout=0)
        try:
            ser.write(Command("INIT").encode())
            assert _read(ser) == OKAY
            ser.write(Command("COMM", "50000").encode())
            assert _read(ser) == OKAY  # at the old rate
            ser.write(Command("APIREV").encode())  # host forgot to switch
            assert _quiet(ser, 0.3) == b""
            assert srv.counters["wrong_baud_bytes"] > 0
            ser.baudrate = 115200
            ser.write(Command("APIREV").encode())
            assert _read(ser) == b"G.001.0056001\r"
        finally:
            ser.close()


def test_wire_delay_still_answers_every_command() -> None:
    with SimServer(TrackerCore(), wire_delay=True, break_silence=5.0) as srv:
        ser = serial.Serial(srv.slave_path, 9600, timeout=0)
        try:
            for _ in range(3):
                ser.write(Command("APIREV").encode())
                assert _read(ser) == b"G.001.0056001\r"
        finally:
            ser.close()


def test_tcp_vega_mode() -> None:
    with SimServer(TrackerCore(), pty_enabled=False, tcp_port=0) as srv:
        assert srv.tcp_port is not None and srv.slave_path == ""
        with socket.create_connection(("127.0.0.1", srv.tcp_port), timeout=3) as s:
            s.sendall(b"INIT \r")
            assert s.recv(100) == OKAY
            s.sendall(b"APIREV:443E\r")
            assert s.recv(100) == b"G.001.0056001\r"


def test_rams_sim_ndi_cli_prints_a_working_pty() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "devices.sim_cli", "ndi", "--duration", "30", "--seed", "1"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/")
        ser = serial.Serial(path, 9600, timeout=0)
        try:
            ser.write(Command("INIT").encode())
            assert _read(ser) == OKAY
        finally:
            ser.close()
    finally:
        proc.terminate()
        assert proc.wait(timeout=10) == 0


@settings(max_examples=300, deadline=None)
@given(chunks=hs.lists(hs.binary(max_size=80), max_size=8), tracking=hs.booleans())
def test_simulator_core_answers_any_bytes_with_replies(chunks: list[bytes], tracking: bool) -> None:
    core = TrackerCore(config=SimConfig(seed=0))
    if tracking:
        core.receive(b"INIT \rTSTART \r", 0.0)
    for i, ch in enumerate(chunks):
        for r in core.receive(ch, float(i)):
            assert r.endswith(b"\r") or r.startswith(b"\xc4\xa5")
