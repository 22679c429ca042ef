"""The wire types of cleangate, mirrored from the Rust crate `cleangate-schema` (shm-schema/src/*.rs).

Same type names (``type_name()``: what iceoryx2 compares when a service is opened), same field order, sizes
and alignment (ctypes ``Structure`` layout equals ``#[repr(C)]``). ``tests/test_layout.py`` compares every
field against ``cleangate schema --json`` and fails when the two sides diverge.

Protocol (shm-schema/src/lib.rs): one request-response service ``cleangate/<policy>/v<SCHEMA_VERSION>``,
request user header :class:`RequestHeader`, request payload ``[u8]`` (the views back to back, HWC RGB u8),
response payload :class:`Response` (fixed size, no response header); two event services carry wake-ups
(``<service>/request-wake``: clients notify after each send; ``<service>/response-wake``: the server
notifies after each response).
"""

import ctypes
import enum

SCHEMA_VERSION = 1
REQUEST_MAGIC = int.from_bytes(b"CGRQ", "little")
RESPONSE_MAGIC = int.from_bytes(b"CGRS", "little")

MAX_VIEWS = 4
MAX_VIEW_DIM = 1024
VIEW_CHANNELS = 3
MAX_PROPRIO = 32
MAX_INSTRUCTION_BYTES = 512
MAX_CHUNK_LEN = 64
MAX_ACTION_DIM = 32
MAX_ACTION_VALUES = 512
MAX_DETAIL_BYTES = 120

REQUEST_FLAG_RESET = 1

SERVICE_PREFIX = "cleangate"
REQUEST_WAKE_SUFFIX = "/request-wake"
RESPONSE_WAKE_SUFFIX = "/response-wake"
#: The request payload's element type name (iceoryx2 `[u8]`, variant Dynamic).
REQUEST_PAYLOAD_TYPE_NAME = "u8"


class Qos:
    """QoS the server creates the services with (shm-schema/src/names.rs `qos`); openers ask for these."""

    MAX_CLIENTS = 16
    MAX_SERVERS = 2
    MAX_NODES = 24
    MAX_ACTIVE_REQUESTS_PER_CLIENT = 2
    MAX_RESPONSE_BUFFER = 2
    MAX_LISTENERS = 32
    MAX_NOTIFIERS = 32
    MAX_EVENT_NODES = 40


class RequestKind(enum.IntEnum):
    INFER = 1
    HEALTH = 2


class Status(enum.IntEnum):
    """Outcome of one request (`Response.status`). Stable codes."""

    OK = 0
    BAD_MAGIC = 1
    BAD_SCHEMA_VERSION = 2
    BAD_REQUEST_KIND = 3
    BAD_VIEW_COUNT = 4
    BAD_VIEW_SHAPE = 5
    BAD_PAYLOAD_LENGTH = 6
    BAD_PROPRIO = 7
    BAD_INSTRUCTION = 8
    NOT_READY = 9
    OVERLOADED = 10
    SHUTTING_DOWN = 11
    INTERNAL_ERROR = 12
    LOAD_FAILED = 13

    @property
    def wire_name(self) -> str:
        """The snake_case name used in logs and metrics (`bad_view_shape`)."""
        return self.name.lower()


class Field(enum.IntEnum):
    """The request field an error is about (`Response.error_field`)."""

    NONE = 0
    MAGIC = 1
    SCHEMA_VERSION = 2
    KIND = 3
    VIEW_COUNT = 4
    VIEWS = 5
    PAYLOAD = 6
    PROPRIO_LEN = 7
    PROPRIO = 8
    INSTRUCTION_LEN = 9
    INSTRUCTION = 10

    @property
    def wire_name(self) -> str:
        return self.name.lower()


class HealthState(enum.IntEnum):
    LOADING = 1
    WARMING = 2
    READY = 3
    SHUTTING_DOWN = 4
    FAILED = 5

    @property
    def wire_name(self) -> str:
        return self.name.lower()


class Mechanism(enum.IntEnum):
    DENSE = 0
    REUSE = 1
    DELETE = 2

    @property
    def wire_name(self) -> str:
        return self.name.lower()


class Provenance(enum.IntEnum):
    NONE = 0
    CLEAN = 1
    SELF = 2  # Rust: SelfHarvested, wire name "self"
    ANCHOR = 3
    TRIGGER = 4

    @property
    def wire_name(self) -> str:
        return self.name.lower()


def _code_name(enum_cls, code: int) -> str:
    try:
        return enum_cls(code).wire_name
    except ValueError:
        return f"unknown({code})"


class ViewShape(ctypes.Structure):
    """Shape of one camera view in the payload: height x width x channels bytes, HWC RGB u8 (16 B, align 4)."""

    _fields_ = [
        ("height", ctypes.c_uint32),  # 224
        ("width", ctypes.c_uint32),  # 224
        ("channels", ctypes.c_uint32),  # 3
        ("reserved", ctypes.c_uint32),  # 0
    ]

    @staticmethod
    def type_name() -> str:
        return "CleangateViewShape"


class RequestHeader(ctypes.Structure):
    """The request user header (768 B, align 8, no implicit padding)."""

    _fields_ = [
        ("magic", ctypes.c_uint32),  # REQUEST_MAGIC
        ("schema_version", ctypes.c_uint32),  # SCHEMA_VERSION
        ("kind", ctypes.c_uint32),  # RequestKind
        ("flags", ctypes.c_uint32),  # REQUEST_FLAG_RESET | 0
        ("sequence", ctypes.c_uint64),  # per client, echoed
        ("episode_id", ctypes.c_uint64),
        ("send_time_ns", ctypes.c_uint64),  # CLOCK_MONOTONIC just before send
        ("actuation_window_us", ctypes.c_uint32),  # W; 0 = server default
        ("view_count", ctypes.c_uint32),  # 2 for OFT LIBERO
        ("prev_round_trip_us", ctypes.c_uint32),  # the client's round trip of its previous request (0: none)
        ("reserved", ctypes.c_uint32),  # 0
        ("views", ViewShape * MAX_VIEWS),
        ("proprio_len", ctypes.c_uint32),  # 8 for OFT LIBERO
        ("proprio", ctypes.c_float * MAX_PROPRIO),
        ("instruction_len", ctypes.c_uint32),
        ("instruction", ctypes.c_uint8 * MAX_INSTRUCTION_BYTES),
    ]

    @staticmethod
    def type_name() -> str:
        return "CleangateRequestHeader"


class ServerTimings(ctypes.Structure):
    """Server-side timings of one request in µs (32 B, align 4). See shm-schema/src/response.rs."""

    _fields_ = [
        ("queue_us", ctypes.c_uint32),
        ("serve_us", ctypes.c_uint32),
        ("upload_us", ctypes.c_uint32),
        ("vision_us", ctypes.c_uint32),
        ("llm_us", ctypes.c_uint32),
        ("head_us", ctypes.c_uint32),
        ("refresh_wait_us", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "CleangateServerTimings"


class Response(ctypes.Structure):
    """The response record (2312 B, align 8, no implicit padding). Health answers use it too."""

    _fields_ = [
        ("magic", ctypes.c_uint32),  # RESPONSE_MAGIC
        ("schema_version", ctypes.c_uint32),
        ("status", ctypes.c_uint32),  # Status
        ("error_field", ctypes.c_uint32),  # Field
        ("sequence", ctypes.c_uint64),
        ("episode_id", ctypes.c_uint64),
        ("version", ctypes.c_uint64),  # gate/KV products' version (0: none)
        ("server_recv_ns", ctypes.c_uint64),
        ("server_send_ns", ctypes.c_uint64),
        ("kind", ctypes.c_uint32),
        ("health", ctypes.c_uint32),  # HealthState
        ("chunk_len", ctypes.c_uint32),  # 8 for OFT
        ("action_dim", ctypes.c_uint32),  # 7 for OFT
        ("kept_tokens", ctypes.c_uint32),
        ("skippable_tokens", ctypes.c_uint32),
        ("mechanism", ctypes.c_uint32),  # Mechanism
        ("provenance", ctypes.c_uint32),  # Provenance
        ("sessions", ctypes.c_uint32),
        ("clients", ctypes.c_uint32),
        ("load_permille", ctypes.c_uint32),
        ("chunk_index", ctypes.c_uint32),
        ("detail_len", ctypes.c_uint32),
        ("pending", ctypes.c_uint32),  # Infer requests queued or being served when this was sent
        ("timings", ServerTimings),
        ("actions", ctypes.c_float * MAX_ACTION_VALUES),  # (chunk_len, action_dim) row-major
        ("detail", ctypes.c_uint8 * MAX_DETAIL_BYTES),  # UTF-8, detail_len bytes
    ]

    @staticmethod
    def type_name() -> str:
        return "CleangateResponse"


WIRE_TYPES = (ViewShape, RequestHeader, ServerTimings, Response)

_SCALAR_NAMES = {
    ctypes.c_uint8: "u8",
    ctypes.c_uint16: "u16",
    ctypes.c_uint32: "u32",
    ctypes.c_uint64: "u64",
    ctypes.c_int32: "i32",
    ctypes.c_int64: "i64",
    ctypes.c_float: "f32",
    ctypes.c_double: "f64",
}


def ctype_name(t) -> str:
    """The C-like type string `layout_json` uses: `u32`, `f32[32]`, `CleangateViewShape[4]`."""
    if isinstance(t, type) and issubclass(t, ctypes.Array):
        return f"{ctype_name(t._type_)}[{t._length_}]"
    if hasattr(t, "type_name"):
        return t.type_name()
    for k, v in _SCALAR_NAMES.items():
        if t is k:
            return v
    raise TypeError(f"no wire name for {t!r}")


def layout_of(t) -> dict:
    """This side's layout of a wire type, in the shape of `layout_json()["types"][name]`."""
    return {
        "type_name": t.type_name(),
        "size": ctypes.sizeof(t),
        "align": ctypes.alignment(t),
        "fields": [
            {
                "name": name,
                "offset": getattr(t, name).offset,
                "size": getattr(t, name).size,
                "type": ctype_name(ft),
            }
            for name, ft in t._fields_
        ],
    }


def policy_slug(model: str) -> str:
    """A policy name or model path as a service-name segment (shm-schema `policy_slug`):
    `synthetic:oft-tiny` -> `oft-tiny`, `/models/OpenVLA OFT/` -> `openvla-oft`."""
    base = model[len("synthetic:"):] if model.startswith("synthetic:") else model
    base = base.rstrip("/")
    last = base.rsplit("/", 1)[-1]
    out = []
    for c in last:
        c = c.lower() if c.isascii() else c
        out.append(c if (c.isascii() and (c.isalnum() or c in "-_.")) else "-")
    slug = "".join(out[:64])
    return slug or "policy"


def service_name(policy: str) -> str:
    """`cleangate/<policy>/v<SCHEMA_VERSION>`: the request-response service of one policy."""
    return f"{SERVICE_PREFIX}/{policy_slug(policy)}/v{SCHEMA_VERSION}"


def request_wake_name(service: str) -> str:
    return service + REQUEST_WAKE_SUFFIX


def response_wake_name(service: str) -> str:
    return service + RESPONSE_WAKE_SUFFIX


def _check_sizes() -> None:
    # The same constants the Rust crate asserts at compile time.
    assert ctypes.sizeof(ViewShape) == 16 and ctypes.alignment(ViewShape) == 4
    assert ctypes.sizeof(RequestHeader) == 768 and ctypes.alignment(RequestHeader) == 8
    assert RequestHeader.sequence.offset == 16 and RequestHeader.views.offset == 56
    assert RequestHeader.proprio.offset == 124 and RequestHeader.instruction.offset == 256
    assert ctypes.sizeof(ServerTimings) == 32 and ctypes.alignment(ServerTimings) == 4
    assert ctypes.sizeof(Response) == 2312 and ctypes.alignment(Response) == 8
    assert Response.kind.offset == 56 and Response.timings.offset == 112
    assert Response.actions.offset == 144 and Response.detail.offset == 2192


_check_sizes()
