"""Exceptions of the Locus client: one per gRPC status code the server uses."""

from __future__ import annotations

import grpc


class LocusError(Exception):
    """The server answered with an error status.

    `code` is the gRPC status code, `code_name` its canonical name (e.g.
    ``"INVALID_ARGUMENT"``), and `message` the server's message, which names
    the offending field (``locus.v1.RecordEventRequest.event.pose.orientation: …``).
    """

    code: grpc.StatusCode = grpc.StatusCode.UNKNOWN

    def __init__(self, code: grpc.StatusCode, message: str) -> None:
        super().__init__(f"{code.name}: {message}")
        self.code = code
        self.message = message

    @property
    def code_name(self) -> str:
        return self.code.name


class InvalidArgument(LocusError):
    """A field of the request is missing or out of range."""


class NotFound(LocusError):
    """The object type (or its model) is unknown."""


class FailedPrecondition(LocusError):
    """The call needs state the server does not have yet (e.g. constraints)."""


class ResourceExhausted(LocusError):
    """A server limit: message size, points, models, queue."""


class Unauthenticated(LocusError):
    """No token, or one the server does not know."""


class PermissionDenied(LocusError):
    """The token may not make this call."""


class Unavailable(LocusError):
    """The server cannot be reached, or is shutting down."""


class DeadlineExceeded(LocusError):
    """The call's deadline passed."""


class Cancelled(LocusError):
    """The call was cancelled."""


class Internal(LocusError):
    """A bug or a broken store on the server."""


_BY_CODE: dict[grpc.StatusCode, type[LocusError]] = {
    grpc.StatusCode.INVALID_ARGUMENT: InvalidArgument,
    grpc.StatusCode.OUT_OF_RANGE: InvalidArgument,
    grpc.StatusCode.NOT_FOUND: NotFound,
    grpc.StatusCode.FAILED_PRECONDITION: FailedPrecondition,
    grpc.StatusCode.RESOURCE_EXHAUSTED: ResourceExhausted,
    grpc.StatusCode.UNAUTHENTICATED: Unauthenticated,
    grpc.StatusCode.PERMISSION_DENIED: PermissionDenied,
    grpc.StatusCode.UNAVAILABLE: Unavailable,
    grpc.StatusCode.DEADLINE_EXCEEDED: DeadlineExceeded,
    grpc.StatusCode.CANCELLED: Cancelled,
    grpc.StatusCode.INTERNAL: Internal,
    grpc.StatusCode.DATA_LOSS: Internal,
}


def from_rpc_error(error: grpc.RpcError) -> LocusError:
    """The exception for a failed call (a `grpc.RpcError` that is a `grpc.Call`)."""
    code = error.code() if isinstance(error, grpc.Call) else grpc.StatusCode.UNKNOWN
    details = (error.details() if isinstance(error, grpc.Call) else None) or str(error)
    return _BY_CODE.get(code, LocusError)(code, details)
