"""Calibration runs from the stub (protocol 1.9), with simulated measurements.

In simulated mode the daemon's ``sim`` topic gives the true scene. From it the stub plays the
operator's part of each procedure:

- ``hmd``: streams a head pose near the reference marker (``hmd_pose``, which also moves the
  simulated HMD marker the tracker sees) and, for the same instant, the headset's infrared
  reading of the reference marker (``hmd_marker``) with the noise of the HoloLens 2 IR tracking
  figures (STTAR: 0.09 mm lateral, 0.42 mm along the line of sight, 0.80 deg, as mean absolute
  errors: Gaussian with sigma = mean x sqrt(pi/2)).
- ``pivot``: puts the simulated clicker (``sim_clicker`` with a pose) in poses tilted about a
  fixed tip point, one ``calibration_sample`` per pose.
- ``register``: touches the fiducials and traces the surface points the daemon proposes, each
  with the fiducial localisation error added (Gaussian, per axis).
- ``robot``: requests each proposed pose's preview, confirms it, follows it to the end.

The tracker's own noise is the simulated tracker's (0.25 mm RMS by default). Like the rest of the
stub this needs nothing but ``protocol`` and the standard library (the Unity side has only its own
math): poses are :class:`Rigid` (a unit quaternion and a translation).
"""

from __future__ import annotations

import asyncio
import math
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from clients.unity_stub import motion
from clients.unity_stub.client import StubClient, StubError, log
from clients.unity_stub.unity import Quat, Vec3, quat_axis_angle, quat_conj, quat_mul, rotate

HALF_NORMAL = math.sqrt(math.pi / 2.0)  # sigma of a zero-mean Gaussian whose mean |x| is 1


@dataclass(frozen=True)
class HmdNoise:
    """The headset's IR tracking of a marker, per reading (metres, radians; Gaussian sigmas)."""

    lateral: float = 0.00009 * HALF_NORMAL
    depth: float = 0.00042 * HALF_NORMAL
    angle: float = math.radians(0.80) * HALF_NORMAL

    def scaled(self, k: float) -> HmdNoise:
        return HmdNoise(self.lateral * k, self.depth * k, self.angle * k)


# -- small vector and pose helpers ----------------------------------------------------------------
def add(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def sub(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def scale(a: Vec3, k: float) -> Vec3:
    return (a[0] * k, a[1] * k, a[2] * k)


def dot(a: Vec3, b: Vec3) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a: Vec3, b: Vec3) -> Vec3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def norm(a: Vec3) -> float:
    return math.sqrt(dot(a, a))


def unit(a: Vec3) -> Vec3:
    return scale(a, 1.0 / norm(a))


def quat_of_basis(x: Vec3, y: Vec3, z: Vec3) -> Quat:
    """The rotation whose matrix has the orthonormal columns x, y, z (Shepperd's method)."""
    m00, m11, m22 = x[0], y[1], z[2]
    tr = m00 + m11 + m22
    if tr > 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = ((y[2] - z[1]) / s, (z[0] - x[2]) / s, (x[1] - y[0]) / s, 0.25 * s)
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = (0.25 * s, (y[0] + x[1]) / s, (z[0] + x[2]) / s, (y[2] - z[1]) / s)
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((y[0] + x[1]) / s, 0.25 * s, (z[1] + y[2]) / s, (z[0] - x[2]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((z[0] + x[2]) / s, (z[1] + y[2]) / s, 0.25 * s, (x[1] - y[0]) / s)
    n = math.sqrt(sum(c * c for c in q))
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def rotvec(v: Vec3) -> Quat:
    angle = norm(v)
    return (0.0, 0.0, 0.0, 1.0) if angle == 0.0 else quat_axis_angle(v, angle)


@dataclass(frozen=True)
class Rigid:
    """``T_a_b`` as a unit quaternion ``q`` [x, y, z, w] and a translation ``p`` (metres)."""

    q: Quat = (0.0, 0.0, 0.0, 1.0)
    p: Vec3 = (0.0, 0.0, 0.0)

    def __matmul__(self, other: Rigid) -> Rigid:
        return Rigid(quat_mul(self.q, other.q), add(self.p, rotate(self.q, other.p)))

    def inv(self) -> Rigid:
        c = quat_conj(self.q)
        return Rigid(c, scale(rotate(c, self.p), -1.0))

    def apply(self, v: Vec3) -> Vec3:
        return add(rotate(self.q, v), self.p)

    def axis(self, k: int) -> Vec3:
        """Column ``k`` of the rotation matrix."""
        return rotate(self.q, ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))[k])

    @classmethod
    def from_matrix(cls, T: Sequence[Sequence[float]]) -> Rigid:
        col = [(float(T[0][k]), float(T[1][k]), float(T[2][k])) for k in range(3)]
        return cls(quat_of_basis(*col), (float(T[0][3]), float(T[1][3]), float(T[2][3])))

    def matrix(self) -> list[list[float]]:
        x, y, z = self.axis(0), self.axis(1), self.axis(2)
        return [[x[i], y[i], z[i], self.p[i]] for i in range(3)] + [[0.0, 0.0, 0.0, 1.0]]


# -- poses on the wire ----------------------------------------------------------------------------
def rigid(pose: dict[str, Any]) -> Rigid:
    q = pose["orientation"]
    p = pose["position"]
    return Rigid((q[0], q[1], q[2], q[3]), (p[0], p[1], p[2]))


def pose(T: Rigid, frame: str, stamp: float = 0.0) -> dict[str, Any]:
    return {"position": list(T.p), "orientation": list(T.q), "frame": frame, "stamp": stamp}


def look_at(eye: Vec3, target: Vec3, up: Vec3) -> Rigid:
    """A frame at ``eye`` whose -z looks at ``target`` and whose y is near ``up``."""
    z = unit(sub(eye, target))
    x = unit(cross(up, z))
    return Rigid(quat_of_basis(x, cross(z, x), z), eye)


def gauss3(rng: random.Random, sigma: float) -> Vec3:
    return (rng.gauss(0.0, sigma), rng.gauss(0.0, sigma), rng.gauss(0.0, sigma))


async def truth(c: StubClient) -> dict[tuple[str, str], Rigid]:
    """One sample of the simulated truth: (parent, child) -> T_parent_child."""
    s = c.subscription("sim") or await c.subscribe("sim")
    msg = await s.next(timeout=5.0)
    return {(e["parent"], e["child"]): rigid(e["pose"]) for e in msg["edges"]}


async def ensure_lease(c: StubClient) -> None:
    if not (c.welcome or {}).get("lease"):
        await motion.take_lease(c)


# -- the HMD ------------------------------------------------------------------------------------
def hmd_reading(rng: random.Random, T_H_Oref: Rigid, noise: HmdNoise) -> Rigid:
    """The headset's reading of ``T_H_Oref``: orientation noise about the marker's centre,
    position noise lateral and along the line of sight."""
    q = quat_mul(T_H_Oref.q, rotvec(gauss3(rng, noise.angle)))
    p = T_H_Oref.p
    los = unit(p)
    a = unit(cross(los, (0.0, 1.0, 0.0)))
    b = cross(los, a)
    p = add(p, scale(los, rng.gauss(0.0, noise.depth)))
    p = add(
        p, add(scale(a, rng.gauss(0.0, noise.lateral)), scale(b, rng.gauss(0.0, noise.lateral)))
    )
    return Rigid(q, p)


def head_path(T_N_W: Rigid, T_N_Oref: Rigid, t: float) -> Rigid:
    """``T_W_H`` at time ``t`` (s): about 0.46 m from the reference marker, looking at it, the head
    swaying a few centimetres and turning a few degrees (slow: under 10 deg/s)."""
    up = T_N_W.axis(1)  # W is gravity-aligned, Y up
    ref = T_N_Oref.p
    toward = sub(T_N_W.p, ref)
    toward = unit(sub(toward, scale(up, dot(toward, up))))
    eye = add(ref, add(scale(toward, 0.35), scale(up, 0.3)))
    T = look_at(eye, ref, up)
    w = 2 * math.pi * t
    sway = Rigid(
        quat_mul(
            quat_mul(
                quat_axis_angle((0.0, 1.0, 0.0), math.radians(10) * math.sin(0.17 * w)),
                quat_axis_angle((1.0, 0.0, 0.0), math.radians(7) * math.sin(0.29 * w + 2)),
            ),
            quat_axis_angle((0.0, 0.0, 1.0), math.radians(5) * math.sin(0.13 * w + 4)),
        ),
        (0.03 * math.sin(0.23 * w), 0.02 * math.sin(0.31 * w + 1), 0.0),
    )
    return T_N_W.inv() @ T @ sway


async def calibrate_hmd(
    c: StubClient,
    *,
    seconds: float = 4.0,
    rate_hz: float = 60.0,
    noise: HmdNoise | None = None,
    seed: int = 1,
    stamp_offset_s: float = 0.0,
    finish: bool = True,
) -> dict[str, Any]:
    """One HMD calibration run; the ``calibration_result`` (``stamp_offset_s`` shifts the
    marker readings' stamps: a way to send readings outside the time tolerance)."""
    noise = noise or HmdNoise()
    rng = random.Random(seed)
    await ensure_lease(c)
    world = await truth(c)
    T_N_W, T_N_Oref = world[("N", "W")], world[("N", "O_ref")]
    await c.request({"type": "calibration_start", "procedure": "hmd"})
    n = int(seconds * rate_hz)
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    for i in range(n):
        T_W_H = head_path(T_N_W, T_N_Oref, i / rate_hz)
        stamp = c.clock()
        await c.send({"type": "hmd_pose", "stamp": stamp, "head": pose(T_W_H, "W", stamp)})
        T_H_Oref = (T_N_W @ T_W_H).inv() @ T_N_Oref
        reading = hmd_reading(rng, T_H_Oref, noise)
        s = stamp + stamp_offset_s
        await c.send({"type": "hmd_marker", "stamp": s, "pose": pose(reading, "H", s)})
        await asyncio.sleep(max(0.0, t0 + (i + 1) / rate_hz - loop.time()))
    await asyncio.sleep(0.3)  # the last readings are paired once the tracker's arrive
    if not finish:
        return {}
    return await c.request({"type": "calibration_finish", "procedure": "hmd"}, timeout=30.0)


# -- the clicker --------------------------------------------------------------------------------
async def move_clicker(c: StubClient, T_N_Oclicker: Rigid, timeout: float = 5.0) -> None:
    """Put the simulated clicker there and wait until the tracker reports it (within 2 mm)."""
    await c.request({"type": "sim_clicker", "pose": pose(T_N_Oclicker, "N")})
    tracking = c.subscription("tracking") or await c.subscribe("tracking")
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while loop.time() < end:
        msg = await tracking.next(timeout=timeout)
        for tool in msg["tools"]:
            seen = tool["role"] == "clicker" and tool.get("pose")
            if seen and norm(sub(rigid(seen).p, T_N_Oclicker.p)) < 0.002:
                await tracking.next(timeout=timeout)  # one more frame: the frame graph has it too
                return
    raise TimeoutError("the tracker did not report the clicker where the stub put it")


def pivot_poses(T_N_Oclicker: Rigid, tip: Vec3, count: int, rng: random.Random) -> list[Rigid]:
    """Clicker poses tilted 10-30 deg about the fixed tip point, in varied directions."""
    pivot = T_N_Oclicker.apply(tip)
    out = []
    for _ in range(count):
        axis = unit(gauss3(rng, 1.0))
        q = quat_mul(T_N_Oclicker.q, quat_axis_angle(axis, math.radians(rng.uniform(10.0, 30.0))))
        out.append(Rigid(q, sub(pivot, rotate(q, tip))))
    return out


async def recorded(c: StubClient, run: int, more_than: int, timeout: float = 5.0) -> int:
    """Auto mode: wait until the run has more than ``more_than`` samples; how many."""
    sub = c.subscription("calibration") or await c.subscribe("calibration")
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while True:
        m = await sub.next(timeout=max(0.01, end - loop.time()))
        st = m["status"]
        if st["run"] == run and st["samples"] > more_than:
            return int(st["samples"])


async def calibrate_pivot(
    c: StubClient, *, poses: int = 20, seed: int = 2, auto: bool = False, finish: bool = True
) -> dict[str, Any]:
    """``poses`` tilted poses, each sampled (``auto``: recorded by the daemon as it sees them)."""
    rng = random.Random(seed)
    await ensure_lease(c)
    world = await truth(c)
    tip = world[("O_clicker", "clicker_tip")].p
    if auto and c.subscription("calibration") is None:
        await c.subscribe("calibration")
    state = await c.request({"type": "calibration_start", "procedure": "pivot", "auto": auto})
    count = state["samples"]
    for T in pivot_poses(world[("N", "O_clicker")], tip, poses, rng):
        await move_clicker(c, T)
        if auto:
            count = await recorded(c, state["run"], count)
        else:
            await c.request({"type": "calibration_sample", "procedure": "pivot"})
    if not finish:
        return {}
    return await c.request({"type": "calibration_finish", "procedure": "pivot"}, timeout=30.0)


# -- patient registration -----------------------------------------------------------------------
async def touch(c: StubClient, world: dict[tuple[str, str], Rigid], p_mri: Vec3) -> None:
    """Put the simulated clicker tip at ``p_mri`` (true MRI coordinates), marker as it was."""
    T_N_MRI = world[("N", "O_head")] @ world[("O_head", "MRI")]
    tip = world[("O_clicker", "clicker_tip")].p
    q = world[("N", "O_clicker")].q
    await move_clicker(c, Rigid(q, sub(T_N_MRI.apply(p_mri), rotate(q, tip))))


async def register_patient(
    c: StubClient,
    *,
    fle_m: float = 0.001,
    surface_noise_m: float = 0.0003,
    points: int = 60,
    seed: int = 3,
    fiducial_at: Callable[[str, Vec3], Vec3] | None = None,
    auto: bool = False,
    finish: bool = True,
) -> dict[str, Any]:
    """Digitise the fiducials (``fiducial_at(name, position)`` may move them: a wrong touch) and
    ``points`` of the proposed surface points; the ``calibration_result``."""
    rng = random.Random(seed)
    await ensure_lease(c)
    world = await truth(c)
    if auto and c.subscription("calibration") is None:
        await c.subscribe("calibration")
    state = await c.request(
        {"type": "calibration_start", "procedure": "patient", "auto": auto}, timeout=30.0
    )
    for f in state["fiducials"]:
        x, y, z = f["position"]
        p: Vec3 = (x, y, z)
        if fiducial_at is not None:
            p = fiducial_at(f["name"], p)
        await touch(c, world, add(p, gauss3(rng, fle_m / math.sqrt(3.0))))
        await c.request(
            {"type": "calibration_sample", "procedure": "patient", "fiducial": f["name"]}
        )
    count = len(state["fiducials"])
    for g in state["guide_points"][:points]:
        noisy = add((g[0], g[1], g[2]), gauss3(rng, surface_noise_m / math.sqrt(3.0)))
        await touch(c, world, noisy)
        if auto:
            count = await recorded(c, state["run"], count)
        else:
            await c.request({"type": "calibration_sample", "procedure": "patient"})
    if not finish:
        return {}
    return await c.request({"type": "calibration_finish", "procedure": "patient"}, timeout=60.0)


# -- robot registration -------------------------------------------------------------------------
async def register_robot(
    c: StubClient,
    *,
    confirm: Callable[[dict[str, Any]], Any] | None = None,
    finish: bool = True,
) -> dict[str, Any]:
    """Each proposed pose: preview, confirm (``confirm(preview)`` may ask the user first; a false
    answer stops), follow to the end, wait for the daemon's sample."""
    await ensure_lease(c)
    cal = c.subscription("calibration") or await c.subscribe("calibration")
    await c.subscribe("execution")
    state = await c.request({"type": "calibration_start", "procedure": "robot"})
    run = state["run"]
    recorded = 0
    for _attempt in range(3 * int(state["poses"] or 0)):  # a stopped motion is tried again
        if recorded >= int(state["poses"] or 0):
            break
        preview = await _retry_stale(
            c, {"type": "calibration_sample", "procedure": "robot"}, timeout=10.0
        )
        if confirm is not None and not await _maybe_await(confirm(preview)):
            await c.request({"type": "calibration_cancel", "procedure": "robot"})
            return {}
        await motion.confirm(c, preview)
        final = await motion.follow(c, preview["plan_id"], timeout=60.0)
        while True:  # the daemon records the pose once the robot is at rest, or says why not
            m = await cal.next(timeout=10.0)
            st = m["status"]
            ours = st["procedure"] == "robot" and st["run"] == run
            if ours and st["state"] == "collecting" and (st["samples"] > recorded or st["reason"]):
                recorded = st["samples"]
                break
        if final["state"] != "done":
            log.warning(
                "the motion to pose %d ended %s: trying again", recorded + 1, final["state"]
            )
    if not finish:
        return {}
    return await c.request({"type": "calibration_finish", "procedure": "robot"}, timeout=30.0)


async def _retry_stale(c: StubClient, msg: dict[str, Any], timeout: float) -> dict[str, Any]:
    """A request refused because the robot's state was momentarily not fresh, tried again."""
    for _ in range(4):
        try:
            return await c.request(msg, timeout=timeout)
        except StubError as e:
            if "no fresh robot state" not in e.message:
                raise
            await asyncio.sleep(0.2)
    return await c.request(msg, timeout=timeout)


async def _maybe_await(v: Any) -> Any:
    return await v if asyncio.iscoroutine(v) else v


def describe(result: dict[str, Any]) -> str:
    """A calibration_result in a few lines."""
    tr = result["transform"]
    when = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(result["created"]))
    lines = [
        f"{result['procedure']} run {result['run']}: stored {when} as record {result['record']}, "
        f"{result['samples']} samples ({result['inliers']} inliers)",
        f"  {tr['frame']} <- {result['child']}: position "
        f"{[round(v, 5) for v in tr['position']]} m, quaternion "
        f"{[round(v, 5) for v in tr['orientation']]}",
        f"  error: {result['translation_mm']:.3f} mm, {result['rotation_deg']:.3f} deg",
    ]
    lines += [f"  {k}: {v:.4g}" for k, v in sorted(result["figures"].items())]
    return "\n".join(lines)
