"""Calibration runs from the stub (protocol 1.9), with simulated measurements.

In simulated mode the daemon's ``sim`` topic gives the true scene. From it the stub plays the
operator's part of each procedure:

- ``hmd``: streams a head pose near the reference marker (``hmd_pose``, which also moves the
  simulated HMD marker the tracker sees) and, for the same instant, the headset's infrared
  reading of the reference marker (``hmd_marker``) with the noise of the HoloLens 2 IR tracking
  figures (STTAR: 0.09 mm lateral, 0.42 mm along the line of sight, 0.80 deg, as mean absolute
  errors: Gaussian with sigma = mean x sqrt(pi/2)).
- ``pivot``: puts the simulated clicker (``sim_clicker_pose``) in poses tilted about a fixed tip
  point, one ``calibration_sample`` per pose.
- ``register``: touches the fiducials and traces the surface points the daemon proposes, each
  with the fiducial localisation error added (Gaussian, per axis).
- ``robot``: requests each proposed pose's preview, confirms it, follows it to the end.

The tracker's own noise is the simulated tracker's (0.25 mm RMS by default). ``numpy`` and
``scipy`` do the matrix work; the wire stays plain dicts.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from clients.unity_stub import motion
from clients.unity_stub.client import StubClient

HALF_NORMAL = math.sqrt(math.pi / 2.0)  # sigma of a zero-mean Gaussian whose mean |x| is 1


@dataclass(frozen=True)
class HmdNoise:
    """The headset's IR tracking of a marker, per reading (metres, radians; Gaussian sigmas)."""

    lateral: float = 0.00009 * HALF_NORMAL
    depth: float = 0.00042 * HALF_NORMAL
    angle: float = math.radians(0.80) * HALF_NORMAL

    def scaled(self, k: float) -> HmdNoise:
        return HmdNoise(self.lateral * k, self.depth * k, self.angle * k)


# -- poses on the wire ----------------------------------------------------------------------------
def matrix(pose: dict[str, Any]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(pose["orientation"]).as_matrix()  # [x, y, z, w]
    T[:3, 3] = pose["position"]
    return T


def pose(T: np.ndarray, frame: str, stamp: float = 0.0) -> dict[str, Any]:
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    return {
        "position": [float(v) for v in T[:3, 3]],
        "orientation": [float(v) for v in q],
        "frame": frame,
        "stamp": stamp,
    }


def inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """A frame at ``eye`` whose -z looks at ``target`` and whose y is near ``up``."""
    z = eye - target
    z = z / np.linalg.norm(z)
    x = np.cross(up, z)
    x = x / np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = eye
    return T


async def truth(c: StubClient) -> dict[tuple[str, str], np.ndarray]:
    """One sample of the simulated truth: (parent, child) -> T_parent_child."""
    sub = c.subscription("sim") or await c.subscribe("sim")
    msg = await sub.next(timeout=5.0)
    return {(e["parent"], e["child"]): matrix(e["pose"]) for e in msg["edges"]}


async def ensure_lease(c: StubClient) -> None:
    if not (c.welcome or {}).get("lease"):
        await motion.take_lease(c)


# -- the HMD ------------------------------------------------------------------------------------
def hmd_reading(rng: np.random.Generator, T_H_Oref: np.ndarray, noise: HmdNoise) -> np.ndarray:
    """The headset's reading of ``T_H_Oref``: orientation noise about the marker's centre,
    position noise lateral and along the line of sight."""
    out = T_H_Oref.copy()
    out[:3, :3] = out[:3, :3] @ Rotation.from_rotvec(rng.normal(0.0, noise.angle, 3)).as_matrix()
    p = out[:3, 3]
    los = p / np.linalg.norm(p)
    a = np.cross(los, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(los, a)
    out[:3, 3] = (
        p
        + los * rng.normal(0.0, noise.depth)
        + a * rng.normal(0.0, noise.lateral)
        + b * rng.normal(0.0, noise.lateral)
    )
    return out


def head_path(T_N_W: np.ndarray, T_N_Oref: np.ndarray, up_N: np.ndarray, t: float) -> np.ndarray:
    """``T_W_H`` at time ``t`` (s): about 0.5 m from the reference marker, looking at it, the head
    swaying a few centimetres and turning a few degrees (slow: under 10 deg/s)."""
    ref = T_N_Oref[:3, 3]
    toward = T_N_W[:3, 3] - ref
    toward -= up_N * (toward @ up_N)
    toward /= np.linalg.norm(toward)
    eye = ref + 0.35 * toward + 0.3 * up_N
    T = look_at(eye, ref, up_N)
    w = 2 * math.pi * t
    sway = np.array([0.03 * math.sin(0.23 * w), 0.02 * math.sin(0.31 * w + 1), 0.0])
    T[:3, 3] += T[:3, :3] @ sway
    R = Rotation.from_euler(
        "yxz",
        [
            math.radians(10) * math.sin(0.17 * w),
            math.radians(7) * math.sin(0.29 * w + 2),
            math.radians(5) * math.sin(0.13 * w + 4),
        ],
    )
    T[:3, :3] = T[:3, :3] @ R.as_matrix()
    return inv(T_N_W) @ T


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
    rng = np.random.default_rng(seed)
    await ensure_lease(c)
    world = await truth(c)
    T_N_W, T_N_Oref = world[("N", "W")], world[("N", "O_ref")]
    up = T_N_W[:3, 1]  # W is gravity-aligned, Y up
    await c.request({"type": "calibration_start", "procedure": "hmd"})
    n = int(seconds * rate_hz)
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    for i in range(n):
        T_W_H = head_path(T_N_W, T_N_Oref, up, i / rate_hz)
        stamp = c.clock()
        await c.send({"type": "hmd_pose", "stamp": stamp, "head": pose(T_W_H, "W", stamp)})
        T_H_Oref = inv(T_N_W @ T_W_H) @ T_N_Oref
        reading = hmd_reading(rng, T_H_Oref, noise)
        s = stamp + stamp_offset_s
        await c.send({"type": "hmd_marker", "stamp": s, "pose": pose(reading, "H", s)})
        await asyncio.sleep(max(0.0, t0 + (i + 1) / rate_hz - loop.time()))
    await asyncio.sleep(0.3)  # the last readings are paired once the tracker's arrive
    if not finish:
        return {}
    return await c.request({"type": "calibration_finish", "procedure": "hmd"}, timeout=30.0)


# -- the clicker --------------------------------------------------------------------------------
async def move_clicker(c: StubClient, T_N_Oclicker: np.ndarray, timeout: float = 5.0) -> None:
    """Put the simulated clicker there and wait until the tracker reports it (within 2 mm)."""
    await c.request({"type": "sim_clicker_pose", "pose": pose(T_N_Oclicker, "N")})
    sub = c.subscription("tracking") or await c.subscribe("tracking")
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while loop.time() < end:
        msg = await sub.next(timeout=timeout)
        for tool in msg["tools"]:
            seen = tool["role"] == "clicker" and tool.get("pose")
            if seen and np.linalg.norm(matrix(seen)[:3, 3] - T_N_Oclicker[:3, 3]) < 0.002:
                await sub.next(timeout=timeout)  # one more frame: the frame graph has it too
                return
    raise TimeoutError("the tracker did not report the clicker where the stub put it")


def pivot_poses(
    T_N_Oclicker: np.ndarray, tip: np.ndarray, count: int, rng: np.random.Generator
) -> list[np.ndarray]:
    """Clicker poses tilted 10-30 deg about the fixed tip point, in varied directions."""
    pivot = T_N_Oclicker[:3, :3] @ tip + T_N_Oclicker[:3, 3]
    out = []
    for _ in range(count):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = (
            T_N_Oclicker[:3, :3]
            @ Rotation.from_rotvec(axis * math.radians(rng.uniform(10.0, 30.0))).as_matrix()
        )
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = pivot - R @ tip
        out.append(T)
    return out


async def calibrate_pivot(
    c: StubClient, *, poses: int = 20, seed: int = 2, finish: bool = True
) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    await ensure_lease(c)
    world = await truth(c)
    tip = world[("O_clicker", "clicker_tip")][:3, 3]
    await c.request({"type": "calibration_start", "procedure": "pivot"})
    for T in pivot_poses(world[("N", "O_clicker")], tip, poses, rng):
        await move_clicker(c, T)
        await c.request({"type": "calibration_sample", "procedure": "pivot"})
    if not finish:
        return {}
    return await c.request({"type": "calibration_finish", "procedure": "pivot"}, timeout=30.0)


# -- patient registration -----------------------------------------------------------------------
async def touch(c: StubClient, world: dict[tuple[str, str], np.ndarray], p_mri: np.ndarray) -> None:
    """Put the simulated clicker tip at ``p_mri`` (true MRI coordinates), marker as it was."""
    T_N_MRI = world[("N", "O_head")] @ world[("O_head", "MRI")]
    tip = world[("O_clicker", "clicker_tip")][:3, 3]
    R = world[("N", "O_clicker")][:3, :3]
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = T_N_MRI[:3, :3] @ p_mri + T_N_MRI[:3, 3] - R @ tip
    await move_clicker(c, T)


async def register_patient(
    c: StubClient,
    *,
    fle_m: float = 0.001,
    surface_noise_m: float = 0.0003,
    points: int = 60,
    seed: int = 3,
    fiducial_at: Callable[[str, np.ndarray], np.ndarray] | None = None,
    finish: bool = True,
) -> dict[str, Any]:
    """Digitise the fiducials (``fiducial_at(name, position)`` may move them: a wrong touch) and
    ``points`` of the proposed surface points; the ``calibration_result``."""
    rng = np.random.default_rng(seed)
    await ensure_lease(c)
    world = await truth(c)
    state = await c.request({"type": "calibration_start", "procedure": "patient"}, timeout=30.0)
    for f in state["fiducials"]:
        p = np.asarray(f["position"], dtype=np.float64)
        if fiducial_at is not None:
            p = fiducial_at(f["name"], p)
        await touch(c, world, p + rng.normal(0.0, fle_m / math.sqrt(3.0), 3))
        await c.request(
            {"type": "calibration_sample", "procedure": "patient", "fiducial": f["name"]}
        )
    for g in state["guide_points"][:points]:
        p = np.asarray(g, dtype=np.float64)
        await touch(c, world, p + rng.normal(0.0, surface_noise_m / math.sqrt(3.0), 3))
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
    for i in range(int(state["poses"] or 0)):
        preview = await c.request(
            {"type": "calibration_sample", "procedure": "robot"}, timeout=10.0
        )
        if confirm is not None and not await _maybe_await(confirm(preview)):
            await c.request({"type": "calibration_cancel", "procedure": "robot"})
            return {}
        await motion.confirm(c, preview)
        final = await motion.follow(c, preview["plan_id"], timeout=60.0)
        if final["state"] != "done":
            raise RuntimeError(f"the motion to pose {i + 1} ended {final['state']}")
        while True:  # the daemon records the pose once the robot is at rest
            m = await cal.next(timeout=10.0)
            st = m["status"]
            ours = st["procedure"] == "robot" and st["run"] == run
            if ours and st["state"] == "collecting" and (st["samples"] > i or st.get("reason")):
                break
    if not finish:
        return {}
    return await c.request({"type": "calibration_finish", "procedure": "robot"}, timeout=30.0)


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
