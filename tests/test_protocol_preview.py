"""The compact trajectory preview (protocol 1.13) and the form older clients still get.

A preview carries the motion sampled in time: per instant the joints, the TCP and nine link poses
for a ghost robot. Before 1.13 each instant was one object holding eleven pose objects (some 500
objects in a typical preview; the daemon's loop paid about 1 ms to receive one from its planning
worker, the headset most of a millisecond to decode it). From 1.13 ``motion`` holds one list per
quantity and a pose is seven numbers. A session speaking an older minor gets ``samples``.
"""

from __future__ import annotations

import json
import math
import pickle
from typing import Any

import numpy as np
import pytest
from pydantic import BaseModel, ValidationError

from clients.unity_stub import planning as stub_planning
from protocol import codec
from protocol.messages import SERVER_ADAPTER, shaped_for
from protocol.planning import PreviewMotion, TrajectoryPreview, preview_before_1_13
from server import transforms as tf
from server.services.planning import _pose7

N = 5


def pose7(rng: np.random.Generator) -> list[float]:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return [*rng.uniform(-1.0, 1.0, size=3).tolist(), *q.tolist()]


def motion(rng: np.random.Generator, n: int = N) -> dict[str, Any]:
    return {
        "t": [0.1 * i for i in range(n)],
        "q": [rng.uniform(-1.0, 1.0, size=7).tolist() for _ in range(n)],
        "tcp": [pose7(rng) for _ in range(n)],
        "links": [[pose7(rng) for _ in range(9)] for _ in range(n)],
    }


def preview(**fields: Any) -> dict[str, Any]:
    zeros = [0.0] * 7
    pa = {"p": [0.5, 0.0, 0.3], "q": [0.0, 0.0, 0.0, 1.0]}
    return {
        "type": "trajectory_preview",
        "plan_id": "ab12",
        "lease_generation": 1,
        "procedure": "tms",
        "planner": "RRTConnect",
        "duration_s": 0.4,
        "speed_factor": 0.2,
        "start": zeros,
        "goal": zeros,
        "target": pa,
        "pre_placement": pa,
        "approach_offset_m": 0.05,
        "approach_start_s": 0.2,
        "waypoints": [],
        **fields,
    }


def test_a_compact_preview_decodes_from_json_and_msgpack_to_the_same_numbers() -> None:
    m = motion(np.random.default_rng(1))
    msg = TrajectoryPreview.model_validate(preview(motion=m))
    assert msg.motion is not None and msg.samples is None
    for enc in ("json", "msgpack"):
        back = codec.decode_server(codec.encode(msg, enc), enc)
        assert isinstance(back, TrajectoryPreview) and back.motion is not None
        assert back.motion.links[3][8] == tuple(m["links"][3][8])
        assert back.motion.t == m["t"]
    assert "samples" not in json.loads(codec.encode(msg))  # one form on the wire


@pytest.mark.parametrize(
    "change, why",
    [
        (lambda m: m["q"].pop(), "one entry per sample"),
        (lambda m: m["links"][2].pop(), "links[2] has 8 poses"),
        (lambda m: m["t"].reverse(), "increase"),
        (lambda m: m["t"].__setitem__(0, -0.1), "start at 0"),
        (lambda m: m["tcp"][1].__setitem__(6, 3.0), "quaternion has norm"),
        (lambda m: m["tcp"][1].pop(), "tcp.1"),
        (lambda m: m["q"][0].__setitem__(0, "0.1"), "q.0.0"),
        (lambda m: m["t"].__setitem__(1, math.inf), "t.1"),
    ],
)
def test_an_inconsistent_motion_is_refused_with_the_reason(change: Any, why: str) -> None:
    m = motion(np.random.default_rng(2))
    change(m)
    with pytest.raises(ValidationError) as e:
        PreviewMotion.model_validate(m)
    assert why in str(e.value)


def test_a_preview_has_exactly_one_form_of_the_motion() -> None:
    m = motion(np.random.default_rng(3))
    old = preview_before_1_13(TrajectoryPreview.model_validate(preview(motion=m)))
    samples = old.model_dump()["samples"]
    for fields in ({}, {"motion": m, "samples": samples}):
        with pytest.raises(ValidationError, match="exactly one of 'motion'"):
            SERVER_ADAPTER.validate_python(preview(**fields))


def test_older_sessions_get_the_same_motion_one_object_per_sample() -> None:
    m = motion(np.random.default_rng(4))
    new = TrajectoryPreview.model_validate(preview(motion=m))
    assert shaped_for(new, 13) is new
    old = shaped_for(new, 12)
    assert isinstance(old, TrajectoryPreview) and old.motion is None and old.samples is not None
    # what a 1.12 client decodes: valid, and the same numbers at every instant
    wire = json.loads(codec.encode(old))
    assert "motion" not in wire
    again = TrajectoryPreview.model_validate(wire)
    assert again.samples is not None and len(again.samples) == N
    for i, s in enumerate(again.samples):
        assert s.t == m["t"][i] and s.q == tuple(m["q"][i])
        assert (*s.tcp.p, *s.tcp.q) == pytest.approx(m["tcp"][i], abs=1e-15)
        assert len(s.links) == 9
        assert (*s.links[8].p, *s.links[8].q) == pytest.approx(m["links"][i][8], abs=1e-15)
    # the stub reads both forms the same way
    assert stub_planning.samples(json.loads(codec.encode(new))) == stub_planning.samples(wire)


def test_the_compact_preview_crosses_a_process_boundary_as_few_objects() -> None:
    """What made the daemon's loop wait: the planning worker's preview is unpickled in the pool's
    driver thread, holding the GIL. The compact form is a handful of lists, not 500 models."""
    rng = np.random.default_rng(5)
    m = motion(rng, 40)
    new = TrajectoryPreview.model_validate(preview(motion=m))
    old = preview_before_1_13(new)
    assert pickle.loads(pickle.dumps(new)) == new

    def models(obj: Any) -> int:
        if isinstance(obj, list | tuple):
            return sum(models(o) for o in obj)
        if isinstance(obj, BaseModel):
            return 1 + sum(models(getattr(obj, k)) for k in type(obj).model_fields)
        return 0

    assert models(new) <= 10
    assert models(old) > 40 * 11


def test_pose7_is_position_then_the_quaternion_x_y_z_w() -> None:
    T = tf.from_pos_quat([0.1, 0.2, 0.3], [0.0, 0.0, math.sin(0.25), math.cos(0.25)])
    p, q = tf.to_pos_quat(T)
    np.testing.assert_allclose(_pose7(np.stack([T, T]))[1], [*p, *q], atol=1e-15)
