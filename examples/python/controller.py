#!/usr/bin/env python3
"""A short cell-controller loop against a running Locus server.

    pip install ./client/python
    cargo run --release -p locus-server &          # 127.0.0.1:50051
    python examples/python/controller.py [--server URL] [--token T] [--cycles N] [--check]

Each cycle the "robot" picks a part off a belt and places it into the next
slot of a 3×4 fixture, and the controller records both as pose events. After
a few cycles Locus has learned the belt and the fixture; the controller then
locates the part in a camera cloud (synthetic here: what a depth camera above
the belt sees of the box and the belt round it), reports the outcome of the
pick, and prints what Locus learned.

With --check it exits 1 unless the part was found where it is, the outcome
was recorded and a belt and a fixture were learned (CI runs it so, against a
fresh server: client/python/tests/test_example.py).
"""

from __future__ import annotations

import argparse
import math
import struct
import sys

import numpy as np
import numpy.typing as npt

import locus

PART = "demo-box"
SIZE = (0.08, 0.05, 0.03)  # metres
#: The camera's sampling: about what a 1.3 MP camera gives at 0.5 m.
PART_SPACING = 0.002
BELT_SPACING = 0.004


def yaw(x: float, y: float, z: float, angle: float) -> npt.NDArray[np.float64]:
    return locus.matrix_from_quaternion((x, y, z), (0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)))


def plural(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def box_triangles() -> npt.NDArray[np.float64]:
    """The part's mesh: a box centred on its origin, 12 outward triangles (12, 3, 3)."""
    h = [s / 2 for s in SIZE]
    corners = np.array([(sx * h[0], sy * h[1], sz * h[2]) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return np.array([corners[list(tri)] for a, b, c, d in quads for tri in ((a, b, c), (a, c, d))])


def box_stl() -> bytes:
    """The part's CAD model: the mesh as a binary STL."""
    triangles = box_triangles()
    out = bytearray(80) + struct.pack("<I", len(triangles))
    for t in triangles:
        n = np.cross(t[1] - t[0], t[2] - t[0])
        out += struct.pack("<12fH", *(n / np.linalg.norm(n)), *t.ravel(), 0)
    return bytes(out)


def sample_triangle(t: npt.NDArray[np.float64], spacing: float) -> npt.NDArray[np.float64]:
    """Points on a triangle, `spacing` apart along its edges."""
    n = max(1, math.ceil(max(np.linalg.norm(t[1] - t[0]), np.linalg.norm(t[2] - t[0])) / spacing))
    i, j = (a.ravel() for a in np.meshgrid(np.arange(n + 1), np.arange(n + 1)))
    keep = i + j <= n
    u, v = i[keep, None] / n, j[keep, None] / n
    return np.asarray(t[0] + u * (t[1] - t[0]) + v * (t[2] - t[0]))


def hidden_by_box(points: npt.NDArray[np.float64], eye_in_object: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]:
    """Which object-frame points the box hides from the eye (the segment to
    the eye crosses the box: the slab test)."""
    h = np.array(SIZE) / 2
    d = eye_in_object - points
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-h - points) / d, (h - points) / d
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    return np.asarray((t_near <= t_far) & (t_far > 1e-9) & (t_near < 1.0))


def camera_cloud(
    world_from_object: npt.NDArray[np.float64], world_from_sensor: npt.NDArray[np.float64]
) -> npt.NDArray[np.float32]:
    """What a depth camera sees, in its own frame: the faces of the part's
    mesh that face it, and the belt (z = 0) sampled densely round the part,
    right up to its outline, bar the part's footprint and its shadow. Locate
    accepts a pose only where the scene steps down just outside the part's
    outline, so the belt round it is what makes the part findable."""
    object_from_world = np.linalg.inv(world_from_object)
    eye = world_from_sensor[:3, 3]
    eye_in_object = object_from_world[:3, :3] @ eye + object_from_world[:3, 3]
    part = []
    for t in box_triangles():
        normal = np.cross(t[1] - t[0], t[2] - t[0])
        if normal @ (eye_in_object - t.mean(axis=0)) > 0:
            part.append(sample_triangle(t, PART_SPACING))
    part_world = np.vstack(part) @ world_from_object[:3, :3].T + world_from_object[:3, 3]

    grid = np.arange(-0.2, 0.2, BELT_SPACING)
    u, v = (a.ravel() for a in np.meshgrid(grid, grid))
    belt = np.column_stack([u + world_from_object[0, 3], v + world_from_object[1, 3], np.zeros_like(u)])
    belt_in_object = belt @ object_from_world[:3, :3].T + object_from_world[:3, 3]
    under = np.all(np.abs(belt_in_object[:, :2]) <= np.array(SIZE[:2]) / 2, axis=1)
    belt = belt[~under & ~hidden_by_box(belt_in_object, eye_in_object)]

    world = np.vstack([part_world, belt])
    sensor_from_world = np.linalg.inv(world_from_sensor)
    sensor: npt.NDArray[np.float32] = (world @ sensor_from_world[:3, :3].T + sensor_from_world[:3, 3]).astype(np.float32)
    return sensor


def look_at(eye: npt.NDArray[np.float64], target: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """world_from_sensor of a camera at `eye` whose +z looks at `target` (x right, y down)."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x_axis = np.cross(z, [0, 0, 1.0])
    x_axis /= np.linalg.norm(x_axis)
    world_from_sensor = np.eye(4)
    world_from_sensor[:3, :3] = np.column_stack([x_axis, np.cross(z, x_axis), z])
    world_from_sensor[:3, 3] = eye
    return world_from_sensor


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--server", default="127.0.0.1:50051")
    parser.add_argument("--token", default=None)
    parser.add_argument("--cycles", type=int, default=12)
    parser.add_argument("--check", action="store_true", help="exit 1 unless the part was found and the pick recorded")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    failures: list[str] = []

    with locus.Locus(args.server, token=args.token, timeout=30) as cell:
        print(f"connected to locus-server {cell.ping()}")
        cell.register_model(PART, box_stl(), units="m")

        for i in range(args.cycles):
            x, angle = rng.uniform(-0.45, 0.45), rng.uniform(-math.pi, math.pi)
            cell.record_event(PART, yaw(x, 0.22, SIZE[2] / 2, angle), action="pick", source="controller.py")
            n, m = i % 4, (i // 4) % 3
            cell.record_event(
                PART, yaw(-0.08 + 0.12 * n, -0.32 + 0.12 * m, SIZE[2] / 2, 0.0), action="place", source="controller.py"
            )
        print(f"recorded {2 * args.cycles} events")

        # A part arrives on the belt; the camera above it takes a cloud.
        truth = yaw(0.1, 0.22, SIZE[2] / 2, 0.6)
        world_from_sensor = look_at(np.array([0.1, -0.1, 0.5]), truth[:3, 3])
        points = camera_cloud(truth, world_from_sensor)

        result = cell.locate(PART, points, world_from_sensor, purpose="pick")
        # points_searched sums the searches: the crops, then on a fallback
        # the whole cloud too, so it can exceed points_in.
        searched = {
            locus.LocatePath.CONSTRAINT: f"in {plural(result.regions_searched, 'region')}",
            locus.LocatePath.FALLBACK: f"in {plural(result.regions_searched, 'region')}, then the full scene",
        }.get(result.path, "on the full scene")
        print(
            f"locate: path {result.path.value}, {result.points_in} points in, "
            f"{result.points_searched} searched {searched}, {result.timings.total_ms:.1f} ms, "
            f"{plural(len(result.detections), 'detection')}"
        )
        for d in result.detections:
            p = d.pose[:3, 3]
            print(f"  score {d.score:.2f} at ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m, constraint {d.constraint_id or '-'}")
        if result.detections:
            best = result.detections[0]
            picked = bool(np.linalg.norm(best.pose[:3, 3] - truth[:3, 3]) < 0.01)  # the robot's grasp check
            outcome = cell.report_outcome(PART, best, success=picked, source="controller.py")
            if picked:
                print(f"  pick succeeded: recorded as event {outcome.event_id}")
            else:
                print(f"  pick failed: pose blacklisted until {outcome.blacklisted_until}")
                failures.append("the best detection is more than 1 cm from the part")
            if outcome.event_id is None and picked:
                failures.append("the successful pick was not recorded")
        else:
            failures.append("no detection")

        print("learned constraints:")
        kinds = set()
        for c in cell.constraints(PART):
            kinds.add(c.kind)
            eps = f"eps {c.epsilon:.3f} m (crop {c.crop_epsilon:.3f})"
            print(f"  {c.id}: {c.kind.value}, {c.role.value}, {eps}, support {c.support}, {c.origin}")
            if isinstance(c.geometry, locus.FixtureGeometry):
                occupied = sum(s.occupied for s in c.geometry.slots)
                print(f"    {len(c.geometry.slots)} slots, {occupied} occupied")
        for sp in cell.stable_poses(PART).learned:
            print(f"  stable pose {sp.id}: axis {np.round(sp.axis_in_object, 3).tolist()}, {sp.count} events")
        if not {locus.ConstraintKind.BELT, locus.ConstraintKind.FIXTURE} <= kinds:
            failures.append(f"learned {sorted(k.value for k in kinds)}, not a belt and a fixture")

    if args.check and failures:
        print(f"check failed: {'; '.join(failures)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
