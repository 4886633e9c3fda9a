"""The live 3D view in Foxglove (opt-in: ``[services.foxglove] enabled``).

The Foxglove app (or Lichtblick) connects to ``ws://HOST:8765`` and gets, on channels encoded as
protobuf with Foxglove's own schemas:

- ``/tf`` ``foxglove.FrameTransforms`` at ``rate_hz``: every edge of the frame graph (expired
  ones left out), as parent, child, translation (m) and quaternion ``[x, y, z, w]``, stamped in
  Unix time (a measured edge with its measurement stamp, a calibration with the tick's time),
  plus ``robot_base -> iiwa_link_0`` (identity) that hangs the robot model under the frame graph;
- ``/joint_states`` ``foxglove.JointStates`` at ``rate_hz``: the iiwa's measured joints ``A1`` ..
  ``A7`` (rad) and torques (Nm), each new FRI state once;
- the iiwa's URDF at :data:`URDF_URI`, served by the SDK's asset handler; the served copy names
  its links ``iiwa_link_0`` .. ``iiwa_flange`` (so they never clash with the graph's ``flange``)
  and draws each collision capsule as a visual (a cylinder and two spheres);
- ``/scene`` ``foxglove.SceneUpdate``: the anatomy mesh (entity ``anatomy`` in frame ``MRI``,
  metres) as one ``TriangleListPrimitive``, packed once in the worker pool and sent to each new
  subscriber; and the entities of the hooks :meth:`FoxgloveService.show_trajectory`,
  :meth:`~FoxgloveService.show_tcp_path`, :meth:`~FoxgloveService.show_capsules`,
  :meth:`~FoxgloveService.show_clicker_ray` and :meth:`~FoxgloveService.show_target`, for the
  pipelines that produce those data (planning, avatar, navigation);
- ``/log`` ``foxglove.Log``: a device's health when it changes (polled once a second; every
  device's again when a client subscribes), each
  device event (marker lost, FRI state, ...) and alerts given to :meth:`FoxgloveService.alert`.

Why a triangle list and not a model file: measured on the built-in head (170k vertices, 340k
triangles), packing takes about 0.6 s as a ``TriangleListPrimitive`` (9.0 MB) or as binary STL in
a ``ModelPrimitive`` (17 MB), 0.07 s as glTF (6.1 MB); but how a viewer turns a model file
upright depends on its "mesh up axis" setting and its version, while triangle-list vertices are
taken as they are, in the entity's frame. Both costs are far over 1 ms, so packing runs in the
worker pool.

The SDK's WebSocket server runs in its own threads, outside the event loop; the loop only builds
and hands over the messages of a tick (a few hundred microseconds for about 20 edges, see
``status()``). The SDK's listener callbacks arrive on its threads and are passed to the loop.
Note: the SDK accepts the subprotocol ``foxglove.sdk.v1`` only (the payload is the ws-protocol's
``foxglove.websocket.v1`` unchanged); a client offering only the old name gets HTTP 400.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Hashable, Sequence
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
from foxglove.channels import FrameTransformsChannel, JointStatesChannel, LogChannel
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CylinderPrimitive,
    FrameTransform,
    FrameTransforms,
    JointState,
    JointStates,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    TriangleListPrimitive,
    Vector3,
)
from foxglove.websocket import ChannelView, Client, ServerListener
from numpy.typing import ArrayLike, NDArray
from pydantic import Field
from scipy.spatial.transform import Rotation

from server import transforms as tf
from server.events import (
    ClickerLost,
    ClickerNudge,
    DeviceEvent,
    FollowerChanged,
    FriCommandClamped,
    FriProcessExited,
    FriStalled,
    MarkerLost,
)
from server.execution import PlanState
from server.frames import Edge
from server.services.base import (
    AnatomyChoice,
    PoolOnce,
    Service,
    ServiceConfig,
    ServiceContext,
    ServiceStatus,
    anatomy_for,
    instrument_for,
)

URDF_FILE = (
    Path(__file__).resolve().parents[2] / "devices" / "iiwa" / "description" / "lbr_iiwa7_r800.urdf"
)
URDF_URI = "package://ramsd/iiwa/lbr_iiwa7_r800.urdf"
LINK_PREFIX = "iiwa_"
ROBOT_ROOT = "robot_base"  # the frame-graph frame of the URDF's root link (link_0)
ANATOMY_ENTITY = "anatomy"
ANATOMY_COLOR = (0.93, 0.80, 0.69, 1.0)
FLANGE_FRAME = "flange"  # the frame graph's flange (robot_base <- flange: measured joints' FK)
TARGET_FRAME = "instrument_target"  # the TCP's goal (MRI <- instrument_target, navigation's)
INSTRUMENT_ENTITY = "instrument"  # the mounted instrument, in FLANGE_FRAME
INSTRUMENT_PREVIEW_ENTITY = "instrument_preview"  # where it will be, in TARGET_FRAME
INSTRUMENT_COLOR = (0.55, 0.60, 0.68, 1.0)
PREVIEW_COLOR = (0.2, 0.9, 1.0, 0.35)  # translucent: the anatomy shows through
TRAJECTORY_COLOR = (0.0, 1.0, 0.0, 1.0)  # planned (green)
TCP_PATH_COLOR = (1.0, 0.5, 0.0, 1.0)  # executed (orange)
TCP_PATH_HZ = 10.0  # executed-path samples (and redraws) at most this often
TCP_PATH_MAX = 500  # points kept, a full trace thinned (drawing 500 costs about 0.3 ms)
TCP_PATH_STEP_M = 0.0005  # a sample closer than this to the last one is not kept
WARNING_EVENTS = (
    MarkerLost,
    ClickerLost,
    FriStalled,
    FriProcessExited,
    FriCommandClamped,
)
QUIET_EVENTS = (ClickerNudge,)  # continuous joystick input: not a log line


class SceneInputError(ValueError):
    """Data given to a scene hook that cannot be drawn (wrong shape, not finite, degenerate)."""


class FoxgloveConfig(ServiceConfig):
    """``[services.foxglove]``: the live view in Foxglove. Off unless enabled."""

    enabled: bool = Field(default=False, description="serve the Foxglove WebSocket protocol")
    host: str = Field(default="127.0.0.1", description="interface to listen on")
    port: int = Field(default=8765, ge=0, le=65535, description="0: any free port")
    rate_hz: float = Field(default=30.0, gt=0.0, le=200.0, description="/tf and /joint_states")
    anatomy: AnatomyChoice = Field(
        default="auto", description="mesh sent (/scene): auto (navigation's), head, femur, none"
    )


# -- message construction (no I/O) ---------------------------------------------------------------
def stamp_of(unix_s: float) -> Timestamp:
    return Timestamp.from_epoch_secs(unix_s)


class QuatCache:
    """Each edge's quaternion, converted again only when its matrix changed (a calibration or a
    marker that has not moved since the last tick costs nothing)."""

    def __init__(self) -> None:
        self._q: dict[tuple[str, str], tuple[NDArray[np.float64], list[float]]] = {}

    def __call__(self, e: Edge) -> list[float]:
        key = (e.parent, e.child)
        hit = self._q.get(key)
        if hit is not None and hit[0] is e.T:  # edge matrices are read-only, replaced on update
            return hit[1]
        q = tf.matrix_to_quat(e.T).tolist()
        self._q[key] = (e.T, q)
        if len(self._q) > 4 * 1024:
            self._q.clear()
        return q


def frame_transforms(
    edges: Sequence[Edge],
    unix: Callable[[float], float],
    now: float,
    robot_root: bool,
    quat: Callable[[Edge], list[float]] | None = None,
) -> FrameTransforms:
    """One ``/tf`` message: every edge (``T_parent_child``: the child's pose in the parent),
    quaternions ``[x, y, z, w]`` by ``quat`` (default: converted from the matrix each time)."""
    to_quat = quat or (lambda e: tf.matrix_to_quat(e.T).tolist())
    out: list[FrameTransform] = []
    for e in edges:
        x, y, z = e.T[:3, 3].tolist()
        qx, qy, qz, qw = to_quat(e)
        out.append(
            FrameTransform(
                timestamp=stamp_of(unix(now if e.static else e.stamp)),
                parent_frame_id=e.parent,
                child_frame_id=e.child,
                translation=Vector3(x=x, y=y, z=z),
                rotation=Quaternion(x=qx, y=qy, z=qz, w=qw),
            )
        )
    if robot_root:
        out.append(
            FrameTransform(
                timestamp=stamp_of(unix(now)),
                parent_frame_id=ROBOT_ROOT,
                child_frame_id=LINK_PREFIX + "link_0",
                translation=Vector3(x=0.0, y=0.0, z=0.0),
                rotation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
            )
        )
    return FrameTransforms(transforms=out)


def joint_states(q: ArrayLike, torque: ArrayLike | None, unix_s: float) -> JointStates:
    """The iiwa's joints ``A1`` .. ``A7``: position (rad), effort (Nm, measured torque)."""
    qs = np.asarray(q, dtype=np.float64).reshape(7).tolist()
    ts = [None] * 7 if torque is None else np.asarray(torque, dtype=np.float64).reshape(7).tolist()
    return JointStates(
        timestamp=stamp_of(unix_s),
        joints=[
            JointState(name=f"A{i + 1}", position=p, effort=t)
            for i, (p, t) in enumerate(zip(qs, ts, strict=True))
        ],
    )


def served_urdf(path: Path = URDF_FILE, prefix: str = LINK_PREFIX) -> bytes:
    """The iiwa URDF as served to Foxglove: links renamed ``prefix + name``; every collision
    capsule (written as a cylinder of the straight part's length, see the URDF) also drawn as a
    visual: that cylinder plus a sphere of the same radius on each cap centre."""
    root = ET.parse(path).getroot()
    for link in root.iter("link"):
        link.set("name", prefix + link.get("name", ""))
        for col in link.findall("collision"):
            origin = col.find("origin")
            cyl = col.find("geometry/cylinder")
            if cyl is None:
                continue
            o = {} if origin is None else origin.attrib
            xyz = [float(v) for v in o.get("xyz", "0 0 0").split()]
            rpy = [float(v) for v in o.get("rpy", "0 0 0").split()]
            r, length = float(cyl.get("radius", "0")), float(cyl.get("length", "0"))
            # URDF rpy: R = Rz(yaw) Ry(pitch) Rx(roll), fixed axes (scipy's lowercase "xyz")
            axis = Rotation.from_euler("xyz", rpy).as_matrix()[:, 2]
            parts = [(xyz, rpy, ("cylinder", {"radius": f"{r}", "length": f"{length}"}))]
            for s in (-0.5, 0.5):
                c = np.asarray(xyz) + s * length * axis
                parts.append((c.tolist(), [0.0, 0.0, 0.0], ("sphere", {"radius": f"{r}"})))
            for k, (p, a, (shape, attrs)) in enumerate(parts):
                vis = ET.SubElement(link, "visual", name=f"{link.get('name')}_visual_{k}")
                ET.SubElement(
                    vis,
                    "origin",
                    xyz=" ".join(f"{v:.9g}" for v in p),
                    rpy=" ".join(f"{v:.9g}" for v in a),
                )
                ET.SubElement(ET.SubElement(vis, "geometry"), shape, attrs)
                mat = ET.SubElement(vis, "material", name="iiwa_orange" if k == 0 else "iiwa_grey")
                rgba = "1.0 0.4 0.0 1.0" if k == 0 else "0.6 0.6 0.6 1.0"
                ET.SubElement(mat, "color", rgba=rgba)
    for joint in root.iter("joint"):
        for tag in ("parent", "child"):
            el = joint.find(tag)
            if el is not None:
                el.set("link", prefix + el.get("link", ""))
    return ET.tostring(root, encoding="utf-8", xml_declaration=True)


def _points(a: ArrayLike, name: str, min_points: int = 1) -> NDArray[np.float64]:
    p = np.asarray(a, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < min_points:
        raise SceneInputError(f"{name}: expected (N >= {min_points}, 3) points, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise SceneInputError(f"{name}: {int(np.sum(~np.isfinite(p)))} coordinate(s) not finite")
    return p


def _color(rgba: tuple[float, float, float, float]) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _pose(T: NDArray[np.float64]) -> Pose:
    (x, y, z), (qx, qy, qz, qw) = tf.to_pos_quat(T)
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw))


def _z_to(d: NDArray[np.float64]) -> NDArray[np.float64]:
    """A rotation whose z axis is the unit vector ``d`` (for cylinders and arrows)."""
    z = d / np.linalg.norm(d)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def line_entity(
    entity_id: str,
    points: ArrayLike,
    frame: str,
    unix_s: float,
    rgba: tuple[float, float, float, float],
    thickness_m: float = 0.004,
) -> SceneEntity:
    p = _points(points, entity_id, min_points=2)
    return SceneEntity(
        timestamp=stamp_of(unix_s),
        frame_id=frame,
        id=entity_id,
        lines=[
            LinePrimitive(
                type=LinePrimitiveLineType.LineStrip,
                pose=_pose(np.eye(4)),
                thickness=thickness_m,
                scale_invariant=False,
                points=[Point3(x=x, y=y, z=z) for x, y, z in p.tolist()],
                color=_color(rgba),
            )
        ],
    )


def capsules_entity(
    capsules: Sequence[tuple[ArrayLike, ArrayLike, float]], frame: str, unix_s: float
) -> SceneEntity:
    """Capsules ``(a, b, radius)`` (segment ends in ``frame``, m) as a cylinder + two spheres."""
    cylinders, spheres = [], []
    color = _color((0.2, 0.6, 1.0, 0.5))
    for i, (a, b, radius) in enumerate(capsules):
        ends = _points(np.stack([np.asarray(a, float), np.asarray(b, float)]), f"capsule {i}")
        r = float(radius)
        if not (math.isfinite(r) and r > 0.0):
            raise SceneInputError(f"capsule {i}: radius must be a positive number of m, got {r}")
        d = ends[1] - ends[0]
        length = float(np.linalg.norm(d))
        for c in ends:
            spheres.append(
                SpherePrimitive(
                    pose=_pose(tf.translation(*c)),
                    size=Vector3(x=2 * r, y=2 * r, z=2 * r),
                    color=color,
                )
            )
        if length > 1e-9:
            T = tf.from_rotation_translation(_z_to(d), ends.mean(axis=0))
            cylinders.append(
                CylinderPrimitive(
                    pose=_pose(T),
                    size=Vector3(x=2 * r, y=2 * r, z=length),
                    bottom_scale=1.0,
                    top_scale=1.0,
                    color=color,
                )
            )
    return SceneEntity(
        timestamp=stamp_of(unix_s),
        frame_id=frame,
        id="avatar",
        cylinders=cylinders,
        spheres=spheres,
    )


def ray_entity(
    origin: ArrayLike, direction: ArrayLike, length_m: float, frame: str, unix_s: float
) -> SceneEntity:
    o = _points(np.asarray(origin, float).reshape(1, 3), "ray origin")[0]
    d = _points(np.asarray(direction, float).reshape(1, 3), "ray direction")[0]
    n = float(np.linalg.norm(d))
    if n < 1e-9:
        raise SceneInputError(f"ray direction has length {n:.3g}: it needs a direction")
    if not (math.isfinite(length_m) and length_m > 0.0):
        raise SceneInputError(f"ray length must be a positive number of m, got {length_m}")
    tip = o + d / n * length_m
    return line_entity("clicker_ray", [o, tip], frame, unix_s, (1.0, 1.0, 0.0, 1.0), 0.002)


def target_entity(T_frame_target: ArrayLike, frame: str, unix_s: float) -> SceneEntity:
    """The instrument target: a 6 mm sphere at its origin and a 5 cm arrow along its z axis."""
    try:
        T = tf.validate(T_frame_target, "target")
    except tf.InvalidTransform as e:
        raise SceneInputError(str(e)) from None
    # the arrow primitive points along its pose's +x: a rotation whose x column is the target's z
    R_arrow = T[:3, :3] @ np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    red = _color((1.0, 0.1, 0.1, 1.0))
    return SceneEntity(
        timestamp=stamp_of(unix_s),
        frame_id=frame,
        id="target",
        frame_locked=True,
        spheres=[
            SpherePrimitive(pose=_pose(T), size=Vector3(x=0.006, y=0.006, z=0.006), color=red)
        ],
        arrows=[
            ArrowPrimitive(
                pose=_pose(tf.from_rotation_translation(R_arrow, T[:3, 3])),
                shaft_length=0.04,
                shaft_diameter=0.002,
                head_length=0.01,
                head_diameter=0.006,
                color=red,
            )
        ],
    )


def anatomy_scene(anatomy: Any, unix_s: float) -> bytes:
    """Worker job: an anatomy mesh (a built-in's name, or a loaded ``Mesh``) as one encoded
    ``SceneUpdate`` (entity ``anatomy``, frame ``MRI``, metres, one ``TriangleListPrimitive``)."""
    from server.navigation.loaders import load_builtin

    mesh = load_builtin(anatomy) if isinstance(anatomy, str) else anatomy
    prim = _triangles(np.asarray(mesh.vertices), mesh.faces, np.eye(4), ANATOMY_COLOR)
    entity = SceneEntity(
        timestamp=stamp_of(unix_s),
        frame_id=mesh.frame,
        id=ANATOMY_ENTITY,
        frame_locked=True,  # follows MRI as the head marker moves, not where it was at packing
        triangles=[prim],
    )
    return SceneUpdate(entities=[entity]).encode()


def _triangles(
    vertices: NDArray[np.float64], faces: NDArray[Any], T: NDArray[np.float64], rgba: Any
) -> TriangleListPrimitive:
    return TriangleListPrimitive(
        pose=_pose(T),
        points=[Point3(x=x, y=y, z=z) for x, y, z in vertices.tolist()],
        indices=np.asarray(faces).reshape(-1).tolist(),
        color=_color(rgba),
    )


def instrument_scene(instrument: Any, unix_s: float) -> tuple[bytes, bytes]:
    """Worker job: the instrument's display mesh (navigation's ``Figure8Coil`` or
    ``DrillInjector``) as two encoded ``SceneUpdate`` messages, both frame-locked (each follows
    its frame on ``/tf``): entity ``instrument`` in the flange frame, placed by the mount
    ``T_flange_tcp``, so it rides on the robot; and the translucent entity
    ``instrument_preview`` in ``instrument_target``, where the instrument will be placed."""
    from server.navigation.instruments import instrument_mesh

    mesh = instrument_mesh(instrument)
    v, f = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)
    meta = [KeyValuePair(key="instrument", value=str(instrument.name))]
    T_mount = np.asarray(instrument.T_flange_tcp, dtype=np.float64)
    mounted = SceneEntity(
        timestamp=stamp_of(unix_s),
        frame_id=FLANGE_FRAME,
        id=INSTRUMENT_ENTITY,
        frame_locked=True,
        metadata=meta,
        triangles=[_triangles(v, f, T_mount, INSTRUMENT_COLOR)],
    )
    preview = SceneEntity(
        timestamp=stamp_of(unix_s),
        frame_id=TARGET_FRAME,
        id=INSTRUMENT_PREVIEW_ENTITY,
        frame_locked=True,
        metadata=meta,
        triangles=[_triangles(v, f, np.eye(4), PREVIEW_COLOR)],
    )
    return SceneUpdate(entities=[mounted]).encode(), SceneUpdate(entities=[preview]).encode()


class TcpTrace:
    """The TCP positions one execution went through (robot_base, metres), bounded: a sample
    within ``min_step_m`` of the last kept one is dropped (the robot at rest adds nothing), and
    a trace of ``max_points`` is thinned to every other point, first and newest kept (the whole
    path stays, at half the resolution). ``version`` counts the changes."""

    def __init__(
        self,
        plan_id: str | None = None,
        max_points: int = TCP_PATH_MAX,
        min_step_m: float = TCP_PATH_STEP_M,
    ) -> None:
        if max_points < 2:
            raise ValueError(f"a trace keeps at least 2 points, not {max_points}")
        if not (math.isfinite(min_step_m) and min_step_m >= 0.0):
            raise ValueError(f"min_step_m must be a finite distance >= 0, got {min_step_m}")
        self.plan_id = plan_id
        self.max_points = max_points
        self.min_step_m = min_step_m
        self.version = 0
        self.closed = False  # the execution ended: its last position is in
        self._buf = np.empty((max_points + 1, 3), dtype=np.float64)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def __repr__(self) -> str:
        state = "closed" if self.closed else "open"
        return f"<TcpTrace {self.plan_id} {state} points={self._n} v{self.version}>"

    @property
    def points(self) -> NDArray[np.float64]:
        """A copy of the kept positions, (N, 3)."""
        return self._buf[: self._n].copy()

    def add(self, p: ArrayLike) -> bool:
        """Append position ``p`` (3,); True if the trace changed."""
        a = np.asarray(p, dtype=np.float64)
        if a.shape != (3,):
            raise SceneInputError(f"TCP position: expected 3 coordinates, got shape {a.shape}")
        q = _points(a.reshape(1, 3), "TCP position")[0]
        n = self._n
        if n and float(np.linalg.norm(q - self._buf[n - 1])) <= self.min_step_m:
            return False
        self._buf[n] = q
        n += 1
        if n > self.max_points:  # thin: every other point, the newest kept
            kept = np.concatenate([self._buf[: n - 1 : 2], self._buf[n - 1 : n]])
            n = len(kept)
            self._buf[:n] = kept
        self._n = n
        self.version += 1
        return True


# -- the service ---------------------------------------------------------------------------------
class _Listener(ServerListener):
    """The SDK's server listener. Its callbacks run on the SDK's threads: hand them to the loop."""

    def __init__(self, service: FoxgloveService, loop: asyncio.AbstractEventLoop) -> None:
        self._service = service
        self._loop = loop

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        self._post(client.id, channel.topic, True)

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        self._post(client.id, channel.topic, False)

    def _post(self, client_id: int, topic: str, on: bool) -> None:
        with contextlib.suppress(RuntimeError):  # the loop has closed: nothing left to tell
            self._loop.call_soon_threadsafe(self._service._subscribed, client_id, topic, on)


class FoxgloveService(Service):
    name = "foxglove"
    Config = FoxgloveConfig
    requires = ("ndi", "iiwa", "clicker")

    def __init__(self, config: FoxgloveConfig | None = None) -> None:
        self.config = config or FoxgloveConfig()
        self._ctx: ServiceContext | None = None
        self._fg: Any = None  # foxglove.Context
        self._server: Any = None  # foxglove.WebSocketServer
        self._tf: FrameTransformsChannel | None = None
        self._joints: JointStatesChannel | None = None
        self._log: LogChannel | None = None
        self._scene: foxglove.Channel | None = None
        self._urdf = b""
        self._subs: set[tuple[int, str]] = set()
        self._entities: dict[str, bytes] = {}  # hook entities, re-sent to new /scene subscribers
        self._mesh: PoolOnce[bytes] = PoolOnce("the Foxglove anatomy mesh")
        self._instrument_mesh: PoolOnce[tuple[bytes, bytes]] = PoolOnce(
            "the Foxglove instrument mesh"
        )
        self._instrument: tuple[int, tuple[bytes, bytes]] | None = None  # key, (mounted, preview)
        self._trace = TcpTrace()  # the executed TCP path of the latest execution
        self._trace_at = -math.inf
        self._trace_latest: str | None = None  # the newest preview when the trace closed
        self._scene_tasks: set[asyncio.Task[None]] = set()
        self._tasks: list[asyncio.Task[None]] = []
        self._unsubscribe: Callable[[], None] | None = None
        self._health: dict[str, tuple[str, bool]] = {}
        self._last_joint_stamp = -math.inf
        self._followed: dict[str, Hashable | None] = {}  # entity -> the pipeline state last drawn
        self._quat = QuatCache()
        self._unix_offset = 0.0
        self.port = 0
        self.tick_max_s = 0.0
        self.tick_last_s = 0.0
        self.counters = {
            "ticks": 0,
            "transforms": 0,
            "joint_states": 0,
            "scene": 0,
            "logs": 0,
            "assets": 0,
            "errors": 0,
        }

    # -- life cycle ----------------------------------------------------------------------------
    async def start(self, ctx: ServiceContext) -> None:
        self._ctx = ctx
        self._unix_offset = time.time() - ctx.clock()
        cfg = self.config
        self._urdf = served_urdf()
        fg = self._fg = foxglove.Context()
        self._tf = FrameTransformsChannel("/tf", context=fg)
        self._joints = JointStatesChannel("/joint_states", context=fg)
        self._scene = foxglove.Channel(
            "/scene", schema=SceneUpdate.get_schema(), message_encoding="protobuf", context=fg
        )
        self._log = LogChannel("/log", context=fg)
        loop = asyncio.get_running_loop()
        self._server = await asyncio.to_thread(
            foxglove.start_server,
            name="ramsd",
            host=cfg.host,
            port=cfg.port,
            context=fg,
            asset_handler=self._asset,
            server_listener=_Listener(self, loop),
        )
        self.port = int(self._server.port)
        self._unsubscribe = ctx.events.subscribe(DeviceEvent, self._on_event)
        self._tasks = [
            asyncio.create_task(self._tick_loop(), name="foxglove-tick"),
            asyncio.create_task(self._health_loop(), name="foxglove-health"),
        ]
        ctx.log.info("Foxglove WebSocket server on ws://%s:%d", cfg.host, self.port)

    async def stop(self) -> None:
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None
        tasks = [*self._tasks, *self._scene_tasks]
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        self._tasks = []
        self._scene_tasks.clear()
        await self._mesh.cancel()
        await self._instrument_mesh.cancel()
        if self._server is not None:
            server, self._server = self._server, None
            await asyncio.to_thread(server.stop)

    def __repr__(self) -> str:
        clients = len({c for c, _ in self._subs})
        state = "SERVING" if self._server is not None else "STOPPED"
        return (
            f"<FoxgloveService ws://{self.config.host}:{self.port} {state} clients={clients} "
            f"ticks={self.counters['ticks']}>"
        )

    def status(self) -> ServiceStatus:
        clients = len({c for c, _ in self._subs})
        detail = (
            f"Foxglove WebSocket on ws://{self.config.host}:{self.port}, {clients} client(s) "
            f"subscribed; tick {self.tick_last_s * 1e3:.2f} ms (max {self.tick_max_s * 1e3:.2f})"
        )
        return ServiceStatus(
            "serving",
            True,
            rate_hz=self.config.rate_hz,
            detail=detail,
            counters=dict(self.counters),
        )

    # -- time ----------------------------------------------------------------------------------
    def _unix(self, stamp: float) -> float:
        """A daemon stamp as Unix time: by the daemon clock's anchor (the time base ``welcome``
        and ``status`` give), or an offset taken at start for a plain clock."""
        ctx = self._ctx
        to_unix = getattr(ctx.clock, "unix_time_at", None) if ctx is not None else None
        return float(to_unix(stamp)) if to_unix is not None else stamp + self._unix_offset

    def _now(self) -> float:
        ctx = self._ctx
        assert ctx is not None
        return ctx.clock()

    # -- subscriptions and assets (the SDK's threads) ------------------------------------------
    def _asset(self, uri: str) -> bytes | None:
        self.counters["assets"] += 1
        return self._urdf if uri == URDF_URI else None

    def _subscribed(self, client_id: int, topic: str, on: bool) -> None:
        if on:
            self._subs.add((client_id, topic))
            if topic == "/log":
                self._health.clear()  # the next poll tells every device's state again
            if topic == "/scene":
                t = asyncio.create_task(self._send_scene(), name="foxglove-scene")
                self._scene_tasks.add(t)
                t.add_done_callback(self._scene_tasks.discard)
        else:
            self._subs.discard((client_id, topic))

    # -- the ticks -----------------------------------------------------------------------------
    def tick(self) -> None:
        """One ``/tf`` message, and ``/joint_states`` when the robot has a new state."""
        ctx = self._ctx
        assert ctx is not None and self._tf is not None and self._joints is not None
        t0 = time.perf_counter()
        now = ctx.clock()
        log_time = time.time_ns()
        if self._tf.has_sinks():
            edges = [e for e in ctx.frames.edges() if not e.expired(now)]
            robot = "iiwa" in ctx.devices
            msg = frame_transforms(edges, self._unix, now, robot, self._quat)
            self._tf.log(msg, log_time=log_time)
            self.counters["transforms"] += 1
        iiwa: Any = ctx.devices.get("iiwa")
        if self._joints.has_sinks() and iiwa is not None:
            st = iiwa.latest()
            if st is not None and st.stamp != self._last_joint_stamp:
                self._last_joint_stamp = st.stamp
                snap = st.snapshot
                self._joints.log(
                    joint_states(snap.q, snap.torque, self._unix(st.stamp)), log_time=log_time
                )
                self.counters["joint_states"] += 1
        self.trace_tcp(now)
        if self._scene is not None and self._scene.has_sinks():
            self.follow_pipelines()
        self.counters["ticks"] += 1
        self.tick_last_s = time.perf_counter() - t0
        self.tick_max_s = max(self.tick_max_s, self.tick_last_s)

    async def _tick_loop(self) -> None:
        await self._every(1.0 / self.config.rate_hz, self.tick)

    async def _health_loop(self) -> None:
        await self._every(1.0, self.health)

    async def _every(self, period: float, fn: Callable[[], None]) -> None:
        """Run ``fn`` every ``period``; a failing run is logged (first three) and counted."""
        ctx = self._ctx
        assert ctx is not None
        while True:
            await asyncio.sleep(period)
            try:
                fn()
            except Exception:
                self.counters["errors"] += 1
                if self.counters["errors"] <= 3:
                    ctx.log.exception("foxglove: a tick failed")

    # -- /log ----------------------------------------------------------------------------------
    def _emit_log(self, level: LogLevel, name: str, message: str, stamp: float) -> None:
        assert self._log is not None
        self._log.log(
            Log(timestamp=stamp_of(self._unix(stamp)), level=level, name=name, message=message)
        )
        self.counters["logs"] += 1

    def health(self) -> None:
        """A ``/log`` line for each device whose state or health changed since the last call
        (every device after a client subscribed to ``/log``)."""
        ctx = self._ctx
        assert ctx is not None
        for name, dev in ctx.devices.items():
            st = dev.status()
            key = (st.state, st.ok)
            if self._health.get(name) == key:
                continue
            self._health[name] = key
            level = LogLevel.Info if st.ok else LogLevel.Error
            text = f"{name}: {st.state}" + (f" ({st.detail})" if st.detail else "")
            self._emit_log(level, name, text, ctx.clock())

    def _on_event(self, ev: DeviceEvent) -> None:
        if isinstance(ev, QUIET_EVENTS):
            return
        warn = isinstance(ev, WARNING_EVENTS) or (
            isinstance(ev, FollowerChanged) and ev.fault is not None
        )
        fields = {k: v for k, v in ev.fields().items() if k != "stamp"}
        text = f"{type(ev).__name__} " + json.dumps(fields, default=str)
        self._emit_log(LogLevel.Warning if warn else LogLevel.Info, ev.source, text, ev.stamp)

    def alert(self, level: str, code: str, message: str) -> None:
        """Hook: an operator alert (``info`` | ``warning`` | ``error``) as a ``/log`` line."""
        levels = {"info": LogLevel.Info, "warning": LogLevel.Warning, "error": LogLevel.Error}
        if level not in levels:
            raise ValueError(f"alert level must be info, warning or error, not {level!r}")
        self._emit_log(levels[level], "alert", f"{code}: {message}", self._now())

    # -- /scene --------------------------------------------------------------------------------
    async def _send_scene(self) -> None:
        """To a new ``/scene`` subscriber (the SDK cannot address one client, so to all): the
        anatomy, then the hook entities' latest state. The instrument's entities, packed here the
        first time, are drawn by the next tick (:meth:`follow_pipelines`) and sent again from
        the hook entities to later subscribers."""
        assert self._scene is not None
        mesh = await self._anatomy()
        if mesh is not None:
            # a 9 MB copy into the SDK's queues: off the loop
            await asyncio.to_thread(self._scene.log, mesh, log_time=time.time_ns())
            self.counters["scene"] += 1
        await self._pack_instrument()
        for data in list(self._entities.values()):
            self._scene.log(data, log_time=time.time_ns())
            self.counters["scene"] += 1

    async def _anatomy(self) -> bytes | None:
        ctx = self._ctx
        assert ctx is not None
        anatomy = anatomy_for(ctx, self.config.anatomy)
        if anatomy is None:
            return None
        key = anatomy if isinstance(anatomy, str) else id(anatomy)
        return await self._mesh.get(ctx, key, anatomy_scene, anatomy, self._unix(ctx.clock()))

    async def _pack_instrument(self) -> None:
        """The instrument's two entities, packed once in the worker pool (navigation's
        instrument; none without navigation)."""
        ctx = self._ctx
        assert ctx is not None
        inst = instrument_for(ctx)
        if inst is None:
            return
        key = id(inst)
        packed = await self._instrument_mesh.get(
            ctx, key, instrument_scene, inst, self._unix(ctx.clock())
        )
        if packed is not None:
            self._instrument = (key, packed)

    def trace_tcp(self, now: float) -> None:
        """Follow the execution service: while a plan executes, the TCP's position (the
        measured flange, ``robot_base <- flange``, which the iiwa adapter computes by forward
        kinematics of the measured joints, times the instrument's ``T_flange_tcp``) joins the
        trace at most ``TCP_PATH_HZ`` times a second; once more when the plan has ended. The
        trace stays drawn until a newer plan is previewed (it is cleared) or executes (a new
        trace starts)."""
        ctx = self._ctx
        assert ctx is not None
        execution: Any = ctx.service("execution")
        lifecycle = getattr(execution, "lifecycle", None)
        active: Any = getattr(lifecycle, "active", None)
        latest: str | None = getattr(lifecycle, "latest", None)
        running = active is not None and active.state == PlanState.EXECUTING
        tr = self._trace
        if running and active.plan_id != tr.plan_id:
            tr = self._trace = TcpTrace(active.plan_id)
        elif not running:
            if tr.closed and latest != self._trace_latest:
                self._trace = TcpTrace()  # a newer plan: the old path is not its path
                return
            if tr.plan_id is None or tr.closed:
                return
            tr.closed = True  # ended: one last sample, where the robot stopped
            self._trace_latest = latest
        elif now - self._trace_at < 1.0 / TCP_PATH_HZ:
            return
        self._trace_at = now
        e = ctx.frames.edge("robot_base", FLANGE_FRAME)
        if e is None:
            return
        inst = instrument_for(ctx)
        T_mount = np.eye(4) if inst is None else np.asarray(inst.T_flange_tcp)
        tr.add((e.T @ T_mount)[:3, 3])

    def follow_pipelines(self) -> None:
        """Draw what the pipelines hold now, each entity only when its state changed: the
        instrument on the flange (once packed) and its translucent preview while a target
        exists, the instrument target (``MRI <- instrument_target``), the clicker's probe ray
        (navigation), the latest placement preview's TCP path (planning), the TCP path the
        latest execution followed (:meth:`trace_tcp`), the operator's shapes in ``W`` (avatar:
        the body, or the conservative volume when the headset is stale)."""
        ctx = self._ctx
        assert ctx is not None
        e = ctx.frames.edge("MRI", TARGET_FRAME)
        if e is None:
            self._follow("target", None, lambda: None)
        else:
            T = np.asarray(e.T)
            self._follow("target", T.tobytes(), lambda: self.show_target(T, "MRI"))
        if self._instrument is not None:
            key, (mounted, preview) = self._instrument
            self._follow(
                INSTRUMENT_ENTITY, key, lambda: self._show_encoded(INSTRUMENT_ENTITY, mounted)
            )
            # the preview's frame is the target's: it moves with it on /tf, drawn once per key
            self._follow(
                INSTRUMENT_PREVIEW_ENTITY,
                None if e is None else key,
                lambda: self._show_encoded(INSTRUMENT_PREVIEW_ENTITY, preview),
            )
        tr = self._trace
        if len(tr) >= 2:
            pts = tr.points
            self._follow("tcp_path", (tr.plan_id, tr.version), lambda: self.show_tcp_path(pts))
        else:
            self._follow("tcp_path", None, lambda: None)
        nav: Any = ctx.service("navigation")
        ray = nav.probe_ray() if nav is not None and hasattr(nav, "probe_ray") else None
        if ray is not None:
            origin, direction, length = ray
            self._follow(
                "clicker_ray",
                (tuple(np.round(origin, 4)), tuple(np.round(direction, 3))),
                lambda: self.show_clicker_ray(origin, direction, length, "MRI"),
            )
        else:
            self._follow("clicker_ray", None, lambda: None)
        plan: Any = ctx.service("planning")
        pv = getattr(plan, "latest_preview", None) if plan is not None else None
        if pv is not None and pv.motion is not None:
            pts = np.array(pv.motion.tcp, dtype=np.float64)[:, :3]
            self._follow("trajectory", pv.plan_id, lambda: self.show_trajectory(pts))
        avatar: Any = ctx.service("avatar")
        st = getattr(avatar, "state", None) if avatar is not None else None
        caps = [(s.a, s.b, s.radius) for s in st.shapes] if st is not None else []
        if st is not None and caps:
            self._follow("avatar", st.seq, lambda: self.show_capsules(caps, frame="W"))
        else:
            self._follow("avatar", None, lambda: None)

    def _follow(self, entity: str, state: Hashable | None, draw: Callable[[], None]) -> None:
        """Draw ``entity`` when its ``state`` (a comparable key) changed; clear it on None."""
        if entity in self._followed and self._followed[entity] == state:
            return
        self._followed[entity] = state
        if state is None:
            if entity in self._entities:
                self.clear(entity)
        else:
            draw()

    def _show(self, entity_id: str, entity: SceneEntity) -> None:
        self._show_encoded(entity_id, SceneUpdate(entities=[entity]).encode())

    def _show_encoded(self, entity_id: str, data: bytes) -> None:
        assert self._scene is not None
        self._entities[entity_id] = data
        self._scene.log(data, log_time=time.time_ns())
        self.counters["scene"] += 1

    def show_trajectory(self, points: ArrayLike, frame: str = "robot_base") -> None:
        """Hook (planning): the planned trajectory's TCP positions (N, 3) in ``frame``, metres,
        as a green line (entity ``trajectory``)."""
        unix_s = self._unix(self._now())
        self._show("trajectory", line_entity("trajectory", points, frame, unix_s, TRAJECTORY_COLOR))

    def show_tcp_path(self, points: ArrayLike, frame: str = "robot_base") -> None:
        """Hook (execution): the path the TCP has followed (N, 3), metres, as an orange line
        (entity ``tcp_path``); the view draws the latest execution's by itself."""
        unix_s = self._unix(self._now())
        self._show("tcp_path", line_entity("tcp_path", points, frame, unix_s, TCP_PATH_COLOR))

    def show_capsules(
        self, capsules: Sequence[tuple[ArrayLike, ArrayLike, float]], frame: str = "N"
    ) -> None:
        """Hook (avatar): the operator's collision capsules ``(a, b, radius)`` (entity
        ``avatar``)."""
        self._show("avatar", capsules_entity(capsules, frame, self._unix(self._now())))

    def show_clicker_ray(
        self, origin: ArrayLike, direction: ArrayLike, length_m: float = 0.3, frame: str = "MRI"
    ) -> None:
        """Hook (navigation): the clicker's ray (entity ``clicker_ray``)."""
        self._show(
            "clicker_ray", ray_entity(origin, direction, length_m, frame, self._unix(self._now()))
        )

    def show_target(self, T_frame_target: ArrayLike, frame: str = "MRI") -> None:
        """Hook (navigation): the instrument target pose in ``frame`` (entity ``target``)."""
        self._show("target", target_entity(T_frame_target, frame, self._unix(self._now())))

    def clear(self, entity_id: str) -> None:
        """Remove a hook's entity from the scene."""
        assert self._scene is not None
        self._entities.pop(entity_id, None)
        deletion = SceneEntityDeletion(timestamp=stamp_of(self._unix(self._now())), id=entity_id)
        self._scene.log(SceneUpdate(deletions=[deletion]).encode(), log_time=time.time_ns())


# -- the saved layout ------------------------------------------------------------------------------
LAYOUT_FILE = Path(__file__).resolve().parents[2] / "clients" / "foxglove" / "ramsd-layout.json"


def layout() -> dict[str, Any]:
    """The Foxglove layout of ``clients/foxglove/ramsd-layout.json``: a 3D panel (display and
    fixed frame ``N``; ``/tf``, ``/scene``, a grid and the iiwa URDF driven by ``/joint_states``),
    a Log panel on ``/log`` and a Raw Messages panel on ``/joint_states``, in the layout file
    format the app exports and imports. The panels' configs are written with the SDK's layout
    types, so their keys are the app's."""
    import foxglove.layouts as fl

    def config(c: Any) -> dict[str, Any]:
        out = json.loads(c.to_json())
        assert isinstance(out, dict)
        return out

    three_d = fl.ThreeDeeConfig(
        follow_tf="N",
        fixed_frame="N",
        follow_mode="follow-none",
        camera_state=fl.ThreeDeeCameraState(
            distance=3.0, perspective=True, phi=60.0, theta_offset=45.0, fovy=45.0, near=0.01
        ),
        scene=fl.BaseRendererSceneSettings(
            transforms=fl.BaseRendererTransforms(
                visible=True, show_label=True, label_size=0.04, axis_size=0.08
            )
        ),
        topics={
            "/scene": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
        },
        layers={
            "grid": fl.BaseRendererGridLayerSettings(
                visible=True,
                instance_id="grid",
                layer_id="foxglove.Grid",
                frame_id="N",
                size=4.0,
                divisions=40,
            ),
            "iiwa": fl.BaseRendererUrdfLayerSettings(
                visible=True,
                instance_id="iiwa",
                label="LBR iiwa 7 R800",
                source_type="url",
                url=URDF_URI,
                control_mode="jointStates",
                joint_states_topic="/joint_states",
                display_mode="auto",
            ),
        },
    )
    return {
        "configById": {
            "3D!ramsd": config(three_d),
            "Log!ramsd": config(fl.LogConfig(topic_to_render="/log", min_log_level=1)),
            "RawMessages!ramsd": config(
                fl.RawMessagesConfig(topic_path="/joint_states", expansion="all")
            ),
        },
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {
            "direction": "row",
            "first": "3D!ramsd",
            "second": {"direction": "column", "first": "Log!ramsd", "second": "RawMessages!ramsd"},
            "splitPercentage": 70,
        },
    }


def layout_json() -> str:
    return json.dumps(layout(), indent=2, sort_keys=True) + "\n"
