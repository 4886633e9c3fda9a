"""Instrument models with their tool centre point (TCP), and simple meshes to display them.

Frames (right-handed, metres):

- Figure-8 TMS coil, TCP = coil centre (the SimNIBS convention): origin at the centre of the
  winding plane, +z out of the coil bottom (into the head when placed), +y along the handle,
  x = y x z across the two wings. The casing bottom is ``shell_thickness`` below the winding
  plane along +z, so a coil placed with its centre ``shell_thickness + hair`` off the scalp
  rests on the hair.
- Drill / cement injector, TCP = the bit tip: +z along the bit, out of the tool (into the bone
  when placed); the body extends along -z behind the bit.

``T_flange_tcp`` is the mount: the TCP in the robot's flange frame (from the holder's CAD or a
calibration). The defaults are illustrative, not a particular product's figures: set them in
the configuration from the coil's and holder's datasheets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import trimesh
from numpy.typing import NDArray

from server.navigation.errors import InvalidInput
from server.navigation.mesh import Mesh, make_mesh
from server.transforms import InvalidTransform, translation, validate


def _frozen(T: NDArray[np.float64]) -> NDArray[np.float64]:
    T.setflags(write=False)
    return T


def _check(model: object, lengths: dict[str, float], T: NDArray[np.float64]) -> None:
    bad = {k: v for k, v in lengths.items() if not (math.isfinite(v) and v >= 0.0)}
    if bad:
        raise InvalidInput(f"{type(model).__name__}: lengths must be finite and >= 0, got {bad}")
    try:
        T_ok = validate(T, "T_flange_tcp")
    except InvalidTransform as exc:
        raise InvalidInput(f"{type(model).__name__}: {exc}") from None
    T_ok = T_ok.copy()
    T_ok.setflags(write=False)
    object.__setattr__(model, "T_flange_tcp", T_ok)


@dataclass(frozen=True, eq=False)  # eq=False: an array field has no boolean ==
class Figure8Coil:
    name: str = "figure-8 coil (generic, 70 mm wings)"
    wing_outer_radius: float = 0.045  # metres, casing of one wing
    wing_separation: float = 0.090  # between the wing centres, along x
    casing_thickness: float = 0.014  # casing height along z
    shell_thickness: float = 0.004  # winding plane to casing bottom (the coil's own offset)
    handle_length: float = 0.180  # along +y from the casing
    handle_radius: float = 0.018
    T_flange_tcp: NDArray[np.float64] = field(
        default_factory=lambda: _frozen(translation(0.0, 0.0, 0.120))
    )

    def __post_init__(self) -> None:
        lengths = {
            k: getattr(self, k)
            for k in (
                "wing_outer_radius",
                "wing_separation",
                "casing_thickness",
                "shell_thickness",
                "handle_length",
                "handle_radius",
            )
        }
        _check(self, lengths, self.T_flange_tcp)


@dataclass(frozen=True, eq=False)
class DrillInjector:
    name: str = "drill / cement injector (generic)"
    bit_length: float = 0.120  # metres, exposed bit / cannula ahead of the body
    bit_radius: float = 0.0020
    body_length: float = 0.160
    body_radius: float = 0.022
    T_flange_tcp: NDArray[np.float64] = field(
        default_factory=lambda: _frozen(translation(0.0, 0.0, 0.280))
    )

    def __post_init__(self) -> None:
        lengths = {
            k: getattr(self, k) for k in ("bit_length", "bit_radius", "body_length", "body_radius")
        }
        _check(self, lengths, self.T_flange_tcp)


def _part(mesh: trimesh.Trimesh, T: NDArray[np.float64]) -> trimesh.Trimesh:
    mesh.apply_transform(T)
    return mesh


def _join(parts: list[trimesh.Trimesh], name: str) -> Mesh:
    vertices, faces, offset = [], [], 0
    for part in parts:
        vertices.append(np.asarray(part.vertices))
        faces.append(np.asarray(part.faces) + offset)
        offset += len(part.vertices)
    return make_mesh(np.vstack(vertices), np.vstack(faces), name, frame="tool_tcp")


def coil_mesh(coil: Figure8Coil | None = None, sections: int = 48) -> Mesh:
    """Display mesh of the coil in its TCP frame: two wing discs and a handle."""
    c = coil or Figure8Coil()
    z_mid = c.shell_thickness - c.casing_thickness / 2.0  # casing bottom at z = +shell
    parts = [
        _part(
            trimesh.creation.cylinder(c.wing_outer_radius, c.casing_thickness, sections=sections),
            translation(sx * c.wing_separation / 2.0, 0.0, z_mid),
        )
        for sx in (-1.0, 1.0)
    ]
    handle = trimesh.creation.cylinder(c.handle_radius, c.handle_length, sections=sections // 2)
    rot_x = trimesh.transformations.rotation_matrix(np.pi / 2.0, (1.0, 0.0, 0.0))
    start = c.wing_outer_radius * 0.6
    z_handle = c.shell_thickness - c.handle_radius  # flush with the casing bottom, never below
    parts.append(_part(handle, translation(0.0, start + c.handle_length / 2.0, z_handle) @ rot_x))
    return _join(parts, c.name)


def drill_mesh(drill: DrillInjector | None = None, sections: int = 32) -> Mesh:
    """Display mesh of the drill in its TCP frame: the bit ahead (z <= 0), the body behind it."""
    d = drill or DrillInjector()
    bit = trimesh.creation.cylinder(d.bit_radius, d.bit_length, sections=sections)
    body = trimesh.creation.cylinder(d.body_radius, d.body_length, sections=sections)
    parts = [
        _part(bit, translation(0.0, 0.0, -d.bit_length / 2.0)),
        _part(body, translation(0.0, 0.0, -d.bit_length - d.body_length / 2.0)),
    ]
    return _join(parts, d.name)


def instrument_mesh(instrument: Figure8Coil | DrillInjector) -> Mesh:
    """The display mesh of ``instrument`` in its TCP frame (``tool_tcp``, metres)."""
    if isinstance(instrument, Figure8Coil):
        return coil_mesh(instrument)
    return drill_mesh(instrument)
