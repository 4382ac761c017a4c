"""What the client takes and returns: enums as strings, poses as 4×4 numpy
arrays, every field of each response. Each result keeps its wire message as
`raw`, for fields this wrapper does not name yet."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Optional, Union

import numpy as np
import numpy.typing as npt
from google.protobuf import timestamp_pb2

from locus import poses
from locus.v1 import context_pb2, perception_pb2, types_pb2

Matrix = npt.NDArray[np.float64]


class Action(str, Enum):
    PICK = "pick"
    PLACE = "place"
    OBSERVE = "observe"
    TELEOP = "teleop"


class ConstraintKind(str, Enum):
    POINT = "point"
    BELT = "belt"
    TABLE = "table"
    FIXTURE = "fixture"


class LocateMode(str, Enum):
    AUTO = "auto"
    FULL_SCENE = "full_scene"
    CONSTRAINTS_ONLY = "constraints_only"


class LocatePurpose(str, Enum):
    """What the caller will do with the detections (LocateRequest.purpose)."""

    #: Every constraint of the type (as INSPECT).
    UNSPECIFIED = "unspecified"
    #: Parts to pick: crop to SOURCE constraints only; on the full scene,
    #: detections in a TARGET region are dropped (``dropped_target``).
    PICK = "pick"
    #: Everything: every constraint, nothing dropped by role.
    INSPECT = "inspect"


class ConstraintRole(str, Enum):
    """What a constraint's parts are there for."""

    UNSPECIFIED = "unspecified"
    #: Learned from picks: where parts are taken from.
    SOURCE = "source"
    #: Learned from places: where parts are put (a fixture).
    TARGET = "target"
    #: Learned from observations and teleoperated poses.
    OBSERVED = "observed"


class LocatePath(str, Enum):
    UNSPECIFIED = "unspecified"
    CONSTRAINT = "constraint"
    FALLBACK = "fallback"
    FULL_SCENE = "full_scene"


class Units(str, Enum):
    METRES = "m"
    MILLIMETRES = "mm"


class ChangeType(str, Enum):
    UNSPECIFIED = "unspecified"
    CREATED = "created"
    UPDATED = "updated"
    RETIRED = "retired"


def _enum_value(enum_type: type[Enum], value: Union[str, Enum], what: str) -> Enum:
    try:
        return enum_type(value.value if isinstance(value, Enum) else str(value).lower())
    except ValueError:
        choices = ", ".join(repr(e.value) for e in enum_type)
        raise ValueError(f"{what}: {value!r} is not one of {choices}") from None


def wire_enum(enum_type: type[Enum], value: Union[str, Enum], prefix: str, wire: Any, what: str) -> Any:
    """The wire number of `value` (a member of `enum_type` or its string)."""
    member = _enum_value(enum_type, value, what)
    return wire.Value(f"{prefix}_{member.name}")


def from_wire(enum_type: type[Enum], prefix: str, wire: Any, number: int) -> Enum:
    name: str = wire.Name(number)
    try:
        return enum_type[name.removeprefix(prefix + "_")]
    except KeyError:
        raise ValueError(f"the server sent {name}, which this client does not know") from None


def to_timestamp(t: Union[dt.datetime, float, None]) -> Optional[timestamp_pb2.Timestamp]:
    """A datetime (naive means UTC) or Unix seconds as a protobuf Timestamp."""
    if t is None:
        return None
    ts = timestamp_pb2.Timestamp()
    if isinstance(t, dt.datetime):
        if t.tzinfo is None:
            t = t.replace(tzinfo=dt.timezone.utc)
        ts.FromDatetime(t)
    else:
        ts.FromNanoseconds(round(float(t) * 1e9))
    return ts


def from_timestamp(ts: timestamp_pb2.Timestamp) -> dt.datetime:
    return ts.ToDatetime(tzinfo=dt.timezone.utc)


@dataclass(frozen=True)
class Event:
    """A pose event to record (`Locus.record_events` takes these, or tuples
    of the same fields)."""

    object_type: str
    pose: poses.PoseLike
    action: Union[Action, str]
    time: Union[dt.datetime, float, None] = None
    source: str = ""

    def to_proto(self, field: str = "locus.v1.PoseEvent") -> types_pb2.PoseEvent:
        """The wire event. A value that cannot be sent is a `ValueError`
        naming the field: `field` (the event's place in the request) and
        the member, e.g. ``locus.v1.RecordEventRequest.event.action: …``."""
        for name in ("object_type", "source"):
            value = getattr(self, name)
            if not isinstance(value, str):
                raise ValueError(f"{field}.{name}: expected a str, got {type(value).__name__} {value!r}")
        pose = poses.to_proto(self.pose, f"{field}.pose")
        action = wire_enum(Action, self.action, "ACTION", types_pb2.Action, f"{field}.action")
        try:
            time = to_timestamp(self.time)
        except (TypeError, ValueError, OverflowError) as e:
            raise ValueError(f"{field}.time: expected a datetime or Unix seconds, got {self.time!r} ({e})") from None
        return types_pb2.PoseEvent(object_type=self.object_type, pose=pose, action=action, time=time, source=self.source)


@dataclass(frozen=True)
class StoredEvent:
    event_id: int
    object_type: str
    pose: Matrix
    action: Action
    #: The event's time (the server stamps one when it was not given).
    time: Optional[dt.datetime]
    source: str
    raw: types_pb2.StoredEvent = field(repr=False)

    @classmethod
    def from_proto(cls, m: types_pb2.StoredEvent) -> StoredEvent:
        e = m.event
        return cls(
            event_id=m.event_id,
            object_type=e.object_type,
            pose=poses.from_proto(e.pose),
            action=Action(from_wire(Action, "ACTION", types_pb2.Action, e.action)),
            time=from_timestamp(e.time) if e.HasField("time") else None,
            source=e.source,
            raw=m,
        )


@dataclass(frozen=True)
class RecordEventsResult:
    recorded: int
    first_event_id: int
    last_event_id: int


@dataclass(frozen=True)
class FixtureSlot:
    n: int
    m: int
    position: npt.NDArray[np.float64]
    occupied: bool
    order: int


@dataclass(frozen=True)
class PointGeometry:
    """Eq. (1): the ball of radius ε about `center`."""

    center: npt.NDArray[np.float64]


@dataclass(frozen=True)
class BeltGeometry:
    """Eq. (2): `point` + t·`direction`, t in [t_min, t_max], thickened by ε."""

    point: npt.NDArray[np.float64]
    direction: npt.NDArray[np.float64]
    t_min: float
    t_max: float


@dataclass(frozen=True)
class TableGeometry:
    """Eq. (3): `point` + a·`axis_u` + b·`axis_w` over the extents, ±ε along `normal`."""

    point: npt.NDArray[np.float64]
    normal: npt.NDArray[np.float64]
    axis_u: npt.NDArray[np.float64]
    axis_w: npt.NDArray[np.float64]
    u_min: float
    u_max: float
    w_min: float
    w_max: float


@dataclass(frozen=True)
class FixtureGeometry:
    """Eq. (4): grid nodes `origin` + n·`span1` + m·`span2`; `slots` in fill order."""

    origin: npt.NDArray[np.float64]
    span1: npt.NDArray[np.float64]
    span2: npt.NDArray[np.float64]
    n_min: int
    n_max: int
    m_min: int
    m_max: int
    slots: list[FixtureSlot]


Geometry = Union[PointGeometry, BeltGeometry, TableGeometry, FixtureGeometry, None]


def _geometry(c: types_pb2.Constraint) -> Geometry:
    v = poses.vec3
    which = c.WhichOneof("geometry")
    if which == "point":
        return PointGeometry(center=v(c.point.center))
    if which == "belt":
        b = c.belt
        return BeltGeometry(point=v(b.point), direction=v(b.direction), t_min=b.t_min, t_max=b.t_max)
    if which == "table":
        t = c.table
        return TableGeometry(
            point=v(t.point), normal=v(t.normal), axis_u=v(t.axis_u), axis_w=v(t.axis_w),
            u_min=t.u_min, u_max=t.u_max, w_min=t.w_min, w_max=t.w_max,
        )  # fmt: skip
    if which == "fixture":
        f = c.fixture
        slots = [FixtureSlot(n=s.n, m=s.m, position=v(s.position), occupied=s.occupied, order=s.order) for s in f.slots]
        return FixtureGeometry(
            origin=v(f.origin), span1=v(f.span1), span2=v(f.span2),
            n_min=f.n_min, n_max=f.n_max, m_min=f.m_min, m_max=f.m_max, slots=slots,
        )  # fmt: skip
    return None


@dataclass(frozen=True)
class Constraint:
    id: str
    object_type: str
    kind: ConstraintKind
    structured: bool
    #: The stable pose of a structured constraint, else None.
    stable_pose_id: Optional[int]
    epsilon: float
    support: int
    first_seen: Optional[dt.datetime]
    last_seen: Optional[dt.datetime]
    #: "learned" or "declared".
    origin: str
    rms_residual: float
    geometry: Geometry
    role: ConstraintRole
    #: The ε the crop uses (metres): learned from the members for a learned
    #: constraint of a type with a model, else `epsilon`. Set by
    #: `Locus.constraints()` only (0 from a watch, and for a retired one).
    crop_epsilon: float
    #: A provisional region from a single event, served until a kind is
    #: fitted (never stored).
    provisional: bool
    raw: types_pb2.Constraint = field(repr=False)

    @classmethod
    def from_proto(cls, c: types_pb2.Constraint) -> Constraint:
        origin = types_pb2.ConstraintOrigin.Name(c.origin).removeprefix("CONSTRAINT_ORIGIN_").lower()
        return cls(
            id=c.id,
            object_type=c.object_type,
            kind=ConstraintKind(from_wire(ConstraintKind, "CONSTRAINT_KIND", types_pb2.ConstraintKind, c.kind)),
            structured=c.structured,
            stable_pose_id=c.stable_pose_id if c.structured else None,
            epsilon=c.epsilon,
            support=c.support,
            first_seen=from_timestamp(c.first_seen) if c.HasField("first_seen") else None,
            last_seen=from_timestamp(c.last_seen) if c.HasField("last_seen") else None,
            origin=origin,
            rms_residual=c.rms_residual,
            geometry=_geometry(c),
            role=ConstraintRole(from_wire(ConstraintRole, "CONSTRAINT_ROLE", types_pb2.ConstraintRole, c.role)),
            crop_epsilon=c.crop_epsilon,
            provisional=c.provisional,
            raw=c,
        )


@dataclass(frozen=True)
class ConstraintChange:
    type: ChangeType
    constraint: Constraint


@dataclass(frozen=True)
class StablePose:
    id: int
    object_type: str
    #: "learned" or "predicted".
    source: str
    axis_in_object: npt.NDArray[np.float64]
    support_normal: npt.NDArray[np.float64]
    count: int
    spread: float
    normal_estimated: bool
    example: Optional[Matrix]
    probability: float
    com_height: float
    raw: types_pb2.StablePose = field(repr=False)

    @classmethod
    def from_proto(cls, p: types_pb2.StablePose) -> StablePose:
        return cls(
            id=p.id,
            object_type=p.object_type,
            source=types_pb2.StablePoseSource.Name(p.source).removeprefix("STABLE_POSE_SOURCE_").lower(),
            axis_in_object=poses.vec3(p.axis_in_object),
            support_normal=poses.vec3(p.support_normal),
            count=p.count,
            spread=p.spread,
            normal_estimated=p.normal_estimated,
            example=poses.from_proto(p.example) if p.HasField("example") else None,
            probability=p.probability,
            com_height=p.com_height,
            raw=p,
        )


@dataclass(frozen=True)
class StablePoses:
    """Learned (from events) and predicted (from the CAD model) stable poses."""

    learned: list[StablePose]
    predicted: list[StablePose]
    prediction_note: str
    raw: context_pb2.GetStablePosesResponse = field(repr=False)


@dataclass(frozen=True)
class ModelInfo:
    object_type: str
    diameter: float
    triangles: int
    surface_points: int
    voting_points: int
    preparation_ms: float
    registered_at: Optional[dt.datetime]
    predicted_stable_poses: int
    raw: perception_pb2.ModelInfo = field(repr=False)

    @classmethod
    def from_proto(cls, m: perception_pb2.ModelInfo) -> ModelInfo:
        return cls(
            object_type=m.object_type,
            diameter=m.diameter,
            triangles=m.triangles,
            surface_points=m.surface_points,
            voting_points=m.voting_points,
            preparation_ms=m.preparation_ms,
            registered_at=from_timestamp(m.registered_at) if m.HasField("registered_at") else None,
            predicted_stable_poses=m.predicted_stable_poses,
            raw=m,
        )


@dataclass(frozen=True)
class Detection:
    #: world_from_object, 4×4.
    pose: Matrix
    score: float
    stable_pose_id: Optional[int]
    #: The constraint whose crop it was found in; "" on the full scene.
    constraint_id: str
    yaw_observable: bool
    raw: perception_pb2.Detection = field(repr=False)

    @classmethod
    def from_proto(cls, d: perception_pb2.Detection) -> Detection:
        return cls(
            pose=poses.from_proto(d.pose),
            score=d.score,
            stable_pose_id=d.stable_pose_id if d.has_stable_pose else None,
            constraint_id=d.constraint_id,
            yaw_observable=d.yaw_observable,
            raw=d,
        )


@dataclass(frozen=True)
class Timings:
    segment_ms: float
    estimate_ms: float
    refine_ms: float
    total_ms: float


@dataclass(frozen=True)
class LocateResult:
    detections: list[Detection]
    path: LocatePath
    timings: Timings
    #: Points in the cloud, finite or not.
    points_in: int
    #: Points searched, summed over the searches: each crop's, then the full
    #: scene's on the fallback path, so a fallback gives more than `points_in`.
    points_searched: int
    dropped_stable_pose: int
    dropped_blacklist: int
    #: PICK: detections dropped on the full scene as parts already placed.
    dropped_target: int
    #: Constraint regions searched (0 on the full scene alone).
    regions_searched: int
    raw: perception_pb2.LocateResponse = field(repr=False)

    @classmethod
    def from_proto(cls, r: perception_pb2.LocateResponse) -> LocateResult:
        t = r.timings
        return cls(
            detections=[Detection.from_proto(d) for d in r.detections],
            path=LocatePath(from_wire(LocatePath, "LOCATE_PATH", perception_pb2.LocatePath, r.path)),
            timings=Timings(segment_ms=t.segment_ms, estimate_ms=t.estimate_ms, refine_ms=t.refine_ms, total_ms=t.total_ms),
            points_in=r.points_in,
            points_searched=r.points_searched,
            dropped_stable_pose=r.dropped_stable_pose,
            dropped_blacklist=r.dropped_blacklist,
            dropped_target=r.dropped_target,
            regions_searched=r.regions_searched,
            raw=r,
        )


@dataclass(frozen=True)
class Region:
    constraint_id: str
    kind: ConstraintKind
    point_count: int
    #: World-frame (N, 3) points, when asked for.
    points: Optional[npt.NDArray[np.float32]]


@dataclass(frozen=True)
class SegmentResult:
    regions: list[Region]
    points_in: int
    points_kept: int
    points_nonfinite: int
    segment_ms: float
    raw: perception_pb2.SegmentResponse = field(repr=False)


@dataclass(frozen=True)
class OutcomeResult:
    #: Success: the recorded event's id, else None.
    event_id: Optional[int]
    #: Failure: when the blacklist entry ends, else None.
    blacklisted_until: Optional[dt.datetime]


@dataclass(frozen=True)
class SlotState:
    """One slot of a target fixture, as SuggestPlace sees it."""

    index: int
    n: int
    m: int
    #: Where a part placed in it is (the learned place height), world frame.
    position: npt.NDArray[np.float64]
    occupied: bool
    #: "events" or "vision".
    evidence: str
    #: Vision: points seen above the slot in the part's height band.
    points: int

    @classmethod
    def from_proto(cls, s: perception_pb2.SlotState) -> SlotState:
        evidence = perception_pb2.SlotEvidence.Name(s.evidence).removeprefix("SLOT_EVIDENCE_").lower()
        return cls(s.index, s.n, s.m, poses.vec3(s.position), s.occupied, evidence, s.points)


@dataclass(frozen=True)
class PlaceSuggestion:
    """Where to place the next part: a slot of the type's target fixture."""

    #: world_from_object, 4×4.
    pose: Matrix
    constraint_id: str
    slot_index: int
    #: Every slot, in the learned fill order.
    slots: list[SlotState]
    raw: perception_pb2.SuggestPlaceResponse = field(repr=False)

    @classmethod
    def from_proto(cls, r: perception_pb2.SuggestPlaceResponse) -> PlaceSuggestion:
        return cls(
            pose=poses.from_proto(r.pose),
            constraint_id=r.constraint_id,
            slot_index=r.slot_index,
            slots=[SlotState.from_proto(s) for s in r.slots],
            raw=r,
        )
