"""Poses as 4×4 numpy arrays, and their conversions to and from the wire.

A pose is ``world_from_object`` (or ``world_from_sensor``): a homogeneous 4×4
matrix ``T`` with ``p_world = T @ [p_object, 1]``. Quaternions are in
(x, y, z, w) order, as ROS ``geometry_msgs/Pose`` and the Locus protos.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Union

import numpy as np
import numpy.typing as npt

from locus.v1 import types_pb2

#: A 4×4 array, or a ``(position, quaternion_xyzw)`` pair of sequences.
PoseLike = Union[npt.ArrayLike, tuple[Sequence[float], Sequence[float]]]

_ORTHONORMAL_TOL = 1e-4


def matrix_from_quaternion(position: npt.ArrayLike, quaternion_xyzw: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The 4×4 pose of a position and a quaternion (normalised first)."""
    p = np.asarray(position, dtype=np.float64).reshape(3)
    x, y, z, w = np.asarray(quaternion_xyzw, dtype=np.float64).reshape(4)
    n = float(np.sqrt(x * x + y * y + z * z + w * w))
    if not np.isfinite(n) or n == 0.0:
        raise ValueError(f"quaternion {[x, y, z, w]} is not finite or is zero")
    x, y, z, w = x / n, y / n, z / n, w / n
    t = np.eye(4)
    t[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    t[:3, 3] = p
    return t


def quaternion_from_matrix(rotation: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The unit quaternion (x, y, z, w) of a 3×3 rotation matrix (Shepperd's method)."""
    r = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s]
    out = np.asarray(q, dtype=np.float64)
    return out / np.linalg.norm(out)


def split_pose(pose: PoseLike, what: str = "pose") -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """``(position, quaternion_xyzw)`` of a 4×4 array or a (position, quaternion) pair.

    A 4×4 must be rigid: bottom row (0, 0, 0, 1) and an orthonormal,
    right-handed rotation (within 1e-4). A quaternion is passed on as given
    (the server checks that it is within 1e-3 of unit length).
    """
    if isinstance(pose, tuple) and len(pose) == 2:
        try:
            position = np.asarray(pose[0], dtype=np.float64)
            quaternion = np.asarray(pose[1], dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{what}: expected (position of 3, quaternion xyzw of 4) numbers: {e}") from None
        if position.shape != (3,) or quaternion.shape != (4,):
            raise ValueError(
                f"{what}: expected (position of 3, quaternion xyzw of 4), got shapes {position.shape} and {quaternion.shape}"
            )
        return position, quaternion
    try:
        t = np.asarray(pose, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{what}: expected a 4x4 matrix or a (position, quaternion_xyzw) pair of numbers: {e}") from None
    if t.shape != (4, 4):
        raise ValueError(f"{what}: expected a 4x4 matrix or a (position, quaternion_xyzw) pair, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{what}: the matrix is not finite")
    if not np.allclose(t[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError(f"{what}: bottom row must be (0, 0, 0, 1), got {t[3].tolist()}")
    r = t[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=_ORTHONORMAL_TOL) or np.linalg.det(r) < 0:
        raise ValueError(f"{what}: the upper-left 3x3 is not a rotation (orthonormal, det +1)")
    return t[:3, 3].copy(), quaternion_from_matrix(r)


def to_proto(pose: PoseLike, what: str = "pose") -> types_pb2.Pose:
    """A pose for the wire."""
    p, q = split_pose(pose, what)
    return types_pb2.Pose(
        position=types_pb2.Vec3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=types_pb2.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
    )


def from_proto(pose: types_pb2.Pose) -> npt.NDArray[np.float64]:
    """The 4×4 of a wire pose (identity rotation for a zero quaternion)."""
    o = pose.orientation
    q = (o.x, o.y, o.z, o.w) if (o.x, o.y, o.z, o.w) != (0.0, 0.0, 0.0, 0.0) else (0.0, 0.0, 0.0, 1.0)
    return matrix_from_quaternion(vec3(pose.position), q)


def vec3(v: Any) -> npt.NDArray[np.float64]:
    """A `locus.v1.Vec3` as a numpy 3-vector."""
    return np.array([v.x, v.y, v.z], dtype=np.float64)
