"""The simulated world: in simulated mode, the one ground truth of the scene.

Every device simulator reads from and writes to it: the NDI simulator asks for the true marker
poses in the tracker frame, the iiwa simulator writes its joint positions (so the instrument marker
on the flange follows them), the HMD poses streamed by a client move the headset's marker, and the
clicker simulator may move the clicker. The ``sim`` topic exposes this truth so that a stub can
synthesise the headset's own measurements consistently and tests can measure true errors.

All poses are 4x4, metres, with the tracker frame ``N`` as the root. The default scene is a lab:
a table with the patient's head at its end, the iiwa on a stand beside it, a Polaris on a tripod
looking at the table, and an operator standing on the other side.

The patient's anatomy (the navigation meshes, in their image frame ``MRI``) lies on the table at
the patient's position: :data:`ANATOMY_IN_ROOM` places the head phantom supine (face up, the top
of the head towards the table's end, room +x) or, for the femoroplasty scene, the right femur
supine with its hip centre there. ``T_O_head_MRI`` (the true patient registration) follows from
the placement and the patient marker's pose, so a probe ray in the simulated world meets the true
surface where the same ray, mapped into ``MRI``, meets the mesh.

Thread-safe: an FRI simulator may run in its own thread.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from server import transforms as tf

Mat4 = np.ndarray
ForwardKinematics = Callable[[np.ndarray], np.ndarray]
"""``fk(q) -> T_robot_base_flange``; supplied by ``devices.iiwa`` when the robot is simulated."""

MARKER_ROLES = ("patient", "clicker", "tool", "hmd", "reference")
MARKER_FRAME = {
    "patient": "O_head",
    "clicker": "O_clicker",
    "tool": "O_tool",
    "hmd": "O_holo",
    "reference": "O_ref",
}


HEAD_CENTRE_IN_ROOM = (0.0, 0.0, 0.95)


def _supine(rx: tuple[float, ...], ry: tuple[float, ...], rz: tuple[float, ...]) -> Mat4:
    """The anatomy at the head's place on the table, its axes x, y, z along room ``rx, ry, rz``."""
    return tf.from_rotation_translation(np.column_stack([rx, ry, rz]), HEAD_CENTRE_IN_ROOM)


ANATOMY_IN_ROOM: dict[str, Mat4] = {
    # MNI RAS: right -> room +y, anterior -> room +z (face up), superior -> room +x
    "head": _supine((0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0)),
    # OpenSim right femur: anterior -> room +z, up the shaft -> room +x, lateral (right) -> +y
    "femur": _supine((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
}
"""``T_room_MRI`` of each simulated anatomy (room frame: z up, floor at 0)."""


def _room_scene() -> dict[str, Mat4]:
    """The default scene in a room frame R (z up, floor at z = 0), returned relative to N."""
    up = (0.0, 0.0, 1.0)
    head = np.array([0.0, 0.0, 0.95])  # patient's head centre, on the table's end
    R_tracker = tf.look_at(eye=(-1.1, -1.3, 1.9), target=head, up=up, forward_axis="-z")
    R_base = tf.translation(0.55, 0.35, 0.75) @ tf.rot_axis(up, np.pi)  # iiwa stand
    # The HMD's virtual world W: the app-start head pose, gravity-aligned, Y up, -Z forward
    # (right-handed OpenXR convention; the Unity side converts at the boundary).
    w_origin = np.array([-0.55, -0.45, 1.65])
    yaw = np.arctan2(head[1] - w_origin[1], head[0] - w_origin[0])
    fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    R_W = tf.from_rotation_translation(
        np.column_stack([np.cross(fwd, up), up, -fwd]),
        w_origin,
    )
    R_head_marker = tf.translation(0.0, 0.06, 1.08) @ tf.rot_axis((1, 0, 0), -0.3)
    R_ref = tf.translation(-0.25, 0.25, 0.76)
    R_clicker = tf.look_at(eye=(-0.25, -0.15, 1.15), target=head, up=up, forward_axis="+z")
    N_R = tf.invert(R_tracker)
    return {
        "robot_base": N_R @ R_base,
        "W": N_R @ R_W,
        "O_head": N_R @ R_head_marker,
        "O_ref": N_R @ R_ref,
        "O_clicker": N_R @ R_clicker,
        "R": N_R,
    }


@dataclass
class SimWorld:
    """Ground truth. ``T_a_b`` names map frame b into frame a; N is the tracker."""

    T_N_robot_base: Mat4
    T_N_W: Mat4
    T_N_O_head: Mat4
    T_N_O_ref: Mat4
    T_N_O_clicker: Mat4
    T_N_room: Mat4
    T_O_head_MRI: Mat4 = field(
        default_factory=lambda: tf.translation(0.0, -0.06, -0.13) @ tf.rot_axis((0, 0, 1), 0.1)
    )
    T_H_O_holo: Mat4 = field(
        default_factory=lambda: tf.translation(0.0, 0.09, -0.05) @ tf.rot_axis((1, 0, 0), 0.2)
    )
    T_O_clicker_tip: Mat4 = field(default_factory=lambda: tf.translation(0.0, 0.0, 0.16))
    T_flange_O_tool: Mat4 = field(
        default_factory=lambda: tf.translation(0.06, 0.0, 0.05) @ tf.rot_axis((0, 1, 0), 0.5)
    )
    T_flange_tool_tcp: Mat4 = field(default_factory=lambda: tf.translation(0.0, 0.0, 0.12))
    q: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.5, 0.0, -1.2, 0.0, 0.9, 0.0]))
    T_W_H: Mat4 | None = None  # latest head pose streamed by the HMD client, None until then
    head_stamp: float = 0.0
    fk: ForwardKinematics | None = None
    occluded: set[str] = field(default_factory=set)
    _lock: threading.RLock = field(default_factory=threading.RLock, repr=False)

    anatomy: str = "head"  # which of ANATOMY_IN_ROOM lies on the table

    @classmethod
    def default(cls) -> SimWorld:
        s = _room_scene()
        head_pose = tf.look_at(  # operator standing at the W origin, looking at the patient
            eye=(0.0, 0.0, 0.0), target=(0.0, -0.5, -1.0), up=(0, 1, 0), forward_axis="-z"
        )
        world = cls(
            T_N_robot_base=s["robot_base"],
            T_N_W=s["W"],
            T_N_O_head=s["O_head"],
            T_N_O_ref=s["O_ref"],
            T_N_O_clicker=s["O_clicker"],
            T_N_room=s["R"],
            T_W_H=head_pose,
        )
        world.set_anatomy("head")
        return world

    # -- writers (simulators, HMD stream, tests) --------------------------------------------
    def set_joint_positions(self, q: np.ndarray) -> None:
        qa = np.asarray(q, dtype=np.float64).reshape(7)
        if not np.all(np.isfinite(qa)):
            raise ValueError("joint positions must be finite")
        with self._lock:
            self.q = qa.copy()

    def set_head_pose(self, T_W_H: Mat4, stamp: float) -> None:
        m = tf.validate(T_W_H, "T_W_H")
        with self._lock:
            self.T_W_H = m.copy()
            self.head_stamp = float(stamp)

    def set_anatomy(self, name: str) -> None:
        """Lay ``name`` (a key of ANATOMY_IN_ROOM) on the table: the true ``O_head <- MRI``."""
        if name not in ANATOMY_IN_ROOM:
            raise ValueError(f"unknown anatomy {name!r}; one of {sorted(ANATOMY_IN_ROOM)}")
        with self._lock:
            T_N_MRI = self.T_N_room @ ANATOMY_IN_ROOM[name]
            self.T_O_head_MRI = tf.invert(self.T_N_O_head) @ T_N_MRI
            self.anatomy = name

    def T_N_MRI(self) -> Mat4:
        """The true pose of the anatomy's image frame in the tracker frame."""
        with self._lock:
            return self.T_N_O_head @ self.T_O_head_MRI

    def set_patient_pose(self, T_N_O_head: Mat4) -> None:
        """Move the patient: the marker and the anatomy with it (``O_head <- MRI`` is rigid)."""
        m = tf.validate(T_N_O_head, "T_N_O_head")
        with self._lock:
            self.T_N_O_head = m.copy()

    def set_clicker_pose(self, T_N_O_clicker: Mat4) -> None:
        m = tf.validate(T_N_O_clicker, "T_N_O_clicker")
        with self._lock:
            self.T_N_O_clicker = m.copy()

    def set_occluded(self, role: str, occluded: bool = True) -> None:
        if role not in MARKER_ROLES:
            raise ValueError(f"unknown marker role {role!r}; one of {MARKER_ROLES}")
        with self._lock:
            (self.occluded.add if occluded else self.occluded.discard)(role)

    # -- readers ------------------------------------------------------------------------------
    def joint_positions(self) -> np.ndarray:
        with self._lock:
            return self.q.copy()

    def T_N_flange(self) -> Mat4 | None:
        with self._lock:
            if self.fk is None:
                return None
            return self.T_N_robot_base @ self.fk(self.q)

    def true_marker_pose(self, role: str) -> Mat4 | None:
        """T_N_marker, whether or not the tracker can see it (None if the scene has no such)."""
        with self._lock:
            if role == "patient":
                return self.T_N_O_head.copy()
            if role == "reference":
                return self.T_N_O_ref.copy()
            if role == "clicker":
                return self.T_N_O_clicker.copy()
            if role == "hmd":
                if self.T_W_H is None:
                    return None
                return self.T_N_W @ self.T_W_H @ self.T_H_O_holo
            if role == "tool":
                flange = self.T_N_flange()
                return None if flange is None else flange @ self.T_flange_O_tool
        raise ValueError(f"unknown marker role {role!r}; one of {MARKER_ROLES}")

    def marker_pose(self, role: str) -> Mat4 | None:
        """What the tracker can see: T_N_marker, or None when occluded or absent."""
        with self._lock:
            if role in self.occluded:
                return None
            return self.true_marker_pose(role)

    def visible_markers(self) -> dict[str, Mat4 | None]:
        with self._lock:
            return {r: self.marker_pose(r) for r in MARKER_ROLES}

    def truth_edges(self) -> list[tuple[str, str, Mat4]]:
        """Every true transform as (parent, child, T_parent_child), for the ``sim`` topic."""
        with self._lock:
            out: list[tuple[str, str, Mat4]] = [
                ("N", "robot_base", self.T_N_robot_base),
                ("N", "W", self.T_N_W),
                ("N", "O_head", self.T_N_O_head),
                ("O_head", "MRI", self.T_O_head_MRI),
                ("N", "O_ref", self.T_N_O_ref),
                ("N", "O_clicker", self.T_N_O_clicker),
                ("O_clicker", "clicker_tip", self.T_O_clicker_tip),
                ("H", "O_holo", self.T_H_O_holo),
                ("flange", "O_tool", self.T_flange_O_tool),
                ("flange", "tool_tcp", self.T_flange_tool_tcp),
            ]
            if self.T_W_H is not None:
                out.append(("W", "H", self.T_W_H))
            if self.fk is not None:
                out.append(("robot_base", "flange", self.fk(self.q)))
            return [(p, c, np.array(T)) for p, c, T in out]
