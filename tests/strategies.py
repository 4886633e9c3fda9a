"""Hypothesis strategies for every protocol model, derived from the pydantic field definitions.

(hypothesis's own ``from_type`` does not honour pydantic constraints on optional fields.)
"""

from __future__ import annotations

import enum
import math
import types
import typing
from typing import Any

import annotated_types as at
from hypothesis import strategies as st
from pydantic import BaseModel
from pydantic.fields import FieldInfo

from protocol import common, planning

FINITE = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


@st.composite
def unit_quaternions(draw: st.DrawFn) -> tuple[float, float, float, float]:
    v = [draw(st.floats(-1, 1)) for _ in range(4)]
    n = math.sqrt(sum(x * x for x in v))
    if n < 1e-3:
        return (0.0, 0.0, 0.0, 1.0)
    return (v[0] / n, v[1] / n, v[2] / n, v[3] / n)


@st.composite
def packed_hands(draw: st.DrawFn) -> str:
    """A valid packed hand: some joints tracked (finite rows), the others untracked (NaN)."""
    pos = st.tuples(*[st.floats(-10.0, 10.0, width=32)] * 3)
    rows = draw(
        st.dictionaries(
            st.sampled_from(common.HAND_JOINTS),
            st.tuples(pos, unit_quaternions(), st.floats(0.0, common._RADIUS_MAX, width=32)),
            max_size=len(common.HAND_JOINTS),
        )
    )
    return common.pack_hand(rows)


def hands() -> st.SearchStrategy[common.Hand]:
    """A hand in either form (exactly one of ``joints`` and ``packed``)."""
    joints = st.dictionaries(
        st.sampled_from(common.HAND_JOINTS), model_strategy(common.HandJoint), max_size=3
    )
    return st.one_of(
        joints.map(lambda j: common.Hand.model_validate({"joints": j})),
        packed_hands().map(lambda p: common.Hand.model_validate({"packed": p})),
    )


@st.composite
def motions(draw: st.DrawFn) -> dict[str, Any]:
    """A consistent compact motion (1.13): increasing times, one entry per sample everywhere."""
    n = draw(st.integers(2, 3))
    t = [draw(st.floats(0.0, 10.0))]
    for _ in range(n - 1):
        t.append(t[-1] + draw(st.floats(1e-3, 1.0)))
    pose = st.builds(lambda p, q: (*p, *q), st.tuples(FINITE, FINITE, FINITE), unit_quaternions())
    return {
        "t": t,
        "q": draw(st.lists(st.tuples(*[FINITE] * 7), min_size=n, max_size=n)),
        "tcp": draw(st.lists(pose, min_size=n, max_size=n)),
        "links": draw(
            st.lists(
                st.lists(pose, min_size=planning.LINKS, max_size=planning.LINKS),
                min_size=n,
                max_size=n,
            )
        ),
    }


def trajectory_previews() -> st.SearchStrategy[BaseModel]:
    """A preview with its motion in one form: exactly one of ``motion`` and ``samples``."""
    fields = {
        name: strategy(f.annotation, f.metadata)
        for name, f in planning.TrajectoryPreview.model_fields.items()
        if name not in ("motion", "samples")
    }
    samples = st.lists(model_strategy(planning.PreviewSample), min_size=1, max_size=2)
    form = st.one_of(motions().map(lambda m: {"motion": m}), samples.map(lambda s: {"samples": s}))
    return st.builds(
        lambda d, f: planning.TrajectoryPreview.model_validate({**d, **f}),
        st.fixed_dictionaries(fields),
        form,
    )


def _bounds(metadata: list[Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for m in metadata:
        for attr in ("ge", "gt", "le", "lt", "min_length", "max_length", "pattern"):
            v = getattr(m, attr, None)
            if v is not None:
                out[attr] = v
        if isinstance(m, at.Interval):
            for attr in ("ge", "gt", "le", "lt"):
                if getattr(m, attr) is not None:
                    out[attr] = getattr(m, attr)
    return out


def _is_quaternion(metadata: list[Any]) -> bool:
    return any(getattr(m, "func", None) is common._unit_quaternion for m in metadata)


def strategy(tp: Any, metadata: list[Any] | None = None) -> st.SearchStrategy[Any]:
    metadata = list(metadata or [])
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        base, *extra = typing.get_args(tp)
        flat: list[Any] = []
        for e in extra:
            flat.extend(e.metadata if isinstance(e, FieldInfo) else [e])
        return strategy(base, metadata + flat)
    if tp is type(None):
        return st.none()
    if _is_quaternion(metadata):
        return unit_quaternions()
    if any(getattr(m, "func", None) is common._check_packed for m in metadata):
        return packed_hands()
    if tp is common.Hand:
        return hands()
    b = _bounds(metadata)
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return model_strategy(tp)
    if origin is typing.Literal:
        return st.sampled_from(typing.get_args(tp))
    if origin in (typing.Union, types.UnionType):
        return st.one_of([strategy(a, metadata) for a in typing.get_args(tp)])
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return st.sampled_from(list(tp))
    if tp is bool:
        return st.booleans()
    if tp is bytes:
        return st.binary(max_size=64)
    if tp is int:
        lo = b.get("ge", (b["gt"] + 1) if "gt" in b else -(2**31))
        hi = b.get("le", (b["lt"] - 1) if "lt" in b else 2**31)
        return st.integers(min_value=lo, max_value=min(hi, 2**40))
    if tp is float:
        lo = b.get("ge", b.get("gt", -1e6))
        hi = b.get("le", b.get("lt", 1e6))
        return st.floats(
            min_value=lo,
            max_value=hi,
            exclude_min="gt" in b,
            exclude_max="lt" in b,
            allow_nan=False,
            allow_infinity=False,
        )
    if tp is str:
        if "pattern" in b:
            return st.from_regex(b["pattern"], fullmatch=True).filter(
                lambda s: b.get("min_length", 0) <= len(s) <= b.get("max_length", 64)
            )
        return st.text(min_size=b.get("min_length", 0), max_size=min(b.get("max_length", 40), 40))
    if origin is tuple:
        return st.tuples(*(strategy(a) for a in typing.get_args(tp)))
    if origin is list:
        (item,) = typing.get_args(tp)
        return st.lists(
            strategy(item), min_size=b.get("min_length", 0), max_size=min(b.get("max_length", 3), 3)
        )
    if origin is dict:
        k, v = typing.get_args(tp)
        return st.dictionaries(strategy(k), strategy(v), max_size=3)
    raise NotImplementedError(f"no strategy for {tp!r}")


def model_strategy(model: type[BaseModel]) -> st.SearchStrategy[BaseModel]:
    # models whose fields constrain each other
    if model is planning.PreviewMotion:
        return motions().map(planning.PreviewMotion.model_validate)
    if model is planning.TrajectoryPreview:
        return trajectory_previews()
    fields = {name: strategy(f.annotation, f.metadata) for name, f in model.model_fields.items()}
    return st.fixed_dictionaries(fields).map(lambda d: model.model_validate(d))
