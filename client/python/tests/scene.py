"""Test data made here: a box part's STL, a synthetic view of it, a cell's events."""

from __future__ import annotations

import math
import struct

import numpy as np
import numpy.typing as npt

import locus

#: The test part: a box, metres (x, y, z), its origin at its centre.
BOX = (0.08, 0.05, 0.03)


def box_stl(size: tuple[float, float, float] = BOX, scale: float = 1.0) -> bytes:
    """Binary STL of a box centred on the origin (coordinates × `scale`)."""
    hx, hy, hz = (s / 2 * scale for s in size)
    c = np.array([[x, y, z] for x in (-hx, hx) for y in (-hy, hy) for z in (-hz, hz)])
    # Corner index = 4·ix + 2·iy + iz; each face as two outward triangles.
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = []
    for a, b, cc, d in quads:
        tris += [(a, b, cc), (a, cc, d)]
    out = bytearray(b"locus test box".ljust(80, b" "))
    out += struct.pack("<I", len(tris))
    for t in tris:
        v = c[list(t)]
        n = np.cross(v[1] - v[0], v[2] - v[0])
        n /= np.linalg.norm(n)
        out += struct.pack("<12fH", *n, *v[0], *v[1], *v[2], 0)
    return bytes(out)


def look_at(eye: npt.ArrayLike, target: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """world_from_sensor of a camera at `eye` whose +z looks at `target` (x right, y down)."""
    eye_v, target_v = np.asarray(eye, float), np.asarray(target, float)
    z = target_v - eye_v
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    t = np.eye(4)
    t[:3, :3] = np.column_stack([x, y, z])
    t[:3, 3] = eye_v
    return t


def box_view(
    world_from_object: npt.NDArray[np.float64], world_from_sensor: npt.NDArray[np.float64], spacing: float = 0.002
) -> npt.NDArray[np.float32]:
    """Sensor-frame points on the box faces the camera sees, and on the table z = 0 around it."""
    hx, hy, hz = (s / 2 for s in BOX)
    eye = world_from_sensor[:3, 3]
    pts = []
    faces = [  # (normal, centre, in-plane half-extents as (axis, half) pairs), object frame
        ((0, 0, 1), (0, 0, hz), ((0, hx), (1, hy))),
        ((0, 0, -1), (0, 0, -hz), ((0, hx), (1, hy))),
        ((1, 0, 0), (hx, 0, 0), ((1, hy), (2, hz))),
        ((-1, 0, 0), (-hx, 0, 0), ((1, hy), (2, hz))),
        ((0, 1, 0), (0, hy, 0), ((0, hx), (2, hz))),
        ((0, -1, 0), (0, -hy, 0), ((0, hx), (2, hz))),
    ]
    r, t = world_from_object[:3, :3], world_from_object[:3, 3]
    for normal, centre, ((ia, ha), (ib, hb)) in faces:
        n_w = r @ np.asarray(normal, float)
        c_w = r @ np.asarray(centre, float) + t
        if n_w @ (eye - c_w) <= 0:
            continue
        for a in np.arange(-ha, ha + 1e-9, spacing):
            for b in np.arange(-hb, hb + 1e-9, spacing):
                p = np.asarray(centre, float).copy()
                p[ia] += a
                p[ib] += b
                pts.append(r @ p + t)
    # The table right up to the box (a camera sees it there, bar a shadow),
    # not under it.
    for x in np.arange(-0.2, 0.2, spacing * 2):
        for y in np.arange(-0.2, 0.2, spacing * 2):
            q = r.T @ (np.array([t[0] + x, t[1] + y, 0.0]) - t)
            if abs(q[0]) > hx or abs(q[1]) > hy:
                pts.append(np.array([t[0] + x, t[1] + y, 0.0]))
    world = np.asarray(pts)
    sensor_from_world = np.linalg.inv(world_from_sensor)
    sensor: npt.NDArray[np.float32] = (world @ sensor_from_world[:3, :3].T + sensor_from_world[:3, 3]).astype(np.float32)
    return sensor


def yaw_pose(x: float, y: float, z: float, yaw: float) -> npt.NDArray[np.float64]:
    return locus.matrix_from_quaternion((x, y, z), (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)))


def rotorcap_cell_events(picks: int, object_type: str = "rotorcap") -> list[locus.Event]:
    """Picks along a belt (y = 0.22 m, top at 0.81 m) and places into a 3×4
    fixture of 0.12 m pitch, as tests/tests/learning.rs (σ = 2 mm)."""
    rng = np.random.default_rng(7)
    events = []
    for i in range(picks):
        x = rng.uniform(-0.45, 0.45)
        pick = yaw_pose(x, 0.22 + rng.uniform(-0.002, 0.002), 0.81 + rng.uniform(-0.002, 0.002), rng.uniform(-3.1, 3.1))
        events.append(locus.Event(object_type, pick, "pick", source="pytest"))
        slot = i % 12
        n, m = slot % 4, slot // 4
        place = yaw_pose(-0.08 + 0.12 * n + rng.uniform(-0.002, 0.002), -0.32 + 0.12 * m + rng.uniform(-0.002, 0.002), 0.76, 0.3)
        events.append(locus.Event(object_type, place, locus.Action.PLACE, source="pytest"))
    return events
