"""Reading a ramsd recording for replay: every message of an MCAP file, in time order.

Our own small reader (``devices`` never imports ``server``): the ``mcap`` package's stream
reader, record by record, so a file cut short by a kill gives what it holds up to its last
complete chunk and says so. A file that is not MCAP raises :class:`NotARecording`; a file with
none of the channels a replay uses raises :class:`NothingToReplay` (both :class:`ReplayError`).
"""

from __future__ import annotations

import os
import struct
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

MCAP_MAGIC = b"\x89MCAP0\r\n"

NDI_TOPICS = ("/device/ndi/tx", "/device/ndi/rx", "/device/ndi/break")
FRI_RX = "/device/iiwa/rx"
FRI_TX = "/device/iiwa/tx"
CLICKER_RX = "/device/clicker/rx"


class ReplayError(ValueError):
    """The recording cannot be replayed as asked; the message says why, with figures."""


class NotARecording(ReplayError):
    """The file is not an MCAP file (or not one at all)."""


class NothingToReplay(ReplayError):
    """The recording holds none of the channels a replay plays."""


@dataclass(frozen=True)
class Message:
    topic: str
    encoding: str
    unix_ns: int
    data: bytes
    channel_id: int


@dataclass
class Recording:
    path: Path
    messages: list[Message]  # in log-time order (file order among equal times)
    metadata: dict[str, dict[str, str]]  # topic -> its channel's metadata
    encodings: dict[str, str]
    truncated: str = ""  # why reading stopped early ("" for a complete file)
    by_topic: dict[str, list[Message]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        groups: dict[str, list[Message]] = defaultdict(list)
        for m in self.messages:
            groups[m.topic].append(m)
        self.by_topic = dict(groups)

    @property
    def start_ns(self) -> int:
        return self.messages[0].unix_ns if self.messages else 0

    @property
    def end_ns(self) -> int:
        return self.messages[-1].unix_ns if self.messages else 0

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    def topic(self, name: str) -> list[Message]:
        return self.by_topic.get(name, [])

    def sessions(self) -> list[str]:
        """The ids of the sessions with an ``in`` channel."""
        out = []
        for t in self.by_topic:
            parts = t.split("/")
            if len(parts) == 4 and parts[1] == "session" and parts[3] == "in":
                out.append(parts[2])
        return sorted(out)

    def missing(self) -> list[str]:
        """What a replay would want and this recording lacks, in words."""
        out = []
        if not any(self.topic(t) for t in NDI_TOPICS[:2]):
            out.append("no NDI tracker bytes (/device/ndi/tx, /device/ndi/rx)")
        if not self.topic(FRI_RX):
            out.append("no FRI monitoring datagrams (/device/iiwa/rx)")
        if not self.topic(CLICKER_RX):
            out.append("no clicker datagrams (/device/clicker/rx)")
        if not self.sessions():
            out.append("no client session (/session/ID/in)")
        return out


def load_recording(path: str | os.PathLike[str]) -> Recording:
    """Read ``path`` whole. A truncated file gives its complete chunks and ``truncated`` says
    where it stopped; a file that is not MCAP raises :class:`NotARecording`."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Footer
    from mcap.records import Message as McapMessage
    from mcap.stream_reader import StreamReader

    p = Path(path)
    try:
        size = p.stat().st_size
        with open(p, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except FileNotFoundError:
        raise ReplayError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise ReplayError(f"{p} is a directory, not a recording") from None
    except OSError as e:
        raise ReplayError(f"{p} cannot be read: {e.strerror or e}") from None
    if head != MCAP_MAGIC:
        raise NotARecording(
            f"{p} is not an MCAP recording: its {size} bytes do not start with the MCAP magic "
            f"(first bytes {head[:8]!r})"
        )
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    truncated = ""
    complete = False
    with open(p, "rb") as f:
        reader = StreamReader(f)
        try:
            for rec in reader.records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, McapMessage):
                    ch = channels.get(rec.channel_id)
                    if ch is None:
                        continue
                    messages.append(
                        Message(ch.topic, ch.message_encoding, rec.log_time, rec.data, ch.id)
                    )
                elif isinstance(rec, Footer):
                    complete = True
        except (McapError, struct.error, EOFError) as e:
            truncated = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        except Exception as e:  # a chunk cut mid-way fails in its decompressor
            truncated = f"{type(e).__name__}: {e}"
    if not complete and not truncated:
        truncated = "the file ends without its footer"
    if truncated:
        truncated = (
            f"{p} is cut short (a daemon killed while recording?): read {len(messages)} "
            f"messages up to its last complete chunk ({truncated})"
        )
    messages.sort(key=lambda m: m.unix_ns)  # stable: file order among equal stamps
    metadata = {c.topic: dict(c.metadata) for c in channels.values()}
    encodings = {c.topic: c.message_encoding for c in channels.values()}
    return Recording(p, messages, metadata, encodings, truncated)
