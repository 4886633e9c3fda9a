"""The replay of one recording: the endpoints a daemon is pointed at, one clock, progress.

:class:`Replay` builds what the recording has and it was asked for: the tracker on a pty (and/or
TCP), the FRI controller's monitoring datagrams to the daemon's FRI client, the clicker's
datagrams to the daemon's clicker port, the lease holder's session to the daemon's protocol
port. ``config_toml()`` is the daemon configuration that points at them. The replay clock starts
at the daemon's first tracking command (with no tracker replayed: at ``start()``); the replay
ends when the clock passes the recording's last message.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from devices.ndi.sim_server import SimServer
from devices.replay import ndi
from devices.replay.datagrams import DatagramPlayer
from devices.replay.recording import CLICKER_RX, FRI_RX, NDI_TOPICS, Recording, ReplayError
from devices.replay.session import SessionPlayer, choose_session
from devices.replay.timeline import Timeline
from protocol import clicker as wire


@dataclass(frozen=True)
class Endpoints:
    """What to replay where (None: not replayed)."""

    ndi_pty: bool = True
    ndi_link: str | None = None  # a symlink to the pty, for a stable port name in a config
    ndi_tcp: int | None = None  # also serve the tracker on this TCP port (Vega mode; 0: any)
    fri: tuple[str, int] | None = None  # the daemon's FRI client address
    clicker: tuple[str, int] | None = None  # the daemon's clicker UDP address
    daemon: tuple[str, int] | None = None  # the daemon's protocol address
    token: str | None = None
    session: str | None = None


STATIC_EDGES = "/frames/static"
#: recorded static edges -> the calibration keys that configure them in a daemon without a store
CALIBRATION_KEYS: tuple[tuple[str, str, str], ...] = (
    ("O_head", "MRI", "patient_registration"),
    ("N", "robot_base", "robot_base_in_tracker"),
    ("H", "O_holo", "hmd_calibration"),
)


def recorded_calibrations(rec: Recording, at_ns: int) -> dict[str, tuple[list[float], str]]:
    """The calibration keys for the static edges the recorded daemon had at ``at_ns`` (its
    last ``/frames/static`` record by then, else its first): key -> (16 floats, source)."""
    msgs = rec.topic(STATIC_EDGES)
    if not msgs:
        return {}
    before = [m for m in msgs if m.unix_ns <= at_ns]
    try:
        edges = json.loads((before[-1] if before else msgs[0]).data)["edges"]
    except (ValueError, KeyError, TypeError):
        return {}
    found: dict[tuple[str, str], tuple[np.ndarray, str]] = {}
    for e in edges:
        try:
            T = np.asarray(e["T"], dtype=np.float64).reshape(4, 4)
            found[(str(e["parent"]), str(e["child"]))] = (T, str(e.get("source", "")))
        except (ValueError, KeyError, TypeError):
            continue
    out: dict[str, tuple[list[float], str]] = {}
    for parent, child, key in CALIBRATION_KEYS:
        if (parent, child) in found:
            T, source = found[(parent, child)]
        elif (child, parent) in found:
            T, source = found[(child, parent)]
            T = np.asarray(np.linalg.inv(T), dtype=np.float64)
        else:
            continue
        if np.all(np.isfinite(T)):
            out[key] = ([float(v) for v in T.reshape(-1)], source)
    return out


def guess_fri_version(data: bytes) -> str | None:
    from devices.iiwa.messages import FRI_VERSIONS, decode_monitoring

    for v in FRI_VERSIONS:
        try:
            decode_monitoring(data, v)
        except Exception:
            continue
        return v
    return None


class Replay:
    def __init__(
        self,
        rec: Recording,
        endpoints: Endpoints,
        speed: float = 1.0,
        report: Callable[[str], None] = lambda _s: None,
    ) -> None:
        self.rec = rec
        self.endpoints = endpoints
        self.report = report
        self.notes: list[str] = []  # what is not replayed, and why
        ep = endpoints
        ndi_msgs = [m for m in rec.messages if m.topic in NDI_TOPICS]
        self.exchanges, self.unpaired = ndi.exchanges(ndi_msgs)
        self.ndi_wanted = ep.ndi_pty or ep.ndi_tcp is not None
        origin = ndi.first_tracking_ns(self.exchanges) if self.ndi_wanted else None
        if self.ndi_wanted and origin is None:
            self.notes.append(
                "ndi: the recording has no tracking exchange (BX/TX): the tracker is not replayed"
            )
            self.ndi_wanted = False
        self.timeline = Timeline(rec.start_ns if origin is None else origin, speed)
        self.tracker: ndi.ReplayTracker | None = None
        self.server: SimServer | None = None
        self.fri: DatagramPlayer | None = None
        self.clicker: DatagramPlayer | None = None
        self.session: SessionPlayer | None = None
        self._link: str | None = None
        self._build()

    def _build(self) -> None:
        ep, rec, tl = self.endpoints, self.rec, self.timeline
        if self.ndi_wanted:
            self.tracker = ndi.ReplayTracker(self.exchanges, tl, self.report)
        if ep.fri is not None:
            if rec.topic(FRI_RX):
                self.fri = DatagramPlayer("fri", rec.topic(FRI_RX), ep.fri, tl)
            else:
                self.notes.append("fri: the recording has no /device/iiwa/rx: no robot states")
        if ep.clicker is not None:
            if rec.topic(CLICKER_RX):
                self.clicker = DatagramPlayer("clicker", rec.topic(CLICKER_RX), ep.clicker, tl)
            else:
                self.notes.append("clicker: the recording has no /device/clicker/rx")
        if ep.daemon is not None:
            chosen = choose_session(rec, ep.session)
            if chosen is None:
                self.notes.append("session: the recording has no client session to replay")
            else:
                self.session = SessionPlayer(chosen, ep.daemon, tl, ep.token, self.report)
        if rec.truncated:
            self.notes.append(rec.truncated)

    def __repr__(self) -> str:
        return f"<Replay {self.rec.path.name} {self.timeline!r}>"

    # -- life cycle ----------------------------------------------------------------------------
    def start(self) -> Replay:
        ep = self.endpoints
        if self.tracker is not None:
            self.server = SimServer(
                self.tracker,  # type: ignore[arg-type]  # a tracker core by its interface
                pty_enabled=ep.ndi_pty,
                tcp_port=ep.ndi_tcp,
                check_baud=False,  # a pty has no line rate: every COMM was recorded anyway
            ).start()
            if ep.ndi_link and self.server.slave_path:
                with contextlib.suppress(FileNotFoundError):
                    if os.path.islink(ep.ndi_link):
                        os.unlink(ep.ndi_link)
                os.symlink(self.server.slave_path, ep.ndi_link)
                self._link = ep.ndi_link
        for p in (self.fri, self.clicker, self.session):
            if p is not None:
                p.start()
        if self.tracker is None:
            self.timeline.start()
        return self

    def stop(self) -> None:
        self.timeline.stopped.set()
        for p in (self.session, self.clicker, self.fri):
            if p is not None:
                p.close()
        if self.server is not None:
            self.server.stop()
            self.server = None
        if self._link is not None:
            with contextlib.suppress(OSError):
                os.unlink(self._link)
            self._link = None

    def finished(self) -> bool:
        tl = self.timeline
        return tl.started.is_set() and tl.recorded_ns() >= self.rec.end_ns

    def run(
        self,
        progress_s: float = 1.0,
        start_timeout_s: float | None = None,
        tail_s: float = 0.5,
        out: Callable[[str], None] = print,
    ) -> int:
        """Play to the end (0), or 2 when the daemon never started asking (start_timeout_s)."""
        tl = self.timeline
        if not tl.wait_started(start_timeout_s):
            self.report(
                f"replay: no daemon asked for a tracking frame within {start_timeout_s:g} s"
            )
            return 2
        out(f"replay: started (x{tl.speed:g}, {self.rec.duration_s:.1f} s recorded)")
        last = 0.0
        while not self.finished() and not tl.stopped.is_set():
            time.sleep(0.05)
            if time.monotonic() - last >= progress_s:
                last = time.monotonic()
                out(self.progress())
        time.sleep(tail_s)  # the last replies arrive
        out(self.progress())
        return 0

    # -- words ---------------------------------------------------------------------------------
    def progress(self) -> str:
        tl = self.timeline
        total = (self.rec.end_ns - tl.origin_ns) / 1e9
        parts = [f"replay: {min(tl.position_s(), total):6.1f}/{total:.1f} s"]
        if self.tracker is not None:
            s = self.tracker.stats
            parts.append(
                f"ndi {s.tracking} frames ({s.skipped_frames} skipped, {s.unknown} unknown)"
            )
        if self.fri is not None:
            s2 = self.fri.stats
            parts.append(
                f"fri {s2.sent}/{len(self.fri.messages)} sent (at most "
                f"{s2.late_max_s * 1e3:.1f} ms late), {s2.replies} replies"
            )
        if self.clicker is not None:
            s4 = self.clicker.stats
            parts.append(
                f"clicker {s4.sent}/{len(self.clicker.messages)} (at most "
                f"{s4.late_max_s * 1e3:.1f} ms late)"
            )
        if self.session is not None:
            s3 = self.session.stats
            parts.append(
                f"session {s3.sent}/{len(self.session.session.inbound)} sent, "
                f"{len(s3.errors)} errors"
            )
        return "; ".join(parts)

    def config_toml(self) -> str:
        """The ``ramsd`` configuration that points a daemon at this replay's endpoints."""
        ep = self.endpoints
        lines = ["# ramsd configuration for this replay (ramsd --config FILE)"]
        if self.server is not None:
            port = self._link or self.server.slave_path
            if port:
                lines += ["[devices.ndi]", 'mode = "serial"', f'port = "{port}"']
            elif self.server.tcp_port is not None:
                lines += [
                    "[devices.ndi]",
                    'mode = "tcp"',
                    'host = "127.0.0.1"',
                    f"tcp_port = {self.server.tcp_port}",
                ]
        if self.fri is not None and ep.fri is not None:
            version = guess_fri_version(self.fri.messages[0].data) if self.fri.messages else None
            lines += [
                "[devices.iiwa]",
                'mode = "real"',
                f'host = "{ep.fri[0]}"',
                f"port = {ep.fri[1]}",
                f'fri_version = "{version or "1.15"}"  # as the recorded controller spoke',
            ]
        if self.clicker is not None and ep.clicker is not None:
            meta = self.rec.metadata.get(CLICKER_RX, {})
            ids = sorted(
                {
                    int.from_bytes(m.data[wire.OFFSET_DEVICE_ID : wire.OFFSET_DEVICE_ID + 2], "big")
                    for m in self.clicker.messages
                    if len(m.data) == wire.DATAGRAM_SIZE
                }
            )
            lines += [
                "[devices.clicker]",
                'mode = "real"',
                f'host = "{ep.clicker[0]}"',
                f"port = {ep.clicker[1]}",
            ]
            key = meta.get("sim_key_hex")
            for dev in ids or [1]:
                lines += ["[[devices.clicker.devices]]", f"id = {dev}"]
                if key:
                    lines.append(
                        f'key_hex = "{key}"  # the simulated clicker\'s, from the recording'
                    )
                else:
                    lines.append('key_hex = ""  # a real clicker: its key from your config')
        cal = recorded_calibrations(self.rec, self.timeline.origin_ns)
        if cal:
            lines.append("[services.calibration]  # as the recorded daemon had them")
            for key, (values, source) in cal.items():
                lines.append(f"{key} = [{', '.join(repr(v) for v in values)}]  # {source}")
        if ep.daemon is not None:
            lines += ["[server]", f'host = "{ep.daemon[0]}"', f"port = {ep.daemon[1]}"]
        return "\n".join(lines) + "\n"


def write_config(replay: Replay, path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_text(replay.config_toml(), encoding="utf-8")
    tmp.replace(p)  # whole or not at all: a waiting reader never sees half of it
    return p


def check_speed(speed: float) -> float:
    if not (0.01 <= speed <= 100.0):
        raise ReplayError(f"--speed must be between 0.01 and 100, not {speed:g}")
    return speed
