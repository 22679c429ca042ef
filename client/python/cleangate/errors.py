"""Exceptions of the cleangate client: one class per response status, plus transport failures.

    CleangateError
    ├── TimeoutError          (also a builtins.TimeoutError): no answer within timeout_ms
    ├── ServiceUnavailable    no server on the service (not started, gone, or dropped the request)
    ├── ProtocolError         the answer is not a cleangate response (magic, version, sequence)
    └── StatusError           the service answered with an error status; .status .field .detail
        ├── BadMagic, BadSchemaVersion, BadRequestKind, BadViewCount, BadViewShape,
        ├── BadPayloadLength, BadProprio, BadInstruction,
        └── NotReady, Overloaded, ShuttingDown, InternalError, LoadFailed
"""

import builtins
from typing import Optional

from .schema import Field, Status


class CleangateError(Exception):
    """Base of every error the client raises (besides ValueError for inputs it cannot encode)."""


class TimeoutError(CleangateError, builtins.TimeoutError):  # noqa: A001 (shadowing is the point)
    """No response within the client's timeout. The request may still be served later; its answer is
    dropped."""


class ServiceUnavailable(CleangateError):
    """No server is connected to the service, or the server dropped the request without answering."""


class ProtocolError(CleangateError):
    """The response does not look like one of ours (bad magic, schema version or sequence echo)."""


class StatusError(CleangateError):
    """The service answered with a non-Ok status. `result` holds the whole decoded response."""

    status: Status = Status.INTERNAL_ERROR

    def __init__(self, status: Status, field: Field, detail: str, result: Optional[object] = None):
        self.status = status
        self.field = field
        self.detail = detail
        self.result = result
        super().__init__(f"{status.wire_name} (field {field.wire_name}): {detail}")


class BadMagic(StatusError):
    status = Status.BAD_MAGIC


class BadSchemaVersion(StatusError):
    status = Status.BAD_SCHEMA_VERSION


class BadRequestKind(StatusError):
    status = Status.BAD_REQUEST_KIND


class BadViewCount(StatusError):
    status = Status.BAD_VIEW_COUNT


class BadViewShape(StatusError):
    status = Status.BAD_VIEW_SHAPE


class BadPayloadLength(StatusError):
    status = Status.BAD_PAYLOAD_LENGTH


class BadProprio(StatusError):
    status = Status.BAD_PROPRIO


class BadInstruction(StatusError):
    status = Status.BAD_INSTRUCTION


class NotReady(StatusError):
    status = Status.NOT_READY


class Overloaded(StatusError):
    status = Status.OVERLOADED


class ShuttingDown(StatusError):
    status = Status.SHUTTING_DOWN


class InternalError(StatusError):
    status = Status.INTERNAL_ERROR


class LoadFailed(StatusError):
    status = Status.LOAD_FAILED


ERROR_FOR_STATUS = {
    cls.status: cls
    for cls in (
        BadMagic,
        BadSchemaVersion,
        BadRequestKind,
        BadViewCount,
        BadViewShape,
        BadPayloadLength,
        BadProprio,
        BadInstruction,
        NotReady,
        Overloaded,
        ShuttingDown,
        InternalError,
        LoadFailed,
    )
}


def error_for(code: int, field_code: int, detail: str, result: Optional[object] = None) -> StatusError:
    """The exception for a response status code (an unknown code becomes a plain StatusError)."""
    try:
        field = Field(field_code)
    except ValueError:
        field = Field.NONE
    try:
        status = Status(code)
    except ValueError:
        err = StatusError(Status.INTERNAL_ERROR, field, f"unknown status code {code}: {detail}", result)
        return err
    return ERROR_FOR_STATUS.get(status, StatusError)(status, field, detail, result)
