"""Plain, picklable description of a planning scene: shapes, instrument, anatomy, operator.

Everything here is frozen dataclasses of floats, tuples and numpy arrays, so a scene travels to a
worker process as it is. ``CollisionScene`` (scene.py) builds the collision model from it.

Frames: world shapes are posed in the robot base frame (``T_base_shape``); instrument shapes in the
flange frame; the tool centre point (TCP) of an instrument is ``T_flange_tcp``, its z axis is the
tool axis, pointing from the instrument into the target (the approach direction).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final, Literal

import numpy as np
from numpy.typing import NDArray

from server import transforms as tf

Array = NDArray[np.float64]
ShapeKind = Literal["sphere", "capsule", "box", "cylinder"]

_N_SIZE: Final[dict[str, int]] = {"sphere": 1, "capsule": 2, "box": 3, "cylinder": 2}


class InvalidScene(ValueError):
    """A scene description that cannot be built (bad size, pose, mesh or slot count)."""


def _pose(T: object, name: str) -> Array:
    try:
        return tf.validate(np.asarray(T, dtype=np.float64), name)
    except (tf.InvalidTransform, ValueError, TypeError) as e:
        raise InvalidScene(str(e)) from e


@dataclass(frozen=True, eq=False)
class Shape:
    """A primitive. size: sphere (r,), capsule (r, straight length), box (x, y, z full sides),
    cylinder (r, length); metres. Capsules and cylinders run along the local z axis."""

    name: str
    kind: ShapeKind
    size: tuple[float, ...]
    T: Array = field(default_factory=lambda: np.eye(4))  # pose in the parent frame

    def __post_init__(self) -> None:
        if self.kind not in _N_SIZE:
            raise InvalidScene(f"shape {self.name!r}: unknown kind {self.kind!r}")
        size = tuple(float(s) for s in self.size)
        if len(size) != _N_SIZE[self.kind] or not all(np.isfinite(size)):
            raise InvalidScene(f"shape {self.name!r}: {self.kind} needs {_N_SIZE[self.kind]} sizes")
        if any(s < 0 for s in size) or size[0] <= 0:
            raise InvalidScene(f"shape {self.name!r}: sizes must be positive, got {size}")
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "T", _pose(self.T, f"shape {self.name!r} pose"))


@dataclass(frozen=True, eq=False)
class Instrument:
    """A tool rigidly attached to the flange: its shapes (flange frame) and its TCP."""

    name: str
    shapes: tuple[Shape, ...]
    T_flange_tcp: Array

    def __post_init__(self) -> None:
        if not self.shapes:
            raise InvalidScene(f"instrument {self.name!r} has no shapes")
        object.__setattr__(self, "T_flange_tcp", _pose(self.T_flange_tcp, "T_flange_tcp"))


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh (vertices (N, 3) m in the mesh frame, faces (M, 3) int) posed in the base."""

    name: str
    vertices: Array
    faces: NDArray[np.int64]
    T_base_mesh: Array = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=np.float64)
        f = np.asarray(self.faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 4 or not np.all(np.isfinite(v)):
            raise InvalidScene(f"mesh {self.name!r}: vertices must be finite (N>=4, 3)")
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 4:
            raise InvalidScene(f"mesh {self.name!r}: faces must be (M>=4, 3)")
        if f.min() < 0 or f.max() >= v.shape[0]:
            raise InvalidScene(f"mesh {self.name!r}: face index out of range 0..{v.shape[0] - 1}")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "T_base_mesh", _pose(self.T_base_mesh, "T_base_mesh"))


@dataclass(frozen=True)
class Margins:
    """Security margins (m) per obstacle class: a pair closer than this counts as a collision."""

    operator: float = 0.05
    world: float = 0.01  # table and environment boxes
    anatomy: float = 0.005
    self_collision: float = 0.0
    contact_tolerance: float = 0.003  # instrument into the anatomy allowed at the final approach

    def __post_init__(self) -> None:
        for k, v in self.__dict__.items():
            if not (np.isfinite(v) and 0.0 <= v <= 0.5):
                raise InvalidScene(f"margin {k} must be in [0, 0.5] m, got {v}")


@dataclass(frozen=True, eq=False)
class SceneSpec:
    """The static part of a scene (the collision model is built once per distinct spec).

    ``anatomy_model``: "mesh" checks the triangles themselves (a BVH), "hull" their convex hull
    (see README: chosen by measurement). ``operator_capsules`` / ``operator_spheres``: slots
    reserved for the operator's body, filled every frame with ``CollisionScene.set_operator``.
    """

    instrument: Instrument | None = None
    anatomy: Mesh | None = None
    anatomy_model: Literal["mesh", "hull"] = "mesh"
    table: Shape | None = None
    boxes: tuple[Shape, ...] = ()
    margins: Margins = field(default_factory=Margins)
    operator_capsules: int = 10
    operator_spheres: int = 4

    def __post_init__(self) -> None:
        if self.anatomy_model not in ("mesh", "hull"):
            raise InvalidScene(
                f"anatomy_model must be 'mesh' or 'hull', not {self.anatomy_model!r}"
            )
        if not (0 <= self.operator_capsules <= 64 and 0 <= self.operator_spheres <= 64):
            raise InvalidScene("operator slots must be 0..64")
        names = [b.name for b in self.boxes] + ([self.table.name] if self.table else [])
        if len(set(names)) != len(names):
            raise InvalidScene(f"obstacle names must be unique, got {names}")


@dataclass(frozen=True, eq=False)
class OperatorShape:
    """One body part of the operator: a capsule (radius, straight length along z) or a sphere
    (length 0), posed in the robot base frame."""

    radius: float
    length: float
    T_base_shape: Array

    def __post_init__(self) -> None:
        # up to the avatar's conservative volume for a tall operator with a wide margin
        if not (np.isfinite(self.radius) and 0.0 < self.radius <= 2.0):
            raise InvalidScene(f"operator shape radius must be in (0, 2] m, got {self.radius}")
        if not (np.isfinite(self.length) and 0.0 <= self.length <= 4.0):
            raise InvalidScene(f"operator shape length must be in [0, 4] m, got {self.length}")
        object.__setattr__(self, "T_base_shape", _pose(self.T_base_shape, "operator shape pose"))

    @classmethod
    def capsule(cls, a: object, b: object, radius: float) -> OperatorShape:
        from server.planning.robot import segment_frame

        pa, pb = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        return cls(radius, float(np.linalg.norm(pb - pa)), segment_frame(pa, pb))

    @classmethod
    def sphere(cls, centre: object, radius: float) -> OperatorShape:
        return cls(radius, 0.0, tf.translation(*np.asarray(centre, dtype=np.float64)))


# --- instruments (parameters as data) --------------------------------------------------------


def tms_coil(
    wing_span: float = 0.18,
    wing_depth: float = 0.095,
    thickness: float = 0.025,
    stem_length: float = 0.09,
    stem_radius: float = 0.03,
) -> Instrument:
    """A figure-of-eight TMS coil on a stem: the coil's scalp face is the TCP, 0.09 + 0.025 m
    past the flange by default; the tool axis (TCP z) is the flange z axis."""
    stem = Shape(
        "coil_stem", "cylinder", (stem_radius, stem_length), tf.translation(0, 0, stem_length / 2)
    )
    body = Shape(
        "coil_body",
        "box",
        (wing_span, wing_depth, thickness),
        tf.translation(0, 0, stem_length + thickness / 2),
    )
    return Instrument("tms_coil", (stem, body), tf.translation(0, 0, stem_length + thickness))


def drill_injector(
    body_length: float = 0.16,
    body_radius: float = 0.03,
    bit_length: float = 0.06,
    bit_radius: float = 0.002,
) -> Instrument:
    """A drill/injector: a cylindrical body on the flange and a thin bit; TCP at the bit's tip."""
    body = Shape(
        "drill_body", "cylinder", (body_radius, body_length), tf.translation(0, 0, body_length / 2)
    )
    bit = Shape(
        "drill_bit",
        "cylinder",
        (bit_radius, bit_length),
        tf.translation(0, 0, body_length + bit_length / 2),
    )
    return Instrument("drill_injector", (body, bit), tf.translation(0, 0, body_length + bit_length))
