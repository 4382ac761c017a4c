"""Python client of Locus, the vision-context service for robot cells.

    import locus
    with locus.Locus("127.0.0.1:50051") as cell:
        cell.record_event("rotorcap", (0.12, 0.22, 0.81), (0, 0, 0, 1), "pick")
        result = cell.locate("rotorcap", points_hw3, sensor_pose_4x4)

`locus.v1` holds the generated gRPC stubs, for anything the wrapper does not
cover.
"""

from locus.client import ConstraintWatch, Locus
from locus.cloud import CloudLayoutError, cloud_from_depth, cloud_from_pointcloud2, depth_to_proto
from locus.errors import (
    Cancelled,
    DeadlineExceeded,
    FailedPrecondition,
    Internal,
    InvalidArgument,
    LocusError,
    NotFound,
    PermissionDenied,
    ResourceExhausted,
    Unauthenticated,
    Unavailable,
)
from locus.poses import matrix_from_quaternion, quaternion_from_matrix
from locus.types import (
    Action,
    BeltGeometry,
    ChangeType,
    Constraint,
    ConstraintChange,
    ConstraintKind,
    ConstraintRole,
    Detection,
    Event,
    FixtureGeometry,
    FixtureSlot,
    LocateMode,
    LocatePath,
    LocatePurpose,
    LocateResult,
    ModelInfo,
    OutcomeResult,
    PlaceSuggestion,
    PointGeometry,
    RecordEventsResult,
    Region,
    SegmentResult,
    SlotState,
    StablePose,
    StablePoses,
    StoredEvent,
    TableGeometry,
    Timings,
    Units,
)

__version__ = "0.1.0"

__all__ = [
    "Action",
    "BeltGeometry",
    "Cancelled",
    "ChangeType",
    "CloudLayoutError",
    "Constraint",
    "ConstraintChange",
    "ConstraintKind",
    "ConstraintRole",
    "ConstraintWatch",
    "DeadlineExceeded",
    "Detection",
    "Event",
    "FailedPrecondition",
    "FixtureGeometry",
    "FixtureSlot",
    "Internal",
    "InvalidArgument",
    "LocateMode",
    "LocatePath",
    "LocatePurpose",
    "LocateResult",
    "Locus",
    "LocusError",
    "ModelInfo",
    "NotFound",
    "OutcomeResult",
    "PlaceSuggestion",
    "PermissionDenied",
    "PointGeometry",
    "RecordEventsResult",
    "Region",
    "ResourceExhausted",
    "SegmentResult",
    "SlotState",
    "StablePose",
    "StablePoses",
    "StoredEvent",
    "TableGeometry",
    "Timings",
    "Unauthenticated",
    "Unavailable",
    "Units",
    "cloud_from_depth",
    "depth_to_proto",
    "cloud_from_pointcloud2",
    "matrix_from_quaternion",
    "quaternion_from_matrix",
]
