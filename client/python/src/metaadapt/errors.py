"""Errors of the metaadapt client: every gRPC status the server returns
becomes an exception of its code, keeping the code and the server's
message, which names the field and the reason ("task.action_count: must be
2 to 256")."""

from __future__ import annotations

import re

import grpc

__all__ = [
    "MetaadaptError",
    "Cancelled",
    "Unknown",
    "InvalidArgument",
    "DeadlineExceeded",
    "NotFound",
    "AlreadyExists",
    "PermissionDenied",
    "ResourceExhausted",
    "FailedPrecondition",
    "Aborted",
    "OutOfRange",
    "Unimplemented",
    "Internal",
    "Unavailable",
    "DataLoss",
    "Unauthenticated",
    "error_from_code",
    "from_rpc_error",
]

# A field path at the start of a message: "task.name: ...", "steps[3].index: ...".
_FIELD = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*(?:\[\d+\])?(?:\.[A-Za-z_][A-Za-z0-9_]*(?:\[\d+\])?)*): ")


class MetaadaptError(Exception):
    """A call failed with a gRPC status other than OK.

    Attributes:
        code: the status code (grpc.StatusCode).
        message: the server's (or the client's) message, as sent.
    """

    code: grpc.StatusCode = grpc.StatusCode.UNKNOWN

    def __init__(self, message: str, code: grpc.StatusCode | None = None) -> None:
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code

    @property
    def field(self) -> str | None:
        """The field the message names first ("task.name"), or None."""
        m = _FIELD.match(self.message)
        return m.group(1) if m else None

    def __str__(self) -> str:
        return f"{self.code.name}: {self.message}"

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.message!r})"


def _subclass(name: str, code: grpc.StatusCode, doc: str) -> type[MetaadaptError]:
    return type(name, (MetaadaptError,), {"code": code, "__doc__": doc})


Cancelled = _subclass("Cancelled", grpc.StatusCode.CANCELLED, "The call was cancelled.")
Unknown = _subclass("Unknown", grpc.StatusCode.UNKNOWN, "An error the server could not classify.")
InvalidArgument = _subclass("InvalidArgument", grpc.StatusCode.INVALID_ARGUMENT,
                            "The request is malformed; the message names the field.")
DeadlineExceeded = _subclass("DeadlineExceeded", grpc.StatusCode.DEADLINE_EXCEEDED,
                             "The deadline passed before the call finished.")
NotFound = _subclass("NotFound", grpc.StatusCode.NOT_FOUND, "No such task, episode, job, policy or model.")
AlreadyExists = _subclass("AlreadyExists", grpc.StatusCode.ALREADY_EXISTS,
                          "It exists already, with other content.")
PermissionDenied = _subclass("PermissionDenied", grpc.StatusCode.PERMISSION_DENIED,
                             "The token may not make this call.")
ResourceExhausted = _subclass("ResourceExhausted", grpc.StatusCode.RESOURCE_EXHAUSTED,
                              "A limit was reached (disk, queue, message size).")
FailedPrecondition = _subclass("FailedPrecondition", grpc.StatusCode.FAILED_PRECONDITION,
                               "The server is not in a state to do this (e.g. no world model yet).")
Aborted = _subclass("Aborted", grpc.StatusCode.ABORTED, "Aborted by a conflict.")
OutOfRange = _subclass("OutOfRange", grpc.StatusCode.OUT_OF_RANGE, "Past the end.")
Unimplemented = _subclass("Unimplemented", grpc.StatusCode.UNIMPLEMENTED, "Not supported by this server.")
Internal = _subclass("Internal", grpc.StatusCode.INTERNAL, "A server fault.")
Unavailable = _subclass("Unavailable", grpc.StatusCode.UNAVAILABLE,
                        "The server cannot be reached (or is shutting down); retrying may help.")
DataLoss = _subclass("DataLoss", grpc.StatusCode.DATA_LOSS, "Data arrived damaged.")
Unauthenticated = _subclass("Unauthenticated", grpc.StatusCode.UNAUTHENTICATED,
                            "No valid token was sent.")

_BY_CODE: dict[grpc.StatusCode, type[MetaadaptError]] = {
    cls.code: cls
    for cls in (Cancelled, Unknown, InvalidArgument, DeadlineExceeded, NotFound, AlreadyExists,
                PermissionDenied, ResourceExhausted, FailedPrecondition, Aborted, OutOfRange,
                Unimplemented, Internal, Unavailable, DataLoss, Unauthenticated)
}
_BY_NUMBER: dict[int, grpc.StatusCode] = {c.value[0]: c for c in grpc.StatusCode}


def error_from_code(code: int | grpc.StatusCode, message: str) -> MetaadaptError:
    """The exception for a status code (a grpc.StatusCode or its number, as
    absl::Status and the JobProgress.error_code field carry it)."""
    if isinstance(code, int):
        code = _BY_NUMBER.get(code, grpc.StatusCode.UNKNOWN)
    cls = _BY_CODE.get(code, Unknown)
    return cls(message, code)


def from_rpc_error(error: grpc.RpcError) -> MetaadaptError:
    """The exception for a failed call (a grpc.RpcError that is a grpc.Call)."""
    code = error.code() if hasattr(error, "code") else grpc.StatusCode.UNKNOWN
    details = error.details() if hasattr(error, "details") else str(error)
    return error_from_code(code, details or "")
