"""Packed hands (protocol 1.6): the compact form of 26 OpenXR joints, and what older peers see.

A headset streams two hands at 60 Hz. In the 1.0 form each joint is a keyed object (about 4 KB
of JSON per hand, ~400 numbers to validate); the packed form is 26 rows of 8 little-endian
float32 (position, quaternion [x, y, z, w], radius) in base64, validated as one block and
forwarded as it came. Subscribers speaking 1.6 get a hand in its sender's form; older ones always
get ``joints``.
"""

from __future__ import annotations

import binascii
import json
import math
import struct

import numpy as np
import pytest
from pydantic import ValidationError

from clients.unity_stub.client import StubClient
from clients.unity_stub.scenarios import scenario
from protocol import common
from protocol.common import HAND_JOINTS, PACKED_BYTES, Hand, JointRow, pack_hand, unpack_hand
from protocol.messages import CLIENT_ADAPTER
from tests.conftest import MakeDaemon

F32 = struct.Struct("<f")


def f32(x: float) -> float:
    return F32.unpack(F32.pack(x))[0]


def random_rows(rng: np.random.Generator, n: int = 26) -> dict[str, JointRow]:
    names = rng.choice(HAND_JOINTS, size=n, replace=False)
    out: dict[str, JointRow] = {}
    for name in names:
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        p = rng.uniform(-2.0, 2.0, size=3)
        out[str(name)] = (
            (float(p[0]), float(p[1]), float(p[2])),
            (float(q[0]), float(q[1]), float(q[2]), float(q[3])),
            float(rng.uniform(0.0, 0.03)),
        )
    return out


def raw_packed(values: list[float]) -> str:
    return binascii.b2a_base64(struct.pack(f"<{len(values)}f", *values), newline=False).decode()


def tracked_values(rows: dict[str, JointRow]) -> list[float]:
    flat: list[float] = []
    for name in HAND_JOINTS:
        if name in rows:
            p, q, r = rows[name]
            flat.extend((*p, *q, r))
        else:
            flat.extend([math.nan] * 8)
    return flat


# -- the form -------------------------------------------------------------------------------------
def test_a_packed_hand_carries_the_same_joints_to_float32_precision() -> None:
    rng = np.random.default_rng(6)
    for n in (26, 13, 1, 0):
        rows = random_rows(rng, n)
        hand = Hand.model_validate({"packed": pack_hand(rows)})
        got = hand.rows()
        assert set(got) == set(rows)  # untracked joints (NaN rows) are absent
        for name, (p, q, r) in rows.items():
            gp, gq, gr = got[name]
            assert gp == pytest.approx(p, abs=1e-6)  # float32 at 2 m: about 0.1 um
            assert gq == pytest.approx(q, abs=1e-6)
            assert gr == pytest.approx(r, abs=1e-8)
        unpacked = hand.unpacked()
        assert unpacked.packed is None and unpacked.joints is not None
        assert {n: (j.position, j.orientation, j.radius) for n, j in unpacked.joints.items()} == got


def test_the_packed_form_is_under_a_third_of_the_joints_form() -> None:
    msg = next(iter(scenario("reach-in", packed=False)))
    packed = next(iter(scenario("reach-in", packed=True)))
    joints_json = len(json.dumps(msg["right"]).encode())
    assert len(packed["right"]["packed"]) == 1112 and joints_json > 3 * 1112
    assert Hand.model_validate(packed["right"]).rows().keys() == set(HAND_JOINTS)


def test_a_hand_has_exactly_one_form() -> None:
    joints = next(iter(scenario("standing")))["right"]["joints"]
    packed = pack_hand(Hand.model_validate({"joints": joints}).rows())
    with pytest.raises(ValidationError, match="exactly one of 'joints' and 'packed'"):
        Hand.model_validate({"joints": joints, "packed": packed})
    with pytest.raises(ValidationError, match="exactly one of 'joints' and 'packed'"):
        Hand.model_validate({})


def test_a_quaternion_near_unit_is_normalised_and_re_packed() -> None:
    rows = random_rows(np.random.default_rng(7), 26)
    p, q, r = rows["wrist"]
    rows["wrist"] = (p, tuple(1.0005 * x for x in q), r)  # type: ignore[assignment]
    hand = Hand.model_validate({"packed": pack_hand(rows)})
    _, gq, _ = hand.rows()["wrist"]
    assert math.sqrt(sum(x * x for x in gq)) == pytest.approx(1.0, abs=1e-6)
    assert hand.packed != pack_hand(rows)  # forwarded normalised, not as it came
    exact = pack_hand(random_rows(np.random.default_rng(8), 26))
    assert Hand.model_validate({"packed": exact}).packed == exact  # unit already: unchanged


def _bad(values: list[float]) -> str:
    return raw_packed(values)


GOOD = tracked_values(random_rows(np.random.default_rng(9), 26))


def _with(i: int, v: float) -> list[float]:
    out = list(GOOD)
    out[i] = v
    return out


@pytest.mark.parametrize(
    ("packed", "why"),
    [
        ("!" * 1112, "not base64"),
        (  # 833 bytes are 1112 base64 characters too
            binascii.b2a_base64(struct.pack("<208f", *GOOD) + b"\0", newline=False).decode(),
            "832 bytes",
        ),
        (raw_packed(GOOD[:-8]), "at least 1112 characters"),
        (_bad(_with(0, math.nan)), "all NaN"),  # a partly NaN row
        (_bad(_with(8, math.inf)), "all NaN"),
        (_bad(_with(7, 0.5)), "radius"),
        (_bad(_with(15, -0.01)), "radius"),
        (_bad([*GOOD[:3], 0.0, 0.0, 0.0, 1.1, *GOOD[7:]]), "norm"),
        (_bad([*GOOD[:3], 0.0, 0.0, 0.0, 0.0, *GOOD[7:]]), "norm"),
    ],
)
def test_a_bad_packed_hand_is_refused_with_the_reason(packed: str, why: str) -> None:
    assert len(binascii.a2b_base64(raw_packed(GOOD))) == PACKED_BYTES
    with pytest.raises(ValidationError, match=why):
        CLIENT_ADAPTER.validate_python(
            {
                "type": "hmd_pose",
                "stamp": 1.0,
                "head": {"position": [0, 0, 0], "orientation": [0, 0, 0, 1], "frame": "W"},
                "right": {"packed": packed},
            }
        )


@pytest.mark.parametrize("native_little_endian", [True, False])
def test_the_check_reads_the_floats_the_same_on_either_byte_order(
    monkeypatch: pytest.MonkeyPatch, native_little_endian: bool
) -> None:
    """On a little-endian machine the check reads a view of the bytes, elsewhere it unpacks them:
    the same answers either way (exact, normalised, partly tracked, refused)."""
    monkeypatch.setattr(common, "_NATIVE_LE", native_little_endian)
    rows = random_rows(np.random.default_rng(11), 20)  # 6 untracked rows of NaN
    exact = pack_hand(rows)
    assert common._check_packed(exact) == exact
    off = {k: (p, tuple(1.0005 * c for c in q), r) for k, (p, q, r) in rows.items()}
    fixed = common._check_packed(pack_hand(off))  # type: ignore[arg-type]
    assert fixed != pack_hand(off) and set(unpack_hand(fixed)) == set(rows)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="radius"):
        common._check_packed(_bad(_with(7, 0.5)))
    with pytest.raises(ValueError, match="all NaN"):
        common._check_packed(_bad(_with(0, math.nan)))


def test_unpack_reads_what_pack_wrote() -> None:
    rows = random_rows(np.random.default_rng(10), 5)
    got = unpack_hand(pack_hand(rows))
    rounded = {n: (tuple(map(f32, p)), tuple(map(f32, q)), f32(r)) for n, (p, q, r) in rows.items()}
    assert rounded == got
    with pytest.raises(ValueError, match="not OpenXR hand joints"):
        pack_hand({"sixth_finger": ((0, 0, 0), (0, 0, 0, 1), 0.01)})  # type: ignore[dict-item]


# -- over the daemon -------------------------------------------------------------------------------
@pytest.mark.parametrize("encoding", ["json", "msgpack"])
async def test_subscribers_get_hands_in_the_form_their_protocol_knows(
    make_daemon: MakeDaemon, encoding: str
) -> None:
    d = await make_daemon()
    msgs = list(scenario("reach-in", rate_hz=60, duration_s=0.1, packed=True))
    async with (
        StubClient(port=d.port, name="hl2", role="operator") as op,
        StubClient(port=d.port, name="new", encoding=encoding) as new,
        StubClient(port=d.port, name="old", encoding=encoding, version="1.5") as old,
    ):
        assert new.minor >= 6 and old.minor == 5
        s_new, s_old = await new.subscribe("hmd"), await old.subscribe("hmd")
        for m in msgs:
            await op.send(m)
        last = msgs[-1]
        got_new = await s_new.next()
        while got_new["stamp"] != last["stamp"]:
            got_new = await s_new.next()
        got_old = await s_old.next()
        while got_old["stamp"] != last["stamp"]:
            got_old = await s_old.next()
    assert got_new["right"]["packed"] == last["right"]["packed"]  # forwarded as it came
    assert got_new["right"].get("joints") is None and got_old["right"].get("packed") is None
    joints = got_old["right"]["joints"]
    assert set(joints) == set(HAND_JOINTS)
    truth = unpack_hand(last["right"]["packed"])
    for name, j in joints.items():
        p, q, r = truth[name]
        assert j["position"] == pytest.approx(p, abs=1e-12)
        assert j["orientation"] == pytest.approx(q, abs=1e-12)
        assert j["radius"] == pytest.approx(r, abs=1e-12)
    assert d.hub.published["hmd"] >= len(msgs)


async def test_a_bad_packed_hand_gets_a_typed_error_and_changes_nothing(
    make_daemon: MakeDaemon,
) -> None:
    d = await make_daemon()
    good = next(iter(scenario("standing", packed=True)))
    bad = {**good, "stamp": 99.0, "right": {"packed": _bad(_with(7, 0.5))}}
    async with StubClient(port=d.port, name="hl2", role="operator") as op:
        await op.send(good)
        await op.ping()
        before = d.frames.get("W", "H").T
        await op.send(bad)
        pong = await op.ping()  # still served
        assert pong["type"] == "pong"
        errors = [m for m in op.errors if m.get("code") == "invalid_message"]
        assert errors and "radius" in errors[-1]["message"]
        assert np.array_equal(d.frames.get("W", "H").T, before)
