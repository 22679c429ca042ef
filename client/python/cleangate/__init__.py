"""cleangate: the Python controller client of the cleangate VLA inference service (iceoryx2 shared memory).

    import cleangate
    with cleangate.Client(timeout_ms=2000) as c:       # service=None: cleangate/oft-tiny/v1
        c.wait_ready(timeout_s=60)
        r = c.infer([primary, wrist], proprio, "pick up the bowl", episode=1, reset=True)
        r.actions            # (8, 7) float32
        r.version, r.kept_tokens, r.timings.serve_us
"""

from . import errors, schema
from .client import DEFAULT_POLICY, Client, Health, InferResult, Timings, monotonic_ns
from .errors import (
    BadInstruction,
    BadMagic,
    BadPayloadLength,
    BadProprio,
    BadRequestKind,
    BadSchemaVersion,
    BadViewCount,
    BadViewShape,
    CleangateError,
    InternalError,
    LoadFailed,
    NotReady,
    Overloaded,
    ProtocolError,
    ServiceUnavailable,
    ShuttingDown,
    StatusError,
    TimeoutError,
)
from .schema import SCHEMA_VERSION, Status, service_name

__version__ = "0.1.0"

__all__ = [
    "Client", "Health", "InferResult", "Timings", "DEFAULT_POLICY", "SCHEMA_VERSION", "Status",
    "service_name", "monotonic_ns", "errors", "schema",
    "CleangateError", "TimeoutError", "ServiceUnavailable", "ProtocolError", "StatusError",
    "BadMagic", "BadSchemaVersion", "BadRequestKind", "BadViewCount", "BadViewShape", "BadPayloadLength",
    "BadProprio", "BadInstruction", "NotReady", "Overloaded", "ShuttingDown", "InternalError", "LoadFailed",
]
