"""`Locus`: a typed, blocking client for one Locus server."""

from __future__ import annotations

import datetime as dt
import sys
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, Optional, TypeVar, Union

import grpc
from google.protobuf import duration_pb2

from locus import cloud, poses
from locus.errors import InvalidArgument, LocusError, from_rpc_error
from locus.types import (
    Action,
    ChangeType,
    Constraint,
    ConstraintChange,
    ConstraintKind,
    ConstraintRole,
    Event,
    LocateMode,
    LocatePurpose,
    LocateResult,
    ModelInfo,
    OutcomeResult,
    PlaceSuggestion,
    RecordEventsResult,
    Region,
    SegmentResult,
    StablePose,
    StablePoses,
    StoredEvent,
    Units,
    from_timestamp,
    from_wire,
    to_timestamp,
    wire_enum,
)
from locus.v1 import context_pb2, context_pb2_grpc, perception_pb2, perception_pb2_grpc, types_pb2

T = TypeVar("T")
# The number of the `cloud` field of LocateRequest and SegmentRequest.
LOCATE_CLOUD_FIELD = perception_pb2.LocateRequest.DESCRIPTOR.fields_by_name["cloud"].number
SEGMENT_CLOUD_FIELD = perception_pb2.SegmentRequest.DESCRIPTOR.fields_by_name["cloud"].number
SUGGEST_CLOUD_FIELD = perception_pb2.SuggestPlaceRequest.DESCRIPTOR.fields_by_name["cloud"].number
PathOrBytes = Union[str, Path, bytes]
EventLike = Union[Event, tuple[Any, ...]]


def _read(value: Optional[PathOrBytes]) -> Optional[bytes]:
    if value is None or isinstance(value, bytes):
        return value
    return Path(value).read_bytes()


class ConstraintWatch:
    """An iterator of constraint changes; `cancel()` (or leaving a `with`
    block) ends the stream."""

    def __init__(self, call: Any) -> None:
        self._call = call

    def __iter__(self) -> Iterator[ConstraintChange]:
        return self

    def __next__(self) -> ConstraintChange:
        try:
            change: context_pb2.ConstraintChange = next(self._call)
        except grpc.RpcError as e:
            if isinstance(e, grpc.Call) and e.code() == grpc.StatusCode.CANCELLED:
                raise StopIteration from None
            raise from_rpc_error(e) from None
        return ConstraintChange(
            type=ChangeType(from_wire(ChangeType, "CHANGE_TYPE", context_pb2.ChangeType, change.type)),
            constraint=Constraint.from_proto(change.constraint),
        )

    def cancel(self) -> None:
        self._call.cancel()

    def __enter__(self) -> ConstraintWatch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.cancel()


class Locus:
    """A connection to one Locus server.

    `url` is ``host:port``, ``http://host:port`` or ``https://host:port``
    (TLS; `ca` is the PEM of the CA that signed the server's certificate,
    `cert` and `key` a client certificate for mutual TLS). `token` is sent
    as ``authorization: Bearer <token>`` with every call. `timeout` is each
    call's deadline in seconds (None: no deadline). Paths or PEM bytes both
    work for `ca`, `cert` and `key`.

    Every call raises a `locus.LocusError` subclass (with `.code` and
    `.message`) when the server answers with an error, and `ValueError` for
    input it can tell is wrong before sending.
    """

    def __init__(
        self,
        url: str = "127.0.0.1:50051",
        token: Optional[str] = None,
        ca: Optional[PathOrBytes] = None,
        cert: Optional[PathOrBytes] = None,
        key: Optional[PathOrBytes] = None,
        timeout: Optional[float] = None,
    ) -> None:
        options = [("grpc.max_send_message_length", -1), ("grpc.max_receive_message_length", -1)]
        if url.startswith("https://"):
            target = url.removeprefix("https://").rstrip("/")
            if (cert is None) != (key is None):
                raise ValueError("cert and key go together (mutual TLS)")
            creds = grpc.ssl_channel_credentials(
                root_certificates=_read(ca), private_key=_read(key), certificate_chain=_read(cert)
            )
            self._channel = grpc.secure_channel(target, creds, options=options)
        else:
            if ca is not None or cert is not None or key is not None:
                raise ValueError("ca, cert and key need an https:// url")
            target = url.removeprefix("http://").rstrip("/")
            self._channel = grpc.insecure_channel(target, options=options)
        if token is not None and not token.strip():
            raise ValueError("token is empty")
        self._metadata: Optional[tuple[tuple[str, str], ...]] = (("authorization", f"Bearer {token.strip()}"),) if token else None
        self._timeout = timeout
        self._context = context_pb2_grpc.ContextStub(self._channel)
        self._perception = perception_pb2_grpc.PerceptionStub(self._channel)
        # Locate and Segment take requests serialized by cloud.encode_request.
        self._locate_bytes = self._channel.unary_unary(
            "/locus.v1.Perception/Locate", request_serializer=None, response_deserializer=perception_pb2.LocateResponse.FromString
        )
        self._suggest_bytes = self._channel.unary_unary(
            "/locus.v1.Perception/SuggestPlace",
            request_serializer=None,
            response_deserializer=perception_pb2.SuggestPlaceResponse.FromString,
        )
        self._segment_bytes = self._channel.unary_unary(
            "/locus.v1.Perception/Segment",
            request_serializer=None,
            response_deserializer=perception_pb2.SegmentResponse.FromString,
        )

    # --- plumbing ------------------------------------------------------------

    def _call(self, method: Callable[..., T], request: Any) -> T:
        try:
            return method(request, timeout=self._timeout, metadata=self._metadata)
        except grpc.RpcError as e:
            raise from_rpc_error(e) from None

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> Locus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def ping(self) -> str:
        """A no-op round trip; the server's version."""
        return self._call(self._context.Ping, context_pb2.PingRequest()).version

    # --- events --------------------------------------------------------------

    def record_event(
        self,
        object_type: str,
        position: Any,
        orientation_xyzw: Any = (0.0, 0.0, 0.0, 1.0),
        action: Union[Action, str] = Action.PICK,
        source: str = "",
        time: Union[dt.datetime, float, None] = None,
    ) -> int:
        """Records one pose event (world_from_object); returns its id once durable.

        `position` may also be a 4×4 pose, in which case `orientation_xyzw`
        is ignored.
        """
        pose: poses.PoseLike = position if _is_matrix(position) else (position, orientation_xyzw)
        event = Event(object_type, pose, action, time, source)
        return self._call(self._context.RecordEvent, _event_request(event)).event_id

    def record_events(self, events: Iterable[EventLike]) -> RecordEventsResult:
        """Bulk import in order: `Event`s or ``(object_type, pose, action[, time[, source]])``
        tuples, streamed as the iterable gives them.

        The first invalid one ends the stream; those before it are stored,
        and `InvalidArgument` names its index (from 0) and field, whether
        the client found it (``event #3 of the stream (the 3 before it are
        stored): locus.v1.RecordEventRequest.event.action: 'jump' is not one
        of …``) or the server did (a quaternion that is not unit). An
        exception the iterable itself raises ends the stream the same way
        and is raised as it is."""
        items = iter(events)
        failed: list[tuple[int, Exception, bool]] = []

        def requests() -> Iterator[context_pb2.RecordEventRequest]:
            # Nothing may escape: grpc would report it as an opaque UNKNOWN
            # "Exception iterating requests!". End the stream instead and
            # raise once the server has answered.
            index = 0
            while True:
                try:
                    item = next(items)
                except StopIteration:
                    return
                except Exception as e:  # the caller's iterable failed
                    failed.append((index, e, False))
                    return
                try:
                    request = _event_request(item)
                except ValueError as e:
                    failed.append((index, e, True))
                    return
                yield request
                index += 1

        r = self._call(self._context.RecordEvents, requests())
        if failed:
            index, error, invalid = failed[0]
            stored = f"the {r.recorded} before it are stored"
            if invalid:
                raise InvalidArgument(
                    grpc.StatusCode.INVALID_ARGUMENT, f"event #{index} of the stream ({stored}): {error}"
                ) from error
            if sys.version_info >= (3, 11):
                error.add_note(f"locus: raised by the iterable at event #{index} of the stream; {stored}")
            raise error
        return RecordEventsResult(r.recorded, r.first_event_id, r.last_event_id)

    def list_events(
        self,
        object_type: Optional[str] = None,
        since: Union[dt.datetime, float, None] = None,
        until: Union[dt.datetime, float, None] = None,
        page_size: int = 1000,
    ) -> Iterator[StoredEvent]:
        """Stored events in id order, fetched a page at a time as you iterate."""
        token = ""
        while True:
            request = context_pb2.ListEventsRequest(
                object_type=object_type or "",
                page_size=page_size,
                page_token=token,
                since=to_timestamp(since),
                until=to_timestamp(until),
            )
            page = self._call(self._context.ListEvents, request)
            for e in page.events:
                yield StoredEvent.from_proto(e)
            if not page.next_page_token:
                return
            token = page.next_page_token

    # --- learned state -------------------------------------------------------

    def constraints(
        self,
        object_type: Optional[str] = None,
        kind: Union[ConstraintKind, str, None] = None,
        role: Union[ConstraintRole, str, None] = None,
        include_retired: bool = False,
    ) -> list[Constraint]:
        """Learned and declared constraints, and provisional regions,
        optionally of one type, kind and role ("source", "target",
        "observed"). Each has the ε its crop uses in `crop_epsilon`."""
        wire_kind = types_pb2.CONSTRAINT_KIND_UNSPECIFIED
        if kind is not None:
            wire_kind = wire_enum(ConstraintKind, kind, "CONSTRAINT_KIND", types_pb2.ConstraintKind, "kind")
        wire_role = types_pb2.CONSTRAINT_ROLE_UNSPECIFIED
        if role is not None:
            wire_role = wire_enum(ConstraintRole, role, "CONSTRAINT_ROLE", types_pb2.ConstraintRole, "role")
            if wire_role == types_pb2.CONSTRAINT_ROLE_UNSPECIFIED:
                raise ValueError("role: 'unspecified' is no filter; give None for every role")
        request = context_pb2.ListConstraintsRequest(
            object_type=object_type or "",
            kind=wire_kind,
            include_retired=include_retired,
            role=wire_role,
        )
        return [Constraint.from_proto(c) for c in self._call(self._context.ListConstraints, request).constraints]

    def stable_poses(self, object_type: str) -> StablePoses:
        r = self._call(self._context.GetStablePoses, context_pb2.GetStablePosesRequest(object_type=object_type))
        return StablePoses(
            learned=[StablePose.from_proto(p) for p in r.stable_poses],
            predicted=[StablePose.from_proto(p) for p in r.predicted_stable_poses],
            prediction_note=r.prediction_note,
            raw=r,
        )

    def watch_constraints(self, object_type: Optional[str] = None, send_initial: bool = True) -> ConstraintWatch:
        """Constraint changes as they happen (with `send_initial`, every current
        constraint first, as CREATED). Iterate it; `cancel()` it to stop."""
        request = context_pb2.WatchConstraintsRequest(object_type=object_type or "", send_initial=send_initial)
        # No deadline: a watch lasts until cancelled.
        return ConstraintWatch(self._context.WatchConstraints(request, metadata=self._metadata))

    def declare_constraint(self, constraint: types_pb2.Constraint) -> Constraint:
        """Adds a region drawn by hand (a `locus.v1.Constraint` with
        object_type, kind and the geometry matching it)."""
        request = context_pb2.DeclareConstraintRequest(constraint=constraint)
        return Constraint.from_proto(self._call(self._context.DeclareConstraint, request).constraint)

    def configure_object(self, object_type: str, epsilon: float) -> float:
        """Sets the member threshold ε (metres) of a type; returns it."""
        request = context_pb2.ConfigureObjectRequest(object_type=object_type, epsilon=epsilon)
        return self._call(self._context.ConfigureObject, request).epsilon

    def forget_object(self, object_type: str) -> context_pb2.ForgetObjectResponse:
        """Deletes everything of one object type."""
        return self._call(self._context.ForgetObject, context_pb2.ForgetObjectRequest(object_type=object_type))

    # --- models --------------------------------------------------------------

    def register_model(self, object_type: str, path_or_bytes: PathOrBytes, units: Union[Units, str] = Units.METRES) -> ModelInfo:
        """Uploads an STL or PLY mesh (a path or its bytes) in `units` ("m" or "mm")."""
        mesh = _read(path_or_bytes)
        assert mesh is not None
        request = perception_pb2.RegisterModelRequest(
            object_type=object_type,
            mesh=mesh,
            units=wire_enum(Units, units, "LENGTH_UNIT", perception_pb2.LengthUnit, "units"),
        )
        return ModelInfo.from_proto(self._call(self._perception.RegisterModel, request).model)

    def models(self) -> list[ModelInfo]:
        return [
            ModelInfo.from_proto(m) for m in self._call(self._perception.ListModels, perception_pb2.ListModelsRequest()).models
        ]

    # --- perception ----------------------------------------------------------

    def segment(
        self,
        object_type: str,
        points: Optional[cloud.PointsLike] = None,
        sensor_pose: Optional[poses.PoseLike] = None,
        return_points: bool = False,
        *,
        depth: Any = None,
        intrinsics: Optional[cloud.IntrinsicsLike] = None,
    ) -> SegmentResult:
        """Crops a sensor-frame cloud (or a depth image, see `locate`) to the
        type's constraints, per region."""
        if sensor_pose is None:
            raise ValueError("segment: sensor_pose is required")
        head = perception_pb2.SegmentRequest(
            object_type=object_type,
            sensor_pose=poses.to_proto(sensor_pose, "sensor_pose"),
            return_points=return_points,
        )
        request = _with_points(head, SEGMENT_CLOUD_FIELD, points, depth, intrinsics)
        r: perception_pb2.SegmentResponse = self._call(self._segment_bytes, request)
        regions = [
            Region(
                constraint_id=g.constraint_id,
                kind=ConstraintKind(from_wire(ConstraintKind, "CONSTRAINT_KIND", types_pb2.ConstraintKind, g.kind)),
                point_count=g.point_count,
                points=cloud.from_proto(g.points) if g.HasField("points") else None,
            )
            for g in r.regions
        ]
        return SegmentResult(regions, r.points_in, r.points_kept, r.points_nonfinite, r.segment_ms, r)

    def locate(
        self,
        object_type: str,
        points: Optional[cloud.PointsLike] = None,
        sensor_pose: Optional[poses.PoseLike] = None,
        mode: Union[LocateMode, str] = LocateMode.AUTO,
        max_instances: int = 0,
        *,
        purpose: Union[LocatePurpose, str] = LocatePurpose.UNSPECIFIED,
        resting: bool = False,
        depth: Any = None,
        intrinsics: Optional[cloud.IntrinsicsLike] = None,
    ) -> LocateResult:
        """Every instance of `object_type` in the cloud, best first.

        `points`: numpy (N, 3) or (H, W, 3) in the sensor frame, metres, NaN
        for no return (or a `locus.v1.PointCloud`). Or, instead, `depth`: a
        numpy (H, W) depth image, uint16 millimetres or float32 metres (or a
        ``sensor_msgs/Image``-like object), with `intrinsics` (fx, fy, cx,
        cy) or a ``CameraInfo``-like object: 2–4 bytes a pixel on the wire
        instead of 12, unprojected by the server. `sensor_pose`:
        world_from_sensor, a 4×4 or a (position, quaternion_xyzw) pair.
        `mode`: "auto", "full_scene" or "constraints_only". `max_instances`
        0 means 16; with 1 the regions are searched in order of prior and the
        search stops at the first detection. `purpose`: "pick" crops to the
        source constraints only and drops parts already placed (in a target
        region) on the full scene; "inspect" (or "unspecified") searches
        every constraint. `resting`: the parts rest on supports (not a bin),
        so a full-scene detection in none of the stable poses predicted from
        the CAD is dropped (`dropped_stable_pose`).
        """
        if sensor_pose is None:
            raise ValueError("locate: sensor_pose is required")
        head = perception_pb2.LocateRequest(
            object_type=object_type,
            sensor_pose=poses.to_proto(sensor_pose, "sensor_pose"),
            mode=wire_enum(LocateMode, mode, "LOCATE_MODE", perception_pb2.LocateMode, "mode"),
            max_instances=max_instances,
            purpose=wire_enum(LocatePurpose, purpose, "LOCATE_PURPOSE", perception_pb2.LocatePurpose, "purpose"),
            resting=resting,
        )
        request = _with_points(head, LOCATE_CLOUD_FIELD, points, depth, intrinsics)
        r: perception_pb2.LocateResponse = self._call(self._locate_bytes, request)
        return LocateResult.from_proto(r)

    def report_outcome(
        self,
        object_type: str,
        pose: Any,
        success: bool,
        action: Union[Action, str] = Action.PICK,
        source: str = "",
        time: Union[dt.datetime, float, None] = None,
        blacklist_radius: float = 0.0,
        blacklist_ttl: Optional[float] = None,
        blacklist_angle: float = 0.0,
    ) -> OutcomeResult:
        """Closes the loop on a detection (or a pose): success records a pose
        event, failure blacklists the pose for `blacklist_ttl` seconds
        (None: the server's 10 minutes) within `blacklist_radius` metres and
        `blacklist_angle` radians (0: the server's defaults)."""
        world_from_object = pose.pose if hasattr(pose, "pose") and hasattr(pose, "score") else pose
        ttl = None
        if blacklist_ttl is not None:
            ttl = duration_pb2.Duration()
            ttl.FromNanoseconds(round(blacklist_ttl * 1e9))
        request = perception_pb2.ReportOutcomeRequest(
            object_type=object_type,
            pose=poses.to_proto(world_from_object, "locus.v1.ReportOutcomeRequest.pose"),
            outcome=perception_pb2.OUTCOME_SUCCESS if success else perception_pb2.OUTCOME_FAILURE,
            action=wire_enum(Action, action, "ACTION", types_pb2.Action, "action"),
            time=to_timestamp(time),
            source=source,
            blacklist_radius=blacklist_radius,
            blacklist_ttl=ttl,
            blacklist_angle=blacklist_angle,
        )
        r = self._call(self._perception.ReportOutcome, request)
        return OutcomeResult(
            event_id=r.event_id if success else None,
            blacklisted_until=from_timestamp(r.blacklisted_until) if r.HasField("blacklisted_until") else None,
        )

    def suggest_place(
        self,
        object_type: str,
        points: Optional[cloud.PointsLike] = None,
        sensor_pose: Optional[poses.PoseLike] = None,
        *,
        depth: Any = None,
        intrinsics: Optional[cloud.IntrinsicsLike] = None,
    ) -> PlaceSuggestion:
        """Where to place the next part: the next free slot of the type's
        target fixture, in the learned fill order. With a frame of the cell
        (a cloud, or a `depth` image with its `intrinsics`, as for `locate`)
        and its `sensor_pose`, occupancy is checked by vision. Raises
        `NotFound` when the type has no target fixture, `FailedPrecondition`
        when no slot is free."""
        if points is None and depth is None:
            if intrinsics is not None:
                raise ValueError("suggest_place: intrinsics go with a depth image")
            request = perception_pb2.SuggestPlaceRequest(object_type=object_type)
            r: perception_pb2.SuggestPlaceResponse = self._call(self._perception.SuggestPlace, request)
            return PlaceSuggestion.from_proto(r)
        if sensor_pose is None:
            raise ValueError("suggest_place: a frame (cloud or depth) needs its sensor_pose")
        head = perception_pb2.SuggestPlaceRequest(object_type=object_type, sensor_pose=poses.to_proto(sensor_pose, "sensor_pose"))
        body = _with_points(head, SUGGEST_CLOUD_FIELD, points, depth, intrinsics)
        return PlaceSuggestion.from_proto(self._call(self._suggest_bytes, body))


def _with_points(
    head: Any, cloud_field: int, points: Optional[cloud.PointsLike], depth: Any, intrinsics: Optional[cloud.IntrinsicsLike]
) -> bytes:
    """The serialized request: `head` with either the cloud or the depth image."""
    if depth is not None:
        if points is not None:
            raise ValueError("give points or depth, not both")
        if intrinsics is None:
            raise ValueError("depth needs its intrinsics: (fx, fy, cx, cy) or a CameraInfo")
        head.depth.CopyFrom(cloud.depth_to_proto(depth, intrinsics))
        return bytes(head.SerializeToString())
    if points is None:
        raise ValueError("give points (a cloud) or depth (with intrinsics)")
    return cloud.encode_request(head.SerializeToString(), cloud_field, points)


def _event_request(item: Any) -> context_pb2.RecordEventRequest:
    """One event for RecordEvent(s): an `Event`, or a tuple of its fields;
    anything else is a `ValueError` naming the field."""
    field = "locus.v1.RecordEventRequest.event"
    if isinstance(item, Event):
        event = item
    elif isinstance(item, (tuple, list)) and 3 <= len(item) <= 5:
        event = Event(*item)
    else:
        raise ValueError(
            f"{field}: expected a locus.Event or an (object_type, pose, action[, time[, source]]) tuple, "
            f"got {type(item).__name__}" + (f" of {len(item)}" if isinstance(item, (tuple, list)) else "")
        )
    return context_pb2.RecordEventRequest(event=event.to_proto(field))


def _is_matrix(value: Any) -> bool:
    shape = getattr(value, "shape", None)
    if shape is not None:
        return tuple(shape) == (4, 4)
    return (
        isinstance(value, (list, tuple)) and len(value) == 4 and all(isinstance(r, (list, tuple)) and len(r) == 4 for r in value)
    )


__all__ = ["ConstraintWatch", "Locus", "LocusError"]
