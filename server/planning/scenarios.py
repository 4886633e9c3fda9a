"""Fixed planning scenarios: a TMS session (head in front of the robot) and a femoroplasty session
(femur on the table), with the operator standing at one of three positions. Used by the tests and
by ``bench/planning_bench.py``; the poses are plausible, not measured in a lab.

Anatomy: the navigation package's built-in meshes (``load_builtin`` in
``server.navigation.loaders`` or ``server.navigation.anatomy``) when importable, re-centred on
their centroid (the head: the MNI scalp, anterior turned to +x, away from the robot; the femur:
OpenSim frame, shaft along x, lateral up), else an ellipsoid head (semi-axes 0.095 x 0.075 x
0.11 m) and a cylinder femur (r 0.015 m, 0.42 m long). ``anatomy_source`` says which; tests pass
``builtin=False`` for exact stand-ins. Targets are snapped to the mesh surface either way.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np
from numpy.typing import NDArray

from server import transforms as tf
from server.planning.approach import cartesian_approach
from server.planning.errors import PlanningError
from server.planning.ik import flange_target, solve_ik
from server.planning.placement import PlacementConfig, pre_placement_pose
from server.planning.primitives import cylinder_mesh, ellipsoid_mesh
from server.planning.robot import Kinematics, planning_limits
from server.planning.scene import CollisionScene
from server.planning.scene_spec import (
    Instrument,
    Mesh,
    OperatorShape,
    SceneSpec,
    Shape,
    drill_injector,
    tms_coil,
)

Array = NDArray[np.float64]

HEAD_CENTRE: Final = np.array([0.55, 0.0, 0.30])
HEAD_SEMI_AXES: Final = np.array([0.095, 0.075, 0.11])
FEMUR_CENTRE: Final = np.array([0.55, -0.05, 0.16])
FEMUR_RADIUS: Final = 0.015
FEMUR_LENGTH: Final = 0.42
# Anatomy collision model, chosen by measurement (bench/planning_bench.py, README): the head's
# reduced convex hull is cheaper per check than its mesh (MNI scalp: about 20 vs 390-450 us; the
# stand-in ellipsoid: 1.5-2x), never misses a mesh collision (padded), and the scalp is convex
# where coils go; the femur keeps its triangles (its hull blocks the drill's approach).
TMS_ANATOMY_MODEL: Final = "hull"
FEMUR_ANATOMY_MODEL: Final = "mesh"
Q_HOME: Final = np.array([0.0, 0.35, 0.0, -1.3, 0.0, 1.0, 0.0])
OPERATOR_POSITIONS: Final[dict[str, tuple[float, float]]] = {
    "left": (0.55, -0.65),
    "right": (0.55, 0.65),
    "far": (1.10, 0.0),
}


_ROT_HEAD: Final = tf.rot_axis([0.0, 0.0, 1.0], -np.pi / 2)  # MNI anterior (+y) -> base +x
_ROT_FEMUR: Final = tf.rot_axis([0.0, 0.0, 1.0], np.pi / 2)  # shaft (+y) -> -x, lateral (z) up


def _builtin(name: str) -> tuple[Array, NDArray[np.int64]] | None:
    for module in ("server.navigation.loaders", "server.navigation.anatomy"):
        try:
            mesh = importlib.import_module(module).load_builtin(name)
            v = np.asarray(mesh.vertices, dtype=np.float64)
            f = np.asarray(mesh.faces, dtype=np.int64)
        except (ImportError, AttributeError, FileNotFoundError, ValueError):
            continue
        v = v - v.mean(axis=0)
        if np.abs(v).max() > 5.0:  # millimetres
            v = v * 1e-3
        return v, f
    return None


def anatomy_source(name: Literal["head", "femur"]) -> str:
    return "built-in mesh" if _builtin(name) is not None else "stand-in primitive"


def head_mesh(builtin: bool = True) -> Mesh:
    real = _builtin("head") if builtin else None
    if real is not None:
        return Mesh("head", real[0], real[1], tf.translation(*HEAD_CENTRE) @ _ROT_HEAD)
    v, f = ellipsoid_mesh(tuple(HEAD_SEMI_AXES))
    return Mesh("head", v, f, tf.translation(*HEAD_CENTRE))


def femur_mesh(builtin: bool = True) -> Mesh:
    real = _builtin("femur") if builtin else None
    if real is not None:
        return Mesh("femur", real[0], real[1], tf.translation(*FEMUR_CENTRE) @ _ROT_FEMUR)
    v, f = cylinder_mesh(FEMUR_RADIUS, FEMUR_LENGTH)
    # the femur lies along the base x axis
    T = tf.translation(*FEMUR_CENTRE) @ tf.rot_axis([0.0, 1.0, 0.0], np.pi / 2)
    return Mesh("femur", v, f, T)


def surface_point(
    mesh: Mesh, origin: Array, direction: Array, patch: float = 0.03
) -> tuple[Array, Array]:
    """Where the ray from ``origin`` (inside the mesh) along ``direction`` leaves the surface, to
    the nearest vertex (the farthest vertex within 3 degrees of the ray, or the one closest to it
    in direction on a coarse mesh), and the outward normal of the plane fitted to the vertices
    within ``patch`` metres of it (the contact plane of a coil, not one triangle's normal; the
    navigation module computes the clinical one), both in the base frame."""
    T = mesh.T_base_mesh
    v = mesh.vertices @ T[:3, :3].T + T[:3, 3]
    rel = v - origin
    dist = np.linalg.norm(rel, axis=1)
    d = direction / np.linalg.norm(direction)
    cos = (rel @ d) / np.maximum(dist, 1e-12)
    near = cos >= min(np.cos(np.deg2rad(3.0)), cos.max() - 1e-9)
    i = int(np.flatnonzero(near)[np.argmax(dist[near])])
    nb = v[np.linalg.norm(v - v[i], axis=1) <= patch]
    if nb.shape[0] < 3:
        nb = v[np.argsort(np.linalg.norm(v - v[i], axis=1))[:8]]
    _, _, vt = np.linalg.svd(nb - nb.mean(axis=0))
    n = vt[2]  # least-variance direction of the patch
    if n @ rel[i] < 0:  # outward: away from the origin inside
        n = -n
    return v[i], n


def table(top: float) -> Shape:
    return Shape("table", "box", (1.2, 0.7, 0.04), tf.translation(0.95, 0.0, top - 0.02))


def operator_at(position: str) -> tuple[OperatorShape, ...]:
    """Torso, head and both arms of a standing operator facing the patient; the right hand rests
    0.4 m short of the head's centre, above the table, the left arm hangs."""
    x, y = OPERATOR_POSITIONS[position]
    base = np.array([x, y, 0.0])
    toward = np.array([HEAD_CENTRE[0] - x, HEAD_CENTRE[1] - y, 0.0])
    reach = float(np.linalg.norm(toward))
    toward /= reach
    side = np.cross([0.0, 0.0, 1.0], toward)
    shoulder_l = base + np.array([0, 0, 0.75]) + 0.2 * side
    shoulder_r = base + np.array([0, 0, 0.75]) - 0.2 * side
    hand = base + (reach - 0.4) * toward - 0.2 * side + np.array([0, 0, 0.45])
    elbow = 0.5 * (shoulder_r + hand) - np.array([0, 0, 0.12])
    return (
        OperatorShape.capsule(base - np.array([0, 0, 0.7]), base + np.array([0, 0, 0.65]), 0.17),
        OperatorShape.sphere(base + np.array([0, 0, 1.0]), 0.12),
        OperatorShape.capsule(shoulder_r, elbow, 0.055),
        OperatorShape.capsule(elbow, hand, 0.045),
        OperatorShape.capsule(shoulder_l, shoulder_l - np.array([0, 0, 0.55]), 0.05),
    )


def tms_spec(model: Literal["mesh", "hull"] = TMS_ANATOMY_MODEL, builtin: bool = True) -> SceneSpec:
    return SceneSpec(
        instrument=tms_coil(), anatomy=head_mesh(builtin), anatomy_model=model, table=table(0.12)
    )


def femur_spec(
    model: Literal["mesh", "hull"] = FEMUR_ANATOMY_MODEL, builtin: bool = True
) -> SceneSpec:
    return SceneSpec(
        instrument=drill_injector(),
        anatomy=femur_mesh(builtin),
        anatomy_model=model,
        table=table(0.14),
    )


def _frame(p: Array, z: Array, yaw: float) -> Array:
    ref = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.95 else np.array([1.0, 0.0, 0.0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    T = tf.from_rotation_translation(np.column_stack([x, np.cross(z, x), z]), p)
    return T @ tf.rot_axis([0.0, 0.0, 1.0], yaw)


@dataclass(frozen=True, eq=False)
class Target:
    name: str
    T_base_tcp: Array


def _feasible(scenes: list[CollisionScene], T: Array, offset: float) -> bool:
    """The final pose (instrument touching the anatomy) and the pre-placement pose both have a
    collision-free IK solution within the limits, and the straight approach between them is
    clear, with the operator at each of the positions. The approach is what rules out a drill
    entry on bone that slopes away from the tool axis: the bit's edge would enter the bone
    before the last ``contact_tolerance`` of the approach, at any arm configuration (a target
    a surgeon could not reach either, refused by the planner with ``approach_blocked``)."""
    lim = planning_limits()
    inst: Instrument | None = scenes[0].spec.instrument
    T_f = inst.T_flange_tcp if inst else None
    kin = Kinematics()
    step = PlacementConfig().approach_step
    try:
        for scene in scenes:
            scene.contact_allowed = True
            solve_ik(T, Q_HOME, lim, scene, T_f)
            scene.contact_allowed = False
            pre = solve_ik(pre_placement_pose(T, offset), Q_HOME, lim, scene, T_f)
            cartesian_approach(scene, kin, pre.q, flange_target(T, T_f), lim, step)
    except PlanningError:
        return False
    finally:
        for scene in scenes:
            scene.contact_allowed = False
    return True


def _scenes(spec: SceneSpec) -> list[CollisionScene]:
    out = []
    for position in OPERATOR_POSITIONS:
        scene = CollisionScene(spec)
        scene.set_operator(operator_at(position))
        out.append(scene)
    return out


def tms_targets(offset: float = 0.05, builtin: bool = True, stride: int = 1) -> list[Target]:
    """Scalp targets: polar angles 10 to 50 deg (10 deg steps) from the vertical through the
    head's centre x 8 azimuths, snapped to the mesh, coil axis along the inward normal. The
    coil's yaw about its axis is the first of 0, 45, ... 315 deg for which the final and the
    pre-placement poses have collision-free IK solutions with the operator at each of the three
    positions (a goal the operator's body blocks is not a planning problem; IK only, no path is
    planned here). ``stride``: every stride-th direction only (a quick suite)."""
    spec = tms_spec(builtin=builtin)
    assert spec.anatomy is not None
    scenes = _scenes(spec)
    out = []
    directions = [(p, a) for p in (10.0, 20.0, 30.0, 40.0, 50.0) for a in np.arange(0, 360, 45.0)]
    for polar, az in directions[::stride]:
        th, ph = np.deg2rad(polar), np.deg2rad(az)
        d = np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
        p, n = surface_point(spec.anatomy, HEAD_CENTRE, d)
        for yaw in np.deg2rad(np.arange(0.0, 360.0, 45.0)):
            T = _frame(p, -n, yaw)
            if _feasible(scenes, T, offset):
                out.append(Target(f"scalp_p{polar:.0f}_a{az:.0f}", T))
                break
    return out


def femur_targets(offset: float = 0.05, builtin: bool = True, stride: int = 1) -> list[Target]:
    """Drill entry points on the femur's upper surface toward its proximal end (3 positions along
    it x 3 angles around it, snapped to the mesh from the centroid of the bone's cross-section
    there), the drill axis along the inward normal tilted 0 or 20 deg along the femur; yaw as
    for ``tms_targets`` (0, 90, 180, 270 deg); ``stride`` as there."""
    spec = femur_spec(builtin=builtin)
    mesh = spec.anatomy
    assert mesh is not None
    v = mesh.vertices @ mesh.T_base_mesh[:3, :3].T + mesh.T_base_mesh[:3, 3]
    scenes = _scenes(spec)
    out = []
    sites = [
        (x, around, tilt)
        for x in (-0.12, -0.08, -0.04)
        for around in (-30.0, 15.0, 50.0)
        for tilt in (0.0, 20.0)
    ]
    for x, around, tilt in sites[::stride]:
        section = v[np.abs(v[:, 0] - (FEMUR_CENTRE[0] + x)) < 0.005]
        origin = section.mean(axis=0)
        a = np.deg2rad(around)
        p, n = surface_point(mesh, origin, np.array([0.0, np.sin(a), np.cos(a)]))
        axis = np.cross(-n, [1.0, 0.0, 0.0])
        z = tf.rot_axis((axis / np.linalg.norm(axis)).tolist(), np.deg2rad(tilt))[:3, :3] @ (-n)
        for yaw in np.deg2rad([0.0, 90.0, 180.0, 270.0]):
            T = _frame(p, z, yaw)
            if _feasible(scenes, T, offset):
                out.append(Target(f"femur_x{x * 100:+.0f}_r{around:.0f}_t{tilt:.0f}", T))
                break
    return out
