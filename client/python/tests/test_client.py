"""Each call of the Python client against a real server."""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Iterator

import numpy as np
import pytest
from conftest import Server
from scene import BOX, box_stl, box_view, look_at, rotorcap_cell_events, yaw_pose

import locus
from locus.v1 import types_pb2


def test_ping_answers_the_server_version(client: locus.Locus) -> None:
    assert client.ping().count(".") == 2


def test_events_round_trip_with_both_pose_forms_and_page_as_an_iterator(client: locus.Locus) -> None:
    pose = yaw_pose(0.1, 0.2, 0.3, 0.5)
    t = dt.datetime(2026, 1, 2, 3, 4, 5, tzinfo=dt.timezone.utc)
    first = client.record_event("ev-part", pose, action="place", source="a", time=t)
    second = client.record_event("ev-part", (0.4, 0.5, 0.6), (0, 0, 0, 1), locus.Action.OBSERVE, source="b")
    assert second > first
    result = client.record_events(locus.Event("ev-part", pose, "pick", time=1_700_000_000.5) for _ in range(5))
    assert (result.recorded, result.last_event_id - result.first_event_id) == (5, 4)

    events = list(client.list_events("ev-part", page_size=2))
    assert [e.event_id for e in events] == [first, second, *range(result.first_event_id, result.last_event_id + 1)]
    assert events[0].action is locus.Action.PLACE and events[0].source == "a" and events[0].time == t
    np.testing.assert_allclose(events[0].pose, pose, atol=1e-12)
    np.testing.assert_allclose(events[1].pose[:3, 3], [0.4, 0.5, 0.6])
    assert events[2].time == dt.datetime.fromtimestamp(1_700_000_000.5, dt.timezone.utc)
    # A time window (events[0] is from 2026-01-02, the bulk ones from 2023).
    window = list(client.list_events("ev-part", since=dt.datetime(2026, 1, 1), until=dt.datetime(2026, 2, 1)))
    assert [e.event_id for e in window] == [first]


def test_a_cell_is_learned_as_a_belt_and_a_fixture_and_watched(client: locus.Locus) -> None:
    watch = client.watch_constraints("rotorcap", send_initial=False)
    client.record_events(rotorcap_cell_events(12))
    constraints = client.constraints("rotorcap")
    assert sorted(c.kind.value for c in constraints) == ["belt", "fixture"]
    belt = client.constraints("rotorcap", kind="belt")[0]
    assert isinstance(belt.geometry, locus.BeltGeometry)
    assert abs(abs(belt.geometry.direction[0]) - 1) < 0.01 and belt.support >= 10 and belt.origin == "learned"
    assert belt.structured and belt.stable_pose_id == 0
    fixture = client.constraints("rotorcap", kind=locus.ConstraintKind.FIXTURE)[0]
    assert isinstance(fixture.geometry, locus.FixtureGeometry)
    assert len(fixture.geometry.slots) == 12
    assert [s.order for s in fixture.geometry.slots] == list(range(12))
    # Every slot was placed into last: all occupied.
    assert all(s.occupied for s in fixture.geometry.slots)

    # The fixture is full by the events: no slot to suggest.
    with pytest.raises(locus.FailedPrecondition, match="free"):
        client.suggest_place("rotorcap")
    # A type with events but no target fixture.
    with pytest.raises(locus.NotFound):
        client.suggest_place("ev-part")

    poses = client.stable_poses("rotorcap")
    assert len(poses.learned) == 1 and poses.learned[0].count == 24 and poses.learned[0].source == "learned"
    np.testing.assert_allclose(poses.learned[0].axis_in_object, [0, 0, 1], atol=0.01)

    # The watch saw both constraints created, while they were being learned.
    seen: dict[str, locus.ChangeType] = {}
    for change in watch:
        seen.setdefault(change.constraint.id, change.type)
        if {c.id for c in constraints} <= seen.keys():
            break
    watch.cancel()
    assert set(seen.values()) == {locus.ChangeType.CREATED}
    with client.watch_constraints("rotorcap", send_initial=True) as initial:
        assert next(initial).type is locus.ChangeType.CREATED


def test_bad_input_raises_exceptions_with_the_code_and_the_field(client: locus.Locus) -> None:
    with pytest.raises(locus.InvalidArgument) as e:
        client.record_event("bad", (0, 0, 0), (0, 0, 0, 2), "pick")
    assert e.value.code_name == "INVALID_ARGUMENT"
    assert "locus.v1.RecordEventRequest.event.pose.orientation" in e.value.message
    with pytest.raises(locus.InvalidArgument, match="object_type"):
        client.record_event("", (0, 0, 0))
    with pytest.raises(locus.InvalidArgument, match="event #1 of the stream"):
        client.record_events([("bulk-bad", (np.zeros(3), (0, 0, 0, 1)), "pick"), ("bulk-bad", ((0, 0, 0), (0, 0, 0, 5)), "pick")])
    assert len(list(client.list_events("bulk-bad"))) == 1
    with pytest.raises(locus.NotFound):
        client.locate("no-model", np.zeros((10, 3)), np.eye(4))
    with pytest.raises(locus.LocusError):
        client.stable_poses("")
    # What the client can tell before sending is a ValueError.
    with pytest.raises(ValueError, match="shape"):
        client.locate("x", np.zeros((10, 4)), np.eye(4))
    with pytest.raises(ValueError, match="rotation"):
        client.locate("x", np.zeros((10, 3)), np.diag([1.0, 2.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="'jump' is not one of"):
        client.record_event("x", (0, 0, 0), action="jump")


def test_a_bad_item_of_record_events_is_named_by_its_index_and_field(client: locus.Locus) -> None:
    good = ("bulk-items", yaw_pose(0.1, 0.2, 0.3, 0.4), "pick")
    # Found by the client: the stream ends there, those before are stored.
    with pytest.raises(locus.InvalidArgument) as e:
        client.record_events([good, good, ("bulk-items", yaw_pose(0, 0, 0, 0), "jump"), good])
    assert e.value.code_name == "INVALID_ARGUMENT"
    assert e.value.message.startswith(
        "event #2 of the stream (the 2 before it are stored): locus.v1.RecordEventRequest.event.action: 'jump' is not one of"
    ), e.value.message
    assert len(list(client.list_events("bulk-items"))) == 2
    field = "locus.v1.RecordEventRequest.event"
    for item, named in [
        (("bulk-items", "not a pose", "pick"), rf"{field}\.pose: expected a 4x4"),
        (("bulk-items", ((0, 0), (0, 0, 0, 1)), "pick"), rf"{field}\.pose: expected \(position of 3"),
        ((42, yaw_pose(0, 0, 0, 0), "pick"), rf"{field}\.object_type: expected a str, got int"),
        (("bulk-items", yaw_pose(0, 0, 0, 0), "pick", "yesterday"), rf"{field}\.time: expected a datetime"),
        (("bulk-items", yaw_pose(0, 0, 0, 0), "pick", None, 7), rf"{field}\.source: expected a str"),
        (("bulk-items",), rf"{field}: expected a locus.Event or .* got tuple of 1"),
    ]:
        prefix = r"^INVALID_ARGUMENT: event #1 of the stream \(the 1 before it are stored\): "
        with pytest.raises(locus.InvalidArgument, match=prefix + named):
            client.record_events([good, item])
    assert len(list(client.list_events("bulk-items"))) == 2 + 6

    # An exception the iterable raises comes out as itself, not as UNKNOWN.
    def camera_feed() -> Iterator[locus.Event]:
        yield locus.Event(*good)
        raise KeyError("camera unplugged")

    with pytest.raises(KeyError, match="camera unplugged"):
        client.record_events(camera_feed())
    assert len(list(client.list_events("bulk-items"))) == 2 + 6 + 1


def test_models_locate_segment_and_outcomes(client: locus.Locus) -> None:
    model = client.register_model("box", box_stl(scale=1000.0), units="mm")
    diagonal = math.sqrt(sum(s * s for s in BOX))
    assert model.object_type == "box" and model.triangles == 12
    assert abs(model.diameter - diagonal) < 0.002
    assert "box" in [m.object_type for m in client.models()]

    truth = yaw_pose(0.3, 0.1, BOX[2] / 2, 0.4)
    sensor = look_at((0.3, -0.25, 0.45), (0.3, 0.1, 0.0))
    points = box_view(truth, sensor)
    organised = np.full((2, len(points), 3), np.nan, dtype=np.float32)
    organised[0] = points
    result = client.locate("box", organised, sensor, mode="full_scene", max_instances=1)
    assert result.points_in == 2 * len(points) and result.path is locus.LocatePath.FULL_SCENE
    assert result.points_searched <= len(points) and result.timings.total_ms > 0
    assert len(result.detections) == 1, result
    best = result.detections[0]
    assert best.pose.shape == (4, 4) and 0.5 < best.score <= 1 and best.constraint_id == ""
    assert np.linalg.norm(best.pose[:3, 3] - truth[:3, 3]) < 0.005
    # Up is up (the box's 2-fold symmetries aside).
    assert abs(best.pose[:3, 2] @ [0, 0, 1]) > 0.99

    # Failure blacklists the pose: the next Locate drops it.
    failed = client.report_outcome("box", best, success=False, blacklist_ttl=60)
    assert failed.event_id is None and failed.blacklisted_until is not None
    assert failed.blacklisted_until > dt.datetime.now(dt.timezone.utc)
    again = client.locate("box", points, (sensor[:3, 3], locus.quaternion_from_matrix(sensor[:3, :3])), mode="full_scene")
    assert again.dropped_blacklist >= 1
    ok = client.report_outcome("box", best.pose, success=True, action="pick", source="pytest")
    assert ok.event_id is not None and ok.blacklisted_until is None
    assert [e.event_id for e in client.list_events("box")] == [ok.event_id]

    # Segment: a declared point constraint keeps the points within ε of it.
    centre = truth[:3, 3]
    declared = client.declare_constraint(
        types_pb2.Constraint(
            object_type="box",
            kind=types_pb2.CONSTRAINT_KIND_POINT,
            epsilon=0.05,
            point=types_pb2.PointGeometry(center=types_pb2.Vec3(x=centre[0], y=centre[1], z=centre[2])),
        )
    )
    assert declared.origin == "declared" and isinstance(declared.geometry, locus.PointGeometry)
    seg = client.segment("box", organised, sensor, return_points=True)
    world = points.astype(np.float64) @ sensor[:3, :3].T + sensor[:3, 3]
    inside = int(np.sum(np.linalg.norm(world - centre, axis=1) < 0.05))
    region = next(r for r in seg.regions if r.constraint_id == declared.id)
    assert seg.points_in == 2 * len(points) and seg.points_nonfinite == len(points)
    assert abs(region.point_count - inside) <= 2 and region.points is not None and len(region.points) == region.point_count
    assert np.all(np.linalg.norm(region.points - centre, axis=1) < 0.05 + 1e-4)


class PointField:
    def __init__(self, name: str, offset: int, datatype: int, count: int = 1) -> None:
        self.name, self.offset, self.datatype, self.count = name, offset, datatype, count


class PointCloud2:
    """Shaped like sensor_msgs/PointCloud2 (no ROS needed)."""

    def __init__(self, points: np.ndarray, big_endian: bool, f64: bool = False, row_padding: int = 8) -> None:
        h, w, _ = points.shape
        order = ">" if big_endian else "<"
        xyz = np.dtype(order + ("f8" if f64 else "f4"))
        size = xyz.itemsize
        # x y z, then a float rgb packed the PCL way, then intensity and padding.
        self.fields = [
            PointField("x", 0, 8 if f64 else 7),
            PointField("y", size, 8 if f64 else 7),
            PointField("z", 2 * size, 8 if f64 else 7),
            PointField("rgb", 3 * size + 4, 7),
            PointField("intensity", 3 * size + 8, 4),
        ]
        self.point_step = 3 * size + 16
        self.row_step = w * self.point_step + row_padding
        self.height, self.width, self.is_bigendian, self.is_dense = h, w, big_endian, False
        buf = np.zeros((h, self.row_step), dtype=np.uint8)
        for y in range(h):
            for x in range(w):
                at = x * self.point_step
                buf[y, at : at + 3 * size] = np.frombuffer(points[y, x].astype(xyz).tobytes(), np.uint8)
                buf[y, at + 3 * size + 4 : at + 3 * size + 8] = [10, 20, 30, 0]
                buf[y, at + 3 * size + 8 : at + 3 * size + 10] = np.frombuffer(np.array([999], order + "u2").tobytes(), np.uint8)
        self.data = buf.tobytes()


@pytest.mark.parametrize("big_endian,f64", [(False, False), (True, False), (False, True)])
def test_pointcloud2_with_padding_and_colour_is_repacked(big_endian: bool, f64: bool) -> None:
    rng = np.random.default_rng(1)
    points = rng.uniform(-1, 1, (4, 5, 3)).astype(np.float32)
    points[1, 2] = np.nan
    msg = PointCloud2(points, big_endian, f64)
    out = locus.cloud_from_pointcloud2(msg)
    assert out.shape == (4, 5, 3) and out.dtype == np.float32
    np.testing.assert_array_equal(out, points)
    # data as a list of ints, as some bindings give it; a one-row cloud is (N, 3)
    msg.data = list(msg.data)  # type: ignore[assignment]
    msg.height, msg.width = 1, 5
    np.testing.assert_array_equal(locus.cloud_from_pointcloud2(msg), points[0])


def test_pointcloud2_layouts_it_cannot_read_are_named() -> None:
    msg = PointCloud2(np.zeros((2, 2, 3), np.float32), big_endian=False)
    msg.fields[2].datatype = 4  # z as UINT16
    with pytest.raises(locus.CloudLayoutError, match="'z' is UINT16"):
        locus.cloud_from_pointcloud2(msg)
    msg = PointCloud2(np.zeros((2, 2, 3), np.float32), big_endian=False)
    msg.fields = msg.fields[:2]
    with pytest.raises(locus.CloudLayoutError, match="no 'z' field"):
        locus.cloud_from_pointcloud2(msg)
    msg = PointCloud2(np.zeros((2, 2, 3), np.float32), big_endian=False)
    msg.data = msg.data[:-1]
    with pytest.raises(locus.CloudLayoutError, match="row_step"):
        locus.cloud_from_pointcloud2(msg)
    msg = PointCloud2(np.zeros((2, 2, 3), np.float32), big_endian=False)
    msg.row_step = 10
    with pytest.raises(locus.CloudLayoutError, match="row_step 10 is less"):
        locus.cloud_from_pointcloud2(msg)


def test_a_repacked_pointcloud2_segments_like_the_array(client: locus.Locus) -> None:
    rng = np.random.default_rng(2)
    points = rng.uniform(-0.5, 0.5, (6, 7, 3)).astype(np.float32)
    points[0, :] = np.nan
    client.declare_constraint(
        types_pb2.Constraint(
            object_type="pc2",
            kind=types_pb2.CONSTRAINT_KIND_POINT,
            epsilon=0.4,
            point=types_pb2.PointGeometry(center=types_pb2.Vec3(x=0, y=0, z=1)),
        )
    )
    sensor = yaw_pose(0, 0, 1, 0)
    direct = client.segment("pc2", points, sensor)
    repacked = client.segment("pc2", locus.cloud_from_pointcloud2(PointCloud2(points, big_endian=True)), sensor)
    assert (direct.points_in, direct.points_nonfinite, direct.points_kept) == (42, 7, repacked.points_kept)
    assert (repacked.points_in, repacked.points_nonfinite) == (42, 7)
    assert 0 < direct.points_kept < 35


def test_tokens_are_sent_and_refusals_are_typed(auth_server: Server) -> None:
    with locus.Locus(auth_server.url) as anonymous, pytest.raises(locus.Unauthenticated) as e:
        anonymous.record_event("auth", (0, 0, 0))
    assert e.value.code_name == "UNAUTHENTICATED" and "bearer token" in e.value.message
    with locus.Locus(auth_server.url, token="wrong") as wrong, pytest.raises(locus.Unauthenticated):
        wrong.constraints()
    with locus.Locus(auth_server.url, token="s3cret") as ok:
        event_id = ok.record_event("auth", (0, 0, 0))
        assert [e.event_id for e in ok.list_events("auth")] == [event_id]


def test_a_deadline_is_a_typed_error(server: Server) -> None:
    # 24 MB cannot even be sent within the 1 ms deadline.
    points = np.zeros((2_000_000, 3), np.float32)
    with locus.Locus(server.url, timeout=1e-3) as hasty, pytest.raises(locus.DeadlineExceeded) as e:
        hasty.segment("deadline", points, np.eye(4))
    assert e.value.code_name == "DEADLINE_EXCEEDED"


def test_a_5_mp_cloud_with_colour_passes_the_default_limits(client: locus.Locus) -> None:
    # 2448 x 2048 points of 16 bytes (x y z rgb), 80 MB: over the old 64 MiB
    # and 2 M point defaults.
    width, height = 2448, 2048
    point = np.array([0.0, 0.0, 1.0], "<f4").tobytes() + bytes([10, 20, 30, 0])
    cloud = types_pb2.PointCloud(data=point * (width * height), point_step=16, width=width, height=height)
    client.declare_constraint(
        types_pb2.Constraint(
            object_type="camera-5mp",
            kind=types_pb2.CONSTRAINT_KIND_POINT,
            epsilon=0.1,
            point=types_pb2.PointGeometry(center=types_pb2.Vec3(x=0, y=0, z=1)),
        )
    )
    r = client.segment("camera-5mp", cloud, np.eye(4))
    assert (r.points_in, r.points_kept, r.points_nonfinite) == (width * height, width * height, 0)


class Image:
    def __init__(self, depth: np.ndarray, encoding: str, big_endian: bool = False, padding: int = 6) -> None:
        h, w = depth.shape
        dtype = np.dtype((">" if big_endian else "<") + ("u2" if encoding == "16UC1" else "f4"))
        self.height, self.width, self.encoding, self.is_bigendian = h, w, encoding, big_endian
        self.step = w * dtype.itemsize + padding
        rows = np.zeros((h, self.step), np.uint8)
        rows[:, : w * dtype.itemsize] = np.frombuffer(depth.astype(dtype).tobytes(), np.uint8).reshape(h, -1)
        self.data = rows.tobytes()


@pytest.mark.parametrize("encoding,big_endian", [("16UC1", False), ("16UC1", True), ("32FC1", False)])
def test_a_depth_image_with_intrinsics_is_unprojected(encoding: str, big_endian: bool) -> None:
    metres = np.full((4, 6), 0.8, np.float32)
    metres[1, 2] = 0.0  # no return
    metres[3, 5] = 1.25
    depth = metres * 1000 if encoding == "16UC1" else metres
    info = {"k": [500.0, 0, 2.5, 0, 400.0, 1.5, 0, 0, 1], "d": [0.0] * 5, "distortion_model": "plumb_bob"}
    out = locus.cloud_from_depth(Image(depth, encoding, big_endian), info)
    assert out.shape == (4, 6, 3) and np.isnan(out[1, 2]).all()
    np.testing.assert_allclose(out[3, 5], [(5 - 2.5) * 1.25 / 500, (3 - 1.5) * 1.25 / 400, 1.25], rtol=1e-6)
    np.testing.assert_allclose(out[0, 0], [-2.5 * 0.8 / 500, -1.5 * 0.8 / 400, 0.8], rtol=1e-6)
    with pytest.raises(locus.CloudLayoutError, match="plumb_bob distortion"):
        locus.cloud_from_depth(Image(depth, encoding), {**info, "d": [0.1, 0, 0, 0, 0]})
    with pytest.raises(locus.CloudLayoutError, match="expected 16UC1"):
        locus.cloud_from_depth({**vars(Image(depth, encoding)), "encoding": "rgb8"}, info)


def test_locate_and_segment_take_a_depth_image_on_the_wire(client: locus.Locus) -> None:
    h, w = 48, 64
    mm = np.full((h, w), 1000, np.uint16)
    mm[:5] = 0  # no return
    k = (50.0, 50.0, 31.5, 23.5)
    info = {"k": [50.0, 0, 31.5, 0, 50.0, 23.5, 0, 0, 1], "d": [0.0] * 5, "distortion_model": "plumb_bob"}
    client.declare_constraint(
        types_pb2.Constraint(
            object_type="depth-plane",
            kind=types_pb2.CONSTRAINT_KIND_POINT,
            epsilon=0.2,
            point=types_pb2.PointGeometry(center=types_pb2.Vec3(x=0, y=0, z=1)),
        )
    )
    from_array = client.segment("depth-plane", sensor_pose=np.eye(4), depth=mm, intrinsics=k)
    from_image = client.segment("depth-plane", sensor_pose=np.eye(4), depth=Image(mm, "16UC1", big_endian=True), intrinsics=info)
    from_metres = client.segment("depth-plane", sensor_pose=np.eye(4), depth=mm.astype(np.float32) / 1000, intrinsics=info)
    from_cloud = client.segment("depth-plane", locus.cloud_from_depth(Image(mm, "16UC1"), info), np.eye(4))
    counts = {(r.points_in, r.points_kept, r.points_nonfinite) for r in (from_array, from_image, from_metres, from_cloud)}
    assert len(counts) == 1, counts
    points_in, kept, nonfinite = counts.pop()
    assert points_in == h * w and nonfinite == 5 * w and 0 < kept < points_in - nonfinite

    # Locate takes it too: no model for the type, so NOT_FOUND once it is read.
    with pytest.raises(locus.NotFound):
        client.locate("depth-plane", sensor_pose=np.eye(4), depth=mm, intrinsics=k)
    field = "locus.v1.LocateRequest.depth"
    with pytest.raises(locus.InvalidArgument, match=rf"{field}\.intrinsics\.fx") as bad:
        client.locate("depth-plane", sensor_pose=np.eye(4), depth=mm, intrinsics=(math.nan, 50.0, 31.5, 23.5))
    assert bad.value.code.name == "INVALID_ARGUMENT"
    with pytest.raises(locus.InvalidArgument, match=rf"{field}\.intrinsics\.d: .*rectify"):
        client.locate("depth-plane", sensor_pose=np.eye(4), depth=mm, intrinsics={**info, "d": [0.1, 0, 0, 0, 0]})
    short = Image(mm, "16UC1")
    short.data = short.data[:-200]
    with pytest.raises(locus.InvalidArgument, match=rf"{field}\.data"):
        client.locate("depth-plane", sensor_pose=np.eye(4), depth=short, intrinsics=k)
    with pytest.raises(ValueError, match="not both"):
        client.locate("depth-plane", np.zeros((1, 3)), np.eye(4), depth=mm, intrinsics=k)
    with pytest.raises(ValueError, match="intrinsics"):
        client.locate("depth-plane", sensor_pose=np.eye(4), depth=mm)
    with pytest.raises(ValueError, match="uint16 millimetres or float32"):
        client.locate("depth-plane", sensor_pose=np.eye(4), depth=mm.astype(np.int32), intrinsics=k)


def test_locate_for_picking_from_one_event_and_the_crop_epsilon(client: locus.Locus) -> None:
    client.register_model("pick-box", box_stl())
    truth = yaw_pose(0.3, 0.1, BOX[2] / 2, 0.4)
    sensor = look_at((0.3, -0.25, 0.45), (0.3, 0.1, 0.0))
    points = box_view(truth, sensor)
    # One pick 3 cm from the part: a provisional source region about it,
    # with the type's ε (the default 0.12 m), until a kind is fitted. It
    # holds the parts that reach into that ball (centred within ε + r, r
    # half the box's diagonal) and crops ε + 2r, so none of them is cut.
    client.record_event("pick-box", yaw_pose(0.33, 0.1, BOX[2] / 2, 0.0), action="pick")
    (region,) = client.constraints("pick-box")
    assert region.provisional and region.role is locus.ConstraintRole.SOURCE, region
    assert region.kind is locus.ConstraintKind.POINT and region.id.startswith("pick-box/provisional-source")
    radius = math.sqrt(sum(s * s for s in BOX)) / 2
    assert region.epsilon == pytest.approx(0.12) and region.crop_epsilon == pytest.approx(0.12 + 2 * radius, abs=0.006)
    assert [c.id for c in client.constraints("pick-box", role="source")] == [region.id]
    assert client.constraints("pick-box", role=locus.ConstraintRole.TARGET) == []

    first = client.locate("pick-box", points, sensor, purpose="pick", max_instances=1)
    assert first.path is locus.LocatePath.CONSTRAINT and first.regions_searched == 1, first
    assert len(first.detections) == 1 and first.detections[0].constraint_id == region.id, first
    assert np.linalg.norm(first.detections[0].pose[:3, 3] - truth[:3, 3]) < 0.005
    everything = client.locate("pick-box", points, sensor, mode="full_scene", purpose=locus.LocatePurpose.INSPECT, resting=True)
    assert everything.path is locus.LocatePath.FULL_SCENE and everything.regions_searched == 0
    assert everything.dropped_target == 0 and len(everything.detections) == 1, everything
    with pytest.raises(ValueError, match="'grab' is not one of"):
        client.locate("pick-box", points, sensor, purpose="grab")
    with pytest.raises(ValueError, match="no filter"):
        client.constraints("pick-box", role="unspecified")

    # ConfigureObject's ε is the one every crop uses.
    client.configure_object("pick-box", 0.05)
    (region,) = client.constraints("pick-box")
    assert region.epsilon == pytest.approx(0.05) and region.crop_epsilon == pytest.approx(0.05 + 2 * radius, abs=0.006)


def test_suggest_place_sees_free_slots_in_a_depth_image(client: locus.Locus) -> None:
    client.register_model("place-box", box_stl())
    pitch = 0.12
    for slot in range(12):
        n, m = slot % 4, slot // 4
        client.record_event("place-box", yaw_pose(pitch * n, pitch * m, BOX[2] / 2, 0.3), action="place")
    (fixture,) = client.constraints("place-box", role="target")
    assert fixture.kind is locus.ConstraintKind.FIXTURE and not fixture.provisional
    # Full by the events.
    with pytest.raises(locus.FailedPrecondition):
        client.suggest_place("place-box")
    # A camera 1 m above the fixture's centre, looking down, sees an empty
    # plate (z = 0): vision frees every slot it sees.
    sensor = np.diag([1.0, -1.0, -1.0, 1.0])
    sensor[:3, 3] = (1.5 * pitch, pitch, 1.0)
    h, w, f = 96, 128, 80.0
    mm = np.full((h, w), 1000, np.uint16)
    k = (f, f, (w - 1) / 2, (h - 1) / 2)
    seen = client.suggest_place("place-box", sensor_pose=sensor, depth=mm, intrinsics=k)
    assert seen.constraint_id == fixture.id
    vision = [s for s in seen.slots if s.evidence == "vision"]
    assert len(vision) == 12 and not any(s.occupied for s in vision), seen.slots
    with pytest.raises(locus.InvalidArgument, match=r"locus\.v1\.SuggestPlaceRequest\.depth\.intrinsics\.fx"):
        client.suggest_place("place-box", sensor_pose=sensor, depth=mm, intrinsics=(math.nan, f, 63.5, 47.5))
    with pytest.raises(ValueError, match="sensor_pose"):
        client.suggest_place("place-box", depth=mm, intrinsics=k)
    with pytest.raises(ValueError, match="not both"):
        client.suggest_place("place-box", np.zeros((1, 3)), sensor, depth=mm, intrinsics=k)
