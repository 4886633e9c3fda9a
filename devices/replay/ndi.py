"""Replaying the tracker: the recorded NDI exchanges answer the daemon's commands, in order.

:func:`exchanges` pairs the recorded bytes (``/device/ndi/tx``, ``/rx``, ``/break``) into
command -> reply exchanges, framing replies as the Combined API does (``C4 A5`` binary frames by
their length, text to CR). :class:`ReplayTracker` is a tracker core for
:class:`~devices.ndi.sim_server.SimServer` (the same pty and TCP hosting as the simulator):

- a command gets the reply recorded for the next unused exchange of the same command bytes
  (commands carry their CRC, so equal commands are equal bytes);
- a tracking command (``BX``, ``TX``) starts the replay clock at its first call and gets the
  newest recorded reply due by the clock: it waits for the next one when none is due yet (so
  frames come at their recorded times, scaled by the speed) and skips frames a slower-polling
  daemon would not have seen; in a gap of the recording longer than ``HOLD_S`` (the recorded
  daemon did not ask then) it repeats the last frame at once, as a tracker answers with the
  frame it has;
- a break gets the reply recorded after the next recorded break (else ``RESET``, what the
  device says);
- a command whose exchanges are used up repeats its last recorded reply (a tracking one too:
  its frame number stands still, so the daemon sees stale tracking once the recording ends);
  a command the recording never has gets ``ERROR01`` (invalid command, with its CRC), as the
  device answers what it does not know. Each case is reported once per command, in words.
"""

from __future__ import annotations

import bisect
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from types import SimpleNamespace

from devices.ndi.crc import crc_hex
from devices.replay.recording import Message
from devices.replay.timeline import Timeline

TRACKING = frozenset({"BX", "TX"})
BREAK = b"<break>"
RESET_REPLY = b"RESETBE6F\r"
HOLD_S = 0.1
"""A tracking reply is held at most this long for its recorded time (well inside the driver's
reply timeout and its frame-stall bound); a longer gap repeats the last frame at once."""
BINARY_STARTS = (b"\xc4\xa5", b"\xc8\xa5")


def error_reply(code: int) -> bytes:
    body = b"ERROR%02X" % code
    return body + crc_hex(body) + b"\r"


@dataclass(frozen=True)
class Exchange:
    command: bytes  # with its CR; BREAK for a break
    reply: bytes
    command_ns: int  # when the command (or break) was written
    reply_ns: int  # when the reply's last bytes were read

    @property
    def name(self) -> str:
        return command_name(self.command)


def command_name(command: bytes) -> str:
    name = bytearray()
    for c in command:
        if not (65 <= c <= 90 or 48 <= c <= 57):
            break
        name.append(c)
    return name.decode("ascii")


def take_reply(buf: bytearray) -> bytes | None:
    """One complete reply off the front of ``buf``, or None while it is incomplete."""
    if len(buf) >= 2 and bytes(buf[:2]) in BINARY_STARTS:
        if len(buf) < 6:
            return None
        n = buf[2] | buf[3] << 8
        if len(buf) < n + 8:
            return None
        out = bytes(buf[: n + 8])
        del buf[: n + 8]
        return out
    if len(buf) == 1 and buf[0] in (0xC4, 0xC8):
        return None
    j = buf.find(b"\r")
    if j < 0:
        return None
    out = bytes(buf[: j + 1])
    del buf[: j + 1]
    return out


def exchanges(messages: Iterable[Message]) -> tuple[list[Exchange], int]:
    """The recorded NDI bytes as exchanges, and the count of replies nobody asked for."""
    out: list[Exchange] = []
    pending: deque[tuple[bytes, int]] = deque()
    txbuf = bytearray()
    rxbuf = bytearray()
    unpaired = 0
    for m in messages:
        if m.topic.endswith("/break"):
            pending.clear()  # a break abandons what was asked; the device answers RESET
            rxbuf.clear()
            pending.append((BREAK, m.unix_ns))
        elif m.topic.endswith("/tx"):
            txbuf += m.data
            while (j := txbuf.find(b"\r")) >= 0:
                pending.append((bytes(txbuf[: j + 1]), m.unix_ns))
                del txbuf[: j + 1]
        elif m.topic.endswith("/rx"):
            rxbuf += m.data
            while (reply := take_reply(rxbuf)) is not None:
                if pending:
                    cmd, t = pending.popleft()
                    out.append(Exchange(cmd, reply, t, m.unix_ns))
                else:
                    unpaired += 1
    return out, unpaired


@dataclass
class NdiReplayStats:
    answered: int = 0
    tracking: int = 0
    skipped_frames: int = 0
    repeated: int = 0
    unknown: int = 0
    breaks: int = 0
    gaps: int = 0  # a tracking command in a gap of the recording: the last frame again


class ReplayTracker:
    """A tracker core that answers from a recording (the interface ``SimServer`` drives)."""

    def __init__(
        self,
        recorded: list[Exchange],
        timeline: Timeline,
        report: Callable[[str], None] = lambda _s: None,
        hold_s: float = HOLD_S,
    ) -> None:
        self.timeline = timeline
        self.hold_s = hold_s
        self.report = report
        self.stats = NdiReplayStats()
        self.baud = 9600
        self.handles: dict[int, object] = {}
        self.mode = SimpleNamespace(value="reset")  # SimServer tells a reopen from a break by it
        self._by_command: dict[bytes, list[Exchange]] = {}
        for ex in recorded:
            self._by_command.setdefault(ex.command, []).append(ex)
        self._next: dict[bytes, int] = dict.fromkeys(self._by_command, 0)
        self._reply_ns = {c: [e.reply_ns for e in exs] for c, exs in self._by_command.items()}
        self._buf = bytearray()
        self._told: set[tuple[str, bytes]] = set()

    def __repr__(self) -> str:
        s = self.stats
        return f"<ReplayTracker answered={s.answered} tracking={s.tracking} unknown={s.unknown}>"

    def _tell(self, kind: str, command: bytes, text: str) -> None:
        if (kind, command) not in self._told:
            self._told.add((kind, command))
            self.report(text)

    # -- the core interface ----------------------------------------------------------------
    def receive(self, data: bytes, now: float) -> list[bytes]:
        self._buf += data
        replies = []
        while (j := self._buf.find(b"\r")) >= 0:
            cmd = bytes(self._buf[: j + 1])
            del self._buf[: j + 1]
            self.mode.value = "replaying"
            replies.append(self._answer(cmd, now))
        return replies

    def on_break(self, now: float) -> list[bytes]:
        self.stats.breaks += 1
        self._buf.clear()
        exs = self._by_command.get(BREAK)
        i = self._next.get(BREAK, 0)
        if exs and i < len(exs):
            self._next[BREAK] = i + 1
            return [exs[i].reply]
        return [RESET_REPLY]

    # -- answers -------------------------------------------------------------------------------
    def _answer(self, cmd: bytes, now: float) -> bytes:
        exs = self._by_command.get(cmd)
        shown = cmd.rstrip(b"\r").decode("ascii", "replace")
        if not exs:
            self.stats.unknown += 1
            self._tell(
                "unknown",
                cmd,
                f"ndi: the recording has no reply to {shown!r}: answered ERROR01 "
                "(invalid command), as the device answers what it does not know",
            )
            return error_reply(0x01)
        self.stats.answered += 1
        i = self._next[cmd]
        if command_name(cmd) in TRACKING:
            return self._tracking(cmd, exs, i, now, shown)
        if i >= len(exs):
            self.stats.repeated += 1
            self._tell(
                "repeat",
                cmd,
                f"ndi: the recording has no further reply to {shown!r}: repeating its last",
            )
            return exs[-1].reply
        self._next[cmd] = i + 1
        return exs[i].reply

    def _tracking(self, cmd: bytes, exs: list[Exchange], i: int, now: float, shown: str) -> bytes:
        tl = self.timeline
        tl.start(now)
        self.stats.tracking += 1
        if i >= len(exs):
            self.stats.repeated += 1
            self._tell(
                "repeat",
                cmd,
                f"ndi: the recorded tracking ({shown!r}) has ended: repeating its last frame "
                "(the daemon will see it go stale)",
            )
            return exs[-1].reply
        # the newest frame due by now (frames a slower daemon would not have seen are skipped)
        newest = bisect.bisect_right(self._reply_ns[cmd], tl.recorded_ns(now)) - 1
        if newest > i:
            self.stats.skipped_frames += newest - i
            i = newest
        ex = exs[i]
        if i > 0 and tl.due(ex.reply_ns) - now > self.hold_s:
            # a gap in the recording (the recorded daemon did not ask: its loop was busy, or
            # the tracker was re-synchronised): a tracker answers at once, with the frame it
            # has, so the last one goes out again rather than the daemon timing out
            self.stats.gaps += 1
            return exs[i - 1].reply
        tl.wait_until(ex.reply_ns)  # the next frame, at its recorded time
        self._next[cmd] = i + 1
        return ex.reply


def first_tracking_ns(recorded: list[Exchange]) -> int | None:
    """When the recorded daemon first asked for a tracking frame (the replay clock's origin)."""
    for ex in recorded:
        if ex.name in TRACKING:
            return ex.command_ns
    return None
