"""The `locus` CLI's `locate` and `segment` on PCD and PLY files written by
libraries that are not ours (pypcd4, plyfile), against the Python client on
the same points."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import png  # type: ignore[import-untyped]
import pytest
from conftest import CLI_BIN, Server
from plyfile import PlyData, PlyElement
from pypcd4 import Encoding, PointCloud  # type: ignore[attr-defined]
from scene import BOX, box_stl, box_view, look_at, yaw_pose

import locus
from locus.v1 import perception_pb2, types_pb2

IDENTITY = "0,0,0,0,0,0,1"


def cli(server: Server, *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    if not CLI_BIN.exists():
        pytest.fail(f"{CLI_BIN} is missing: run `cargo build -p locus-server -p locus-client` first")
    r = subprocess.run([str(CLI_BIN), "--server", server.url, *args], capture_output=True, text=True, timeout=120)
    if check and r.returncode != 0:
        pytest.fail(f"locus {' '.join(args)} exited {r.returncode}: {r.stderr}")
    return r


def cli_json(server: Server, *args: str) -> Any:
    return json.loads(cli(server, "--json", *args).stdout)


@pytest.fixture(scope="module")
def points() -> npt.NDArray[np.float32]:
    rng = np.random.default_rng(5)
    p = rng.uniform((-0.5, -0.5, 0.5), (0.5, 0.5, 1.5), (400, 3)).astype(np.float32)
    p[::40] = np.nan
    return p


@pytest.fixture(scope="module")
def segmented(server: Server, points: npt.NDArray[np.float32]) -> locus.SegmentResult:
    """The Python client's Segment of the same points: what the files must give."""
    with locus.Locus(server.url) as c:
        c.declare_constraint(
            types_pb2.Constraint(
                object_type="cli",
                kind=types_pb2.CONSTRAINT_KIND_POINT,
                epsilon=0.3,
                point=types_pb2.PointGeometry(center=types_pb2.Vec3(x=0, y=0, z=1)),
            )
        )
        r = c.segment("cli", points, np.eye(4))
    assert (r.points_in, r.points_nonfinite) == (400, 10) and 0 < r.points_kept < 390
    return r


def write_pcd(path: Path, points: npt.NDArray[np.float32], encoding: Encoding, z_f64: bool) -> None:
    n = len(points)
    # Extra fields around x, y, z, in an order of our choosing.
    columns: list[npt.NDArray[Any]] = [
        np.arange(n, dtype=np.uint16),
        points[:, 0],
        np.full(n, 0.5, np.float32),
        points[:, 1],
        points[:, 2],
    ]
    types = [np.uint16, np.float32, np.float32, np.float32, np.float64 if z_f64 else np.float32]
    PointCloud.from_points(columns, ("intensity", "x", "rgb", "y", "z"), types).save(path, encoding=encoding)


@pytest.mark.parametrize(
    "encoding,z_f64",
    [(Encoding.ASCII, False), (Encoding.BINARY, True), (Encoding.BINARY_COMPRESSED, False), (Encoding.BINARY_COMPRESSED, True)],
)
def test_segment_reads_pcd_as_pypcd4_writes_it(
    server: Server,
    points: npt.NDArray[np.float32],
    segmented: locus.SegmentResult,
    tmp_path: Path,
    encoding: Encoding,
    z_f64: bool,
) -> None:
    path = tmp_path / "cloud.pcd"
    write_pcd(path, points, encoding, z_f64)
    assert f"DATA {encoding.value}" in path.read_bytes()[:400].decode(errors="replace")
    r = cli_json(server, "segment", "--type", "cli", "--cloud", str(path), "--sensor-pose", IDENTITY)
    assert (r["points_in"], r["points_nonfinite"], r["points_kept"]) == (400, 10, segmented.points_kept)
    assert r["regions"][0]["kind"] == "point"
    assert set(r) == set(perception_pb2.SegmentResponse.DESCRIPTOR.fields_by_name)
    # A region's points are only sent with return_points, which the CLI does not ask for.
    assert set(r["regions"][0]) == set(perception_pb2.Region.DESCRIPTOR.fields_by_name) - {"points"}


@pytest.mark.parametrize("text,byte_order", [(True, "="), (False, "<"), (False, ">")])
def test_segment_reads_ply_as_plyfile_writes_it(
    server: Server, points: npt.NDArray[np.float32], segmented: locus.SegmentResult, tmp_path: Path, text: bool, byte_order: str
) -> None:
    vertex = np.zeros(len(points), dtype=[("x", "f4"), ("y", "f4"), ("z", "f8"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    mm = points * 1000.0
    vertex["x"], vertex["y"], vertex["z"] = mm[:, 0], mm[:, 1], mm[:, 2]
    face = np.array([([0, 1, 2],)], dtype=[("vertex_indices", "i4", (3,))])
    path = tmp_path / "cloud.ply"
    # A face element first: the reader must skip it to reach the vertices.
    PlyData([PlyElement.describe(face, "face"), PlyElement.describe(vertex, "vertex")], text=text, byte_order=byte_order).write(
        str(path)
    )
    args = ("segment", "--type", "cli", "--cloud", str(path), "--sensor-pose", IDENTITY, "--cloud-units", "mm")
    r = cli_json(server, *args)
    assert (r["points_in"], r["points_nonfinite"], r["points_kept"]) == (400, 10, segmented.points_kept)
    assert "400 points in (10 not finite)" in cli(server, *args).stdout


def test_locate_on_a_recorded_pcd_prints_the_detections(server: Server, tmp_path: Path) -> None:
    with locus.Locus(server.url) as c:
        c.register_model("cli-box", box_stl())
    truth = yaw_pose(-0.2, 0.3, BOX[2] / 2, -0.7)
    sensor = look_at((-0.2, -0.05, 0.45), (-0.2, 0.3, 0.0))
    view = box_view(truth, sensor)
    path = tmp_path / "view.pcd"
    PointCloud.from_xyz_points(view).save(path, encoding=Encoding.BINARY_COMPRESSED)
    p, q = sensor[:3, 3], locus.quaternion_from_matrix(sensor[:3, :3])
    pose = ",".join(f"{v:.9f}" for v in (*p, *q))
    args = (
        "locate",
        "--type",
        "cli-box",
        "--cloud",
        str(path),
        "--sensor-pose",
        pose,
        "--mode",
        "full-scene",
        "--max-instances",
        "1",
    )
    r = cli_json(server, *args)
    assert r["path"] == "full_scene" and r["points_in"] == len(view) and len(r["detections"]) == 1, r
    assert np.linalg.norm(np.asarray(r["detections"][0]["position"]) - truth[:3, 3]) < 0.005
    # Every field of the response, by its proto name.
    assert set(r) == {*perception_pb2.LocateResponse.DESCRIPTOR.fields_by_name, "rtt_ms"}, sorted(r)
    # A pose is its position and orientation; has_stable_pose is stable_pose_id null or not.
    detection_fields = set(perception_pb2.Detection.DESCRIPTOR.fields_by_name) - {"pose", "has_stable_pose"}
    assert set(r["detections"][0]) == detection_fields | {"position", "orientation"}
    assert (r["regions_searched"], r["dropped_target"]) == (0, 0)
    table = cli(server, *args).stdout
    assert "SCORE" in table and f"1 detection, path full_scene, {len(view)} points in; " in table, table
    assert "points searched (the full scene); dropped 0 (stable pose), 0 (blacklist), 0 (target)" in table, table


def test_files_it_cannot_read_fail_with_the_reason(server: Server, tmp_path: Path) -> None:
    path = tmp_path / "no-z.pcd"
    PointCloud.from_points([np.zeros(3, np.float32), np.zeros(3, np.float32)], ("x", "y"), (np.float32, np.float32)).save(path)
    r = cli(server, "segment", "--type", "cli", "--cloud", str(path), "--sensor-pose", IDENTITY, check=False)
    assert r.returncode == 1 and 'PCD header: no "z" field' in r.stderr
    r = cli(server, "locate", "--type", "cli", "--cloud", str(path), "--sensor-pose", "0,0,0,0,0,0", check=False)
    assert r.returncode == 2 and "expected 7 comma-separated numbers" in r.stderr
    bad_q = cli(
        server, "segment", "--type", "cli", "--cloud", str(tmp_path / "missing.ply"), "--sensor-pose", IDENTITY, check=False
    )
    assert bad_q.returncode == 1 and "missing.ply" in bad_q.stderr


def test_locate_and_segment_send_a_16_bit_depth_png_as_pypng_writes_it(
    server: Server, client: locus.Locus, tmp_path: Path
) -> None:
    h, w = 48, 64
    mm = np.full((h, w), 1000, np.uint16)
    mm[:5] = 0
    mm[20:30, 20:40] = 950
    k = (50.0, 50.0, 31.5, 23.5)
    client.declare_constraint(
        types_pb2.Constraint(
            object_type="cli-depth",
            kind=types_pb2.CONSTRAINT_KIND_POINT,
            epsilon=0.2,
            point=types_pb2.PointGeometry(center=types_pb2.Vec3(x=0, y=0, z=1)),
        )
    )
    path = tmp_path / "depth.png"
    with path.open("wb") as f:
        png.Writer(width=w, height=h, greyscale=True, bitdepth=16).write(f, mm.tolist())
    expected = client.segment("cli-depth", sensor_pose=np.eye(4), depth=mm, intrinsics=k)
    args = ["--type", "cli-depth", "--depth", str(path), "--intrinsics", ",".join(map(str, k)), "--sensor-pose", IDENTITY]
    r = cli_json(server, "segment", *args)
    assert (r["points_in"], r["points_nonfinite"], r["points_kept"]) == (h * w, 5 * w, expected.points_kept)
    # Locate reads it too; without a model for the type the server says so.
    located = cli(server, "locate", *args, check=False)
    assert located.returncode != 0 and "NOT_FOUND" in located.stderr.upper().replace(" ", "_"), located.stderr
    # An 8-bit PNG is not a depth image.
    eight = tmp_path / "grey8.png"
    with eight.open("wb") as f:
        png.Writer(width=w, height=h, greyscale=True, bitdepth=8).write(f, (mm // 10).astype(np.uint8).tolist())
    bad = cli(server, "segment", *[a if a != str(path) else str(eight) for a in args], check=False)
    assert bad.returncode != 0 and "16-bit greyscale" in bad.stderr, bad.stderr
    both = cli(server, "segment", *args, "--cloud", str(path), check=False)
    assert both.returncode != 0 and "cannot be used with" in both.stderr, both.stderr
