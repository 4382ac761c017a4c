#!/usr/bin/env python3
"""A short cell-controller loop against a running Locus server.

    pip install ./client/python
    cargo run --release -p locus-server &          # 127.0.0.1:50051
    python examples/python/controller.py [--server URL] [--token T] [--cycles N]

Each cycle the "robot" picks a part off a belt and places it into the next
slot of a 3×4 fixture, and the controller records both as pose events. After
a few cycles Locus has learned the belt and the fixture; the controller then
locates the part in a camera cloud (synthetic here: a box seen from above),
reports the outcome of the pick, and prints what Locus learned.
"""

from __future__ import annotations

import argparse
import math
import struct

import numpy as np
import numpy.typing as npt

import locus

PART = "demo-box"
SIZE = (0.08, 0.05, 0.03)  # metres


def yaw(x: float, y: float, z: float, angle: float) -> npt.NDArray[np.float64]:
    return locus.matrix_from_quaternion((x, y, z), (0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)))


def plural(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def box_stl() -> bytes:
    """The part's CAD model: a binary STL of the box, centred on its origin."""
    h = [s / 2 for s in SIZE]
    corners = [(sx * h[0], sy * h[1], sz * h[2]) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    out = bytearray(80) + struct.pack("<I", 12)
    for a, b, c, d in quads:
        for tri in ((a, b, c), (a, c, d)):
            out += struct.pack("<3f", 0, 0, 0)
            for i in tri:
                out += struct.pack("<3f", *corners[i])
            out += b"\0\0"
    return bytes(out)


def camera_cloud(
    world_from_object: npt.NDArray[np.float64], world_from_sensor: npt.NDArray[np.float64]
) -> npt.NDArray[np.float32]:
    """What a depth camera would see: the box's top and sides plus the belt around it (sensor frame)."""
    hx, hy, hz = (s / 2 for s in SIZE)
    grid = np.arange(-1.0, 1.0001, 0.04)
    u, v = (a.ravel() for a in np.meshgrid(grid, grid))
    faces = [
        np.column_stack([u * hx, v * hy, np.full_like(u, hz)]),
        np.column_stack([np.full_like(u, hx), u * hy, v * hz]),
        np.column_stack([np.full_like(u, -hx), u * hy, v * hz]),
        np.column_stack([u * hx, np.full_like(u, hy), v * hz]),
        np.column_stack([u * hx, np.full_like(u, -hy), v * hz]),
    ]
    eye = world_from_sensor[:3, 3]
    pts = []
    for face in faces:
        world = face @ world_from_object[:3, :3].T + world_from_object[:3, 3]
        normal = world_from_object[:3, :3] @ (np.sign(face.mean(axis=0)) * (np.abs(face.mean(axis=0)) > 1e-9))
        if normal @ (eye - world.mean(axis=0)) > 0:
            pts.append(world)
    centre = np.array([world_from_object[0, 3], world_from_object[1, 3], 0.0])
    belt = np.column_stack([u * 0.2, v * 0.2, np.zeros_like(u)]) + centre
    pts.append(belt[np.hypot(belt[:, 0] - world_from_object[0, 3], belt[:, 1] - world_from_object[1, 3]) > 0.06])
    world = np.vstack(pts)
    sensor_from_world = np.linalg.inv(world_from_sensor)
    sensor: npt.NDArray[np.float32] = (world @ sensor_from_world[:3, :3].T + sensor_from_world[:3, 3]).astype(np.float32)
    return sensor


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--server", default="127.0.0.1:50051")
    parser.add_argument("--token", default=None)
    parser.add_argument("--cycles", type=int, default=12)
    args = parser.parse_args()
    rng = np.random.default_rng(0)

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
        eye, target = np.array([0.1, -0.1, 0.5]), truth[:3, 3]
        z = (target - eye) / np.linalg.norm(target - eye)
        x_axis = np.cross(z, [0, 0, 1.0])
        x_axis /= np.linalg.norm(x_axis)
        world_from_sensor = np.eye(4)
        world_from_sensor[:3, :3] = np.column_stack([x_axis, np.cross(z, x_axis), z])
        world_from_sensor[:3, 3] = eye
        points = camera_cloud(truth, world_from_sensor)

        result = cell.locate(PART, points, world_from_sensor)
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
            print(f"  pick {'succeeded: event ' + str(outcome.event_id) if picked else 'failed: pose blacklisted'}")

        print("learned constraints:")
        for c in cell.constraints(PART):
            print(f"  {c.id}: {c.kind.value}, eps {c.epsilon:.3f} m, support {c.support}, {c.origin}")
            if isinstance(c.geometry, locus.FixtureGeometry):
                occupied = sum(s.occupied for s in c.geometry.slots)
                print(f"    {len(c.geometry.slots)} slots, {occupied} occupied")
        for sp in cell.stable_poses(PART).learned:
            print(f"  stable pose {sp.id}: axis {np.round(sp.axis_in_object, 3).tolist()}, {sp.count} events")


if __name__ == "__main__":
    main()
