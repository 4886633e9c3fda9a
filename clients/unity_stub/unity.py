"""Unity <-> right-handed conversions, as the Unity app must do them at its boundary.

Unity is left-handed, X right, Y up, Z forward (RUF). ramsd's wire frames are right-handed; the
headset's world ``W`` uses the OpenXR convention (X right, Y up, -Z forward), so Unity -> wire is
a flip of Z. A handedness change is a reflection M (det -1): ``p' = M p`` and, for a quaternion
``(v, w)``, ``q' = (-M v, w)``. Permuting quaternion components like a vector is wrong.
Source: the specs' hmd-and-protocol sheet, section 2.3 (MRTK, Unity ROSGeometry).
"""

from __future__ import annotations

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]  # x, y, z, w


def unity_to_wire_position(p: Vec3) -> Vec3:
    """Unity (left-handed RUF) -> wire/OpenXR (right-handed, Y up, -Z forward)."""
    return (p[0], p[1], -p[2])


def unity_to_wire_rotation(q: Quat) -> Quat:
    return (-q[0], -q[1], q[2], q[3])


def wire_to_unity_position(p: Vec3) -> Vec3:
    return (p[0], p[1], -p[2])


def wire_to_unity_rotation(q: Quat) -> Quat:
    return (-q[0], -q[1], q[2], q[3])


def unity_to_flu_position(p: Vec3) -> Vec3:
    """Unity RUF -> ROS FLU (REP-103, X forward, Y left, Z up), e.g. a robot base frame."""
    return (p[2], -p[0], p[1])


def unity_to_flu_rotation(q: Quat) -> Quat:
    return (-q[2], q[0], -q[1], q[3])


def flu_to_unity_position(p: Vec3) -> Vec3:
    return (-p[1], p[2], p[0])


def flu_to_unity_rotation(q: Quat) -> Quat:
    return (q[1], -q[2], -q[0], q[3])


# -- small quaternion helpers (no numpy: the Unity side has only its own math) -------------------
def quat_mul(a: Quat, b: Quat) -> Quat:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def quat_conj(q: Quat) -> Quat:
    return (-q[0], -q[1], -q[2], q[3])


def rotate(q: Quat, v: Vec3) -> Vec3:
    x, y, z, _ = quat_mul(quat_mul(q, (v[0], v[1], v[2], 0.0)), quat_conj(q))
    return (x, y, z)


def quat_axis_angle(axis: Vec3, angle: float) -> Quat:
    import math

    n = math.sqrt(sum(a * a for a in axis))
    s = math.sin(angle / 2) / n
    return (axis[0] * s, axis[1] * s, axis[2] * s, math.cos(angle / 2))


def wire_to_unity_mesh(
    vertices: list[Vec3], normals: list[Vec3], faces: list[tuple[int, int, int]]
) -> tuple[list[Vec3], list[Vec3], list[int]]:
    """A ``get_mesh`` mesh (right-handed, counter-clockwise from outside) for Unity's ``Mesh``:
    positions and normals with Z flipped, and each triangle's winding reversed, since Unity
    draws clockwise triangles as front faces. Returns ``vertices``, ``normals``, ``triangles``
    (flat, three indices per face), as ``Mesh.vertices``, ``.normals``, ``.triangles`` take them.
    """
    v = [wire_to_unity_position(p) for p in vertices]
    n = [wire_to_unity_position(p) for p in normals]
    tris: list[int] = []
    for a, b, c in faces:
        tris.extend((a, c, b))
    return v, n, tris
