"""Which recorded session a replay plays, and the clock it answers time probes with."""

from __future__ import annotations

import json
from pathlib import Path

import msgpack
import pytest

from devices.replay.recording import Message, Recording, ReplayError
from devices.replay.session import SessionPlayer, choose_session, sessions
from devices.replay.timeline import Timeline

S = 1_000_000_000


def msg(topic: str, obj: dict[str, object], t_s: float, enc: str = "json") -> Message:
    data = msgpack.packb(obj) if enc == "msgpack" else json.dumps(obj).encode()
    return Message(topic, enc, int(t_s * S), data, 0)


def recording(messages: list[Message], meta: dict[str, dict[str, str]]) -> Recording:
    return Recording(Path("x.mcap"), sorted(messages, key=lambda m: m.unix_ns), meta, {})


def meta(client: str, role: str, enc: str = "json") -> dict[str, str]:
    return {"client": client, "role": role, "encoding": enc, "version": "1.9"}


def test_the_lease_holder_is_replayed_before_a_busier_operator_or_viewer() -> None:
    pose = {"type": "hmd_pose", "stamp": 0.0}
    busy = [msg("/session/b/in", pose, 10 + i * 0.1) for i in range(30)]
    holder = [
        msg("/session/h/in", {"type": "take_lease", "id": 1}, 10.0, "msgpack"),
        msg("/session/h/in", pose, 10.5, "msgpack"),
        msg("/session/h/out", {"type": "lease", "reply_to": 1, "held": True}, 10.01, "msgpack"),
    ]
    viewer = [msg("/session/v/in", pose, 10 + i * 0.1) for i in range(50)]
    rec = recording(
        busy + holder + viewer,
        {
            "/session/b/in": meta("busy", "operator"),
            "/session/h/in": meta("holder", "operator", "msgpack"),
            "/session/v/in": meta("viewer", "viewer"),
        },
    )
    chosen = choose_session(rec)
    assert chosen is not None and chosen.session_id == "h" and chosen.held_lease
    assert chosen.encoding == "msgpack" and chosen.client == "holder" and chosen.version == "1.9"
    no_lease = recording(busy + viewer, {k: v for k, v in rec.metadata.items() if "/h/" not in k})
    best = choose_session(no_lease)
    assert best is not None and best.session_id == "b"  # the operator, though the viewer said more
    picked = choose_session(rec, "v")
    assert picked is not None and picked.session_id == "v"
    with pytest.raises(ReplayError, match=r"no session 'z'.*b, h, v"):
        choose_session(rec, "z")
    assert choose_session(recording([], {})) is None


def test_time_probes_are_answered_with_the_recorded_client_clock() -> None:
    # the client's clock ran 2.5 s ahead of the daemon's Unix time (its recorded time replies)
    replies = [
        msg("/session/c/in", {"type": "time_reply", "probe": i, "client_time": 102.5 + i}, 100 + i)
        for i in range(5)
    ]
    rec = recording(replies, {"/session/c/in": meta("c", "operator")})
    (s,) = sessions(rec)
    assert s.clock_offset_s == pytest.approx(2.5, abs=1e-6)

    now = [50.0]
    tl = Timeline(int(100 * S), speed=2.0, clock=lambda: now[0])
    player = SessionPlayer(s, ("127.0.0.1", 9), tl)
    tl.start()
    now[0] += 1.0  # one second of ours: two recorded seconds at x2
    assert player.client_time() == pytest.approx(102.0 + 2.5, abs=1e-6)
