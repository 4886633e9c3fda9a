"""clients/unity_stub: Unity <-> right-handed conversions, scripted operators, its CLI."""

from __future__ import annotations

import math

import numpy as np
import pytest

from clients.unity_stub import unity
from clients.unity_stub.cli import format_status, patient_in_w
from clients.unity_stub.cli import main as stub_main
from clients.unity_stub.scenarios import JOINTS, SCENARIOS, scenario
from protocol.codec import decode_client
from protocol.common import HAND_JOINTS
from protocol.messages import HmdPose
from server import transforms as tf
from server.simworld import SimWorld

rng = np.random.default_rng(2404)


def random_quat() -> tuple[float, float, float, float]:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


# Test vectors: the spec's table (hmd-and-protocol sheet, section 2.3), applied to p = (1, 2, 3)
# and q = (0.1, 0.2, 0.3, w).
W = math.sqrt(1 - 0.01 - 0.04 - 0.09)
Q = (0.1, 0.2, 0.3, W)


def test_spec_vectors_unity_to_openxr() -> None:
    assert unity.unity_to_wire_position((1.0, 2.0, 3.0)) == (1.0, 2.0, -3.0)
    assert unity.unity_to_wire_rotation(Q) == (-0.1, -0.2, 0.3, W)


def test_spec_vectors_unity_to_ros_flu_and_back() -> None:
    assert unity.unity_to_flu_position((1.0, 2.0, 3.0)) == (3.0, -1.0, 2.0)
    assert unity.unity_to_flu_rotation(Q) == (-0.3, 0.1, -0.2, W)
    assert unity.flu_to_unity_position((3.0, -1.0, 2.0)) == (1.0, 2.0, 3.0)
    back = unity.flu_to_unity_rotation((-0.3, 0.1, -0.2, W))
    assert back == pytest.approx(Q)


@pytest.mark.parametrize(
    ("pos", "rot", "M"),
    [
        (unity.unity_to_wire_position, unity.unity_to_wire_rotation, np.diag([1.0, 1.0, -1.0])),
        (
            unity.unity_to_flu_position,
            unity.unity_to_flu_rotation,
            np.array([[0.0, 0, 1], [-1, 0, 0], [0, 1, 0]]),
        ),
    ],
    ids=["openxr", "flu"],
)
def test_rotating_then_mapping_equals_mapping_both(pos, rot, M) -> None:  # type: ignore[no-untyped-def]
    """A rotation R in Unity's basis becomes M R M^-1: check on 500 random poses."""
    for _ in range(500):
        q = random_quat()
        v = tuple(rng.uniform(-1, 1, 3))
        R = tf.quat_to_matrix(q)
        mapped_then_rotated = tf.quat_to_matrix(rot(q)) @ np.array(pos(v))
        rotated_then_mapped = np.array(pos(tuple(R @ np.array(v))))
        np.testing.assert_allclose(mapped_then_rotated, rotated_then_mapped, atol=1e-12)
        np.testing.assert_allclose(tf.quat_to_matrix(rot(q)), M @ R @ M.T, atol=1e-12)


def test_permuting_a_quaternion_like_a_vector_is_wrong() -> None:
    q = random_quat()
    naive = (q[2], -q[0], q[1], q[3])  # the mistake the spec warns about
    right = unity.unity_to_flu_rotation(q)
    assert not np.allclose(tf.quat_to_matrix(naive), tf.quat_to_matrix(right))


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_scenarios_are_valid_hmd_pose_messages(name: str) -> None:
    import json

    msgs = list(scenario(name, rate_hz=60, duration_s=1.0))
    assert len(msgs) == 61
    assert msgs[1]["stamp"] - msgs[0]["stamp"] == pytest.approx(1 / 60)
    for m in msgs[::10]:
        parsed = decode_client(json.dumps(m).encode())
        assert isinstance(parsed, HmdPose) and parsed.head.frame == "W"
        assert parsed.left is not None and parsed.right is not None
        assert set(parsed.left.joints) == set(HAND_JOINTS) == set(JOINTS)
    with pytest.raises(ValueError, match="unknown scenario"):
        next(scenario("moonwalk"))


def test_reach_in_brings_the_right_hand_to_the_patient() -> None:
    target = (0.1, -0.6, -0.9)
    msgs = list(scenario("reach-in", rate_hz=10, duration_s=4.0, patient_in_w=target))
    d = [math.dist(m["right"]["joints"]["wrist"]["position"], target) for m in msgs]
    assert min(d) < 0.25 and d[0] > 0.5  # reaches in from beside the patient, and back
    assert d[-1] > 0.5


def test_patient_in_w_from_ground_truth() -> None:
    w = SimWorld.default()
    edges = [
        {
            "parent": p,
            "child": c,
            "pose": dict(zip(("position", "orientation"), tf.to_pos_quat(T), strict=True)),
        }
        for p, c, T in w.truth_edges()
    ]
    got = patient_in_w({"edges": edges})
    want = (tf.invert(w.T_N_W) @ w.T_N_O_head @ w.T_O_head_MRI)[:3, 3]
    assert got is not None
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_status_is_readable() -> None:
    text = format_status(
        {
            "server_version": "0.1.0",
            "protocol_version": "1.3",
            "uptime_s": 12.3,
            "simulated": True,
            "devices": [
                {"name": "ndi", "ok": True, "simulated": True, "state": "tracking", "rate_hz": 60.0}
            ],
            "clients": [
                {"client": "hl2", "role": "operator", "lease": True, "address": "127.0.0.1:5"}
            ],
        }
    )
    assert "tracking" in text and "[lease]" in text and "simulated" in text


def test_cli_reports_an_unreachable_daemon(capsys: pytest.CaptureFixture[str]) -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert stub_main(["--port", str(port), "status"]) == 1
    assert "cannot reach ramsd" in capsys.readouterr().err
