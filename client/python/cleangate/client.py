"""`cleangate.Client`: the controller side of the cleangate service over iceoryx2 request-response.

One request per action chunk: loan a request sample, write the header and the views straight into it
(numpy views over the loaned shared memory, no staging copy), send, notify the request-wake event so a
sleeping server wakes, then wait for the response (spin, or sleep on the response-wake event) until the
timeout. Every wait has a deadline: nothing here blocks without one.
"""

import ctypes
import os
import time
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

import iceoryx2 as iox2

from . import errors
from .schema import (
    MAX_INSTRUCTION_BYTES,
    MAX_PROPRIO,
    MAX_VIEWS,
    REQUEST_FLAG_RESET,
    REQUEST_MAGIC,
    RESPONSE_MAGIC,
    SCHEMA_VERSION,
    HealthState,
    Mechanism,
    Provenance,
    Qos,
    RequestHeader,
    RequestKind,
    Response,
    Status,
    _code_name,
    request_wake_name,
    response_wake_name,
    service_name,
)

#: The policy a `Client(service=None)` talks to: the service `cleangate serve` creates by default.
DEFAULT_POLICY = "synthetic:oft-tiny"
#: Request data segment the client preallocates: two 256x256 RGB views (grows on demand beyond it).
DEFAULT_MAX_PAYLOAD_BYTES = 2 * 256 * 256 * 3

_log_level_set = False


def monotonic_ns() -> int:
    """CLOCK_MONOTONIC in ns: the clock the server measures queue wait against."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


@dataclass
class Timings:
    """Server timings in µs (ServerTimings) plus the client's own round trip."""

    queue_us: int = 0
    serve_us: int = 0
    upload_us: int = 0
    vision_us: int = 0
    llm_us: int = 0
    head_us: int = 0
    refresh_wait_us: int = 0
    round_trip_us: float = 0.0  # client: just before send -> response copied out


@dataclass
class InferResult:
    """A decoded response: the action chunk and its metadata."""

    actions: np.ndarray  # (chunk_len, action_dim) float32, un-normalised
    status: Status
    sequence: int
    episode_id: int
    version: int  # gate/KV products' version this serve used (0: none)
    kept_tokens: int
    skippable_tokens: int
    mechanism: str  # dense | reuse | delete
    provenance: str  # none | clean | self | anchor | trigger
    chunk_index: int
    sessions: int
    clients: int
    pending: int  # Infer requests queued or being served at the server when this was sent
    timings: Timings = field(default_factory=Timings)
    server_recv_ns: int = 0
    server_send_ns: int = 0

    def as_record(self) -> dict:
        """A JSON-friendly dict of the metadata (no actions)."""
        t = self.timings
        return {
            "status": self.status.wire_name,
            "sequence": self.sequence,
            "version": self.version,
            "kept_tokens": self.kept_tokens,
            "skippable_tokens": self.skippable_tokens,
            "mechanism": self.mechanism,
            "provenance": self.provenance,
            "chunk_index": self.chunk_index,
            "pending": self.pending,
            "queue_us": t.queue_us,
            "serve_us": t.serve_us,
            "upload_us": t.upload_us,
            "vision_us": t.vision_us,
            "llm_us": t.llm_us,
            "head_us": t.head_us,
            "refresh_wait_us": t.refresh_wait_us,
            "round_trip_us": round(t.round_trip_us, 1),
        }


@dataclass
class Health:
    """The service's state from a Health request."""

    state: str  # loading | warming | ready | shutting_down | failed
    ready: bool
    load_permille: int
    sessions: int
    clients: int
    chunk_len: int
    action_dim: int
    skippable_tokens: int
    mechanism: str
    provenance: str
    detail: str
    round_trip_us: float


def _detail(resp: Response) -> str:
    n = min(resp.detail_len, len(resp.detail))
    return bytes(resp.detail[:n]).decode("utf-8", "replace")


class Client:
    """A connection to one cleangate service.

    service: the request-response service name; None -> `cleangate/<default policy>/v<schema>`
        (`service_name(DEFAULT_POLICY)`), what `cleangate serve` creates by default. A policy name or
        name without "/" is also accepted (turned into `cleangate/<slug>/v<schema>`).
    timeout_ms: per-request deadline (send -> response). Also the default connect timeout.
    connect_timeout_ms: how long the constructor waits for the service and a server (default timeout_ms).
    wait: "event" (sleep on the response-wake event; default), "spin" (poll, a full core, lowest
        latency) or "hybrid" (spin `spin_us`, then sleep).
    """

    def __init__(
        self,
        service: Optional[str] = None,
        timeout_ms: float = 5000.0,
        *,
        connect_timeout_ms: Optional[float] = None,
        wait: str = "event",
        spin_us: float = 200.0,
        max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
        episode: int = 1,
        node_name: Optional[str] = None,
    ):
        global _log_level_set
        if wait not in ("event", "spin", "hybrid"):
            raise ValueError(f"wait must be event, spin or hybrid, not {wait!r}")
        if not _log_level_set:
            # The "no config file" warning of every iceoryx2 process is noise; IOX2_LOG_LEVEL overrides.
            iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
            _log_level_set = True
        if service is None:
            service = service_name(DEFAULT_POLICY)
        elif "/" not in service:
            service = service_name(service)  # a policy name: "oft-tiny" -> cleangate/oft-tiny/v1
        self.service = service
        self.timeout_ms = float(timeout_ms)
        self.wait = wait
        self.spin_ns = int(spin_us * 1000)
        self.episode = int(episode)
        self._sequence = 0
        self._last_round_trip_us = 0
        self._closed = False
        self._listener = None
        self._notifier = None
        self._client = None
        connect_ms = self.timeout_ms if connect_timeout_ms is None else float(connect_timeout_ms)

        builder = iox2.NodeBuilder.new().signal_handling_mode(iox2.SignalHandlingMode.Disabled)
        if node_name is None:
            node_name = f"cleangate-py-{os.getpid()}"
        builder = builder.name(iox2.NodeName.new(node_name[:100]))
        self._node = builder.create(iox2.ServiceType.Ipc)

        deadline = time.monotonic() + connect_ms / 1000.0
        self._rr = self._open_until(deadline, self._open_request_response)
        self._client = (
            self._rr.client_builder()
            .initial_max_slice_len(max(1, int(max_payload_bytes)))
            .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
            .create()
        )
        self._request_wake = self._open_until(deadline, lambda: self._open_event(request_wake_name(service)))
        self._notifier = self._request_wake.notifier_builder().create()
        self._response_wake = self._open_until(deadline, lambda: self._open_event(response_wake_name(service)))
        self._listener = self._response_wake.listener_builder().create()
        while self._rr.dynamic_config.number_of_servers == 0:
            if time.monotonic() >= deadline:
                self.close()
                raise errors.ServiceUnavailable(f"no server on {service!r} after {connect_ms:.0f} ms")
            time.sleep(0.005)

    # -- connection --------------------------------------------------------------------------------

    def _open_request_response(self):
        return (
            self._node.service_builder(iox2.ServiceName.new(self.service))
            .request_response(iox2.Slice[ctypes.c_uint8], Response)
            .request_header(RequestHeader)
            .open()  # as the Rust client: the server created it with schema `qos`; no extra requirements
        )

    def _open_event(self, name: str):
        return (
            self._node.service_builder(iox2.ServiceName.new(name))
            .event()
            .max_listeners(Qos.MAX_LISTENERS)
            .max_notifiers(Qos.MAX_NOTIFIERS)
            .max_nodes(Qos.MAX_EVENT_NODES)
            .open_or_create()  # as the Rust client (either side may come first)
        )

    def _open_until(self, deadline: float, opener):
        last = None
        while True:
            try:
                return opener()
            except (iox2.RequestResponseOpenError, iox2.EventOpenError) as e:
                last = e
            if time.monotonic() >= deadline:
                self.close()
                raise errors.ServiceUnavailable(f"cannot open {self.service!r}: {last!r}") from last
            time.sleep(0.01)

    def close(self) -> None:
        """Releases the ports and the node (also done by the garbage collector and `with`)."""
        if self._closed:
            return
        self._closed = True
        for attr in ("_listener", "_notifier", "_client"):
            port = getattr(self, attr, None)
            if port is not None:
                try:
                    port.delete()
                except Exception:
                    pass
                setattr(self, attr, None)
        self._rr = self._request_wake = self._response_wake = None
        node = getattr(self, "_node", None)
        self._node = None
        del node

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    # -- requests ----------------------------------------------------------------------------------

    def infer(
        self,
        views: Sequence[np.ndarray],
        proprio: Sequence[float],
        instruction: str,
        *,
        episode: Optional[int] = None,
        reset: bool = False,
        actuation_ms: Optional[float] = None,
        timeout_ms: Optional[float] = None,
    ) -> InferResult:
        """Serves one action chunk.

        views: HxWxC uint8 arrays (RGB; the server wants C = 3), primary camera first; copied straight
            into the loaned shared memory.
        proprio: up to 32 floats (8 for OFT LIBERO); non-finite values are sent and rejected by the server.
        instruction: UTF-8, at most 512 bytes.
        episode: the controller's episode id (default: `self.episode`); a new id starts a new session.
        reset: ask the server to clear this controller's session before serving.
        actuation_ms: W, the time until the next request (None: server default).

        Returns the chunk (chunk_len, action_dim) with its metadata; raises the StatusError subclass of the
        status on an error answer, errors.TimeoutError past the deadline.
        """
        if len(views) > MAX_VIEWS:
            raise ValueError(f"{len(views)} views; at most {MAX_VIEWS}")
        arrays = []
        for i, v in enumerate(views):
            a = np.asarray(v)
            if a.dtype != np.uint8 or a.ndim != 3:
                raise ValueError(f"view {i}: need an HxWxC uint8 array, got {a.dtype} {a.shape}")
            arrays.append(a)
        p = np.asarray(proprio, dtype=np.float32).reshape(-1)
        if p.size > MAX_PROPRIO:
            raise ValueError(f"{p.size} proprio values; at most {MAX_PROPRIO}")
        text = instruction.encode("utf-8")
        if len(text) > MAX_INSTRUCTION_BYTES:
            raise ValueError(f"instruction is {len(text)} bytes; at most {MAX_INSTRUCTION_BYTES}")
        if episode is not None:
            self.episode = int(episode)
        total = sum(a.size for a in arrays)

        req = self._loan(total)
        hdr = self._fill_header(req, RequestKind.INFER, reset)
        if actuation_ms is not None:
            hdr.actuation_window_us = max(0, int(round(actuation_ms * 1000.0)))
        hdr.view_count = len(arrays)
        for i, a in enumerate(arrays):
            vs = hdr.views[i]
            vs.height, vs.width, vs.channels, vs.reserved = a.shape[0], a.shape[1], a.shape[2], 0
        hdr.proprio_len = p.size
        if p.size:
            ctypes.memmove(ctypes.addressof(hdr.proprio), p.ctypes.data, p.size * 4)
        hdr.instruction_len = len(text)
        if text:
            ctypes.memmove(ctypes.addressof(hdr.instruction), text, len(text))
        if total:
            # The views go straight into the loaned sample: a numpy view over payload_ptr.
            dst = np.frombuffer((ctypes.c_uint8 * total).from_address(req.payload_ptr), dtype=np.uint8)
            off = 0
            for a in arrays:
                n = a.size
                np.copyto(dst[off : off + n].reshape(a.shape), a, casting="no")
                off += n
            del dst
        del hdr
        resp, rtt_us = self._send_and_wait(req, timeout_ms)
        return self._decode_infer(resp, rtt_us)

    def health(self, timeout_ms: Optional[float] = None) -> Health:
        """Asks the service whether it is loading, warming or ready (no model work)."""
        req = self._loan(0)
        hdr = self._fill_header(req, RequestKind.HEALTH, False)
        del hdr
        resp, rtt_us = self._send_and_wait(req, timeout_ms)
        self._check_envelope(resp)
        try:
            state = HealthState(resp.health)
            state_name = state.wire_name
        except ValueError:
            state, state_name = None, f"unknown({resp.health})"
        if resp.status not in (Status.OK, Status.NOT_READY, Status.LOAD_FAILED, Status.SHUTTING_DOWN):
            raise errors.error_for(resp.status, resp.error_field, _detail(resp))
        return Health(
            state=state_name,
            ready=state == HealthState.READY,
            load_permille=resp.load_permille,
            sessions=resp.sessions,
            clients=resp.clients,
            chunk_len=resp.chunk_len,
            action_dim=resp.action_dim,
            skippable_tokens=resp.skippable_tokens,
            mechanism=_code_name(Mechanism, resp.mechanism),
            provenance=_code_name(Provenance, resp.provenance),
            detail=_detail(resp),
            round_trip_us=rtt_us,
        )

    def wait_ready(self, timeout_s: float = 60.0, poll_s: float = 0.05) -> Health:
        """Polls health() until the service is ready; raises LoadFailed / TimeoutError."""
        deadline = time.monotonic() + timeout_s
        last = None
        while True:
            try:
                last = self.health(timeout_ms=min(self.timeout_ms, max(1.0, (deadline - time.monotonic()) * 1000)))
                if last.ready:
                    return last
                if last.state == "failed":
                    raise errors.LoadFailed(Status.LOAD_FAILED, errors.Field.NONE, last.detail)
            except errors.TimeoutError:
                pass
            if time.monotonic() >= deadline:
                raise errors.TimeoutError(f"service {self.service!r} not ready after {timeout_s} s (last: {last})")
            time.sleep(poll_s)

    # -- internals ---------------------------------------------------------------------------------

    def _loan(self, total: int):
        if self._closed:
            raise errors.CleangateError("client is closed")
        try:
            return self._client.loan_slice_uninit(total)
        except iox2.LoanError as e:
            raise errors.CleangateError(f"cannot loan a {total} B request: {e!r}") from e

    def _fill_header(self, req, kind: RequestKind, reset: bool) -> RequestHeader:
        hdr = req.user_header().contents
        ctypes.memset(ctypes.addressof(hdr), 0, ctypes.sizeof(RequestHeader))
        self._sequence += 1
        hdr.magic = REQUEST_MAGIC
        hdr.schema_version = SCHEMA_VERSION
        hdr.kind = int(kind)
        hdr.flags = REQUEST_FLAG_RESET if reset else 0
        hdr.sequence = self._sequence
        hdr.episode_id = self.episode
        hdr.prev_round_trip_us = self._last_round_trip_us
        return hdr

    def _send_and_wait(self, req, timeout_ms: Optional[float]):
        """Sends an initialised request, waits for its response, copies it out. Returns (Response, rtt µs)."""
        timeout_ns = int((self.timeout_ms if timeout_ms is None else timeout_ms) * 1e6)
        if self.wait != "spin":
            self._drain_wakes()  # wake-ups meant for earlier responses or other clients (as the Rust client)
        hdr_ptr = ctypes.cast(req.user_header_ptr, ctypes.POINTER(RequestHeader))
        seq = hdr_ptr.contents.sequence
        t0 = monotonic_ns()
        hdr_ptr.contents.send_time_ns = t0
        del hdr_ptr
        try:
            pending = req.assume_init().send()
        except iox2.RequestSendError as e:
            raise errors.ServiceUnavailable(f"send on {self.service!r} failed: {e!r}") from e
        try:
            try:
                self._notifier.notify()
            except Exception:
                pass  # a spinning server does not need the wake-up
            deadline = t0 + timeout_ns
            spin_until = t0 + (self.spin_ns if self.wait == "hybrid" else 0)
            sleep = self.wait != "spin"
            out = Response()
            while True:
                r = pending.receive()
                if r is not None:
                    ctypes.memmove(ctypes.addressof(out), r.payload_ptr, ctypes.sizeof(Response))
                    r.delete()
                    break
                if not pending.is_connected:
                    r = pending.receive()  # the answer may have landed just before the server let go
                    if r is not None:
                        ctypes.memmove(ctypes.addressof(out), r.payload_ptr, ctypes.sizeof(Response))
                        r.delete()
                        break
                    raise errors.ServiceUnavailable(f"no server answers on {self.service!r}")
                now = monotonic_ns()
                if now >= deadline:
                    self._cleanup_dead()
                    raise errors.TimeoutError(
                        f"no response from {self.service!r} within {timeout_ns / 1e6:.0f} ms (sequence {seq})"
                    )
                if sleep and now >= spin_until:
                    # Woken by the server's response-wake notify; 50 ms slices as the Rust client.
                    wait_us = max(1, min((deadline - now) // 1000, 50_000))
                    self._listener.timed_wait(iox2.Duration.from_micros(wait_us))
            rtt_us = (monotonic_ns() - t0) / 1000.0
            self._last_round_trip_us = min(int(rtt_us), 0xFFFFFFFF)
        finally:
            pending.delete()
        if out.sequence != seq and out.magic == RESPONSE_MAGIC:
            raise errors.ProtocolError(f"response sequence {out.sequence} != request {seq}")
        return out, rtt_us

    def _drain_wakes(self) -> None:
        try:
            self._listener.try_wait()
        except Exception:
            pass

    def _cleanup_dead(self) -> None:
        """After a timeout: reclaim a dead server's resources so the next request sees it gone."""
        try:
            self._node.try_cleanup_dead_nodes()
        except Exception:
            pass

    @staticmethod
    def _check_envelope(resp: Response) -> None:
        if resp.magic != RESPONSE_MAGIC:
            raise errors.ProtocolError(f"response magic {resp.magic:#x} != {RESPONSE_MAGIC:#x}")
        if resp.schema_version != SCHEMA_VERSION:
            raise errors.ProtocolError(f"response schema version {resp.schema_version} != {SCHEMA_VERSION}")

    def _decode_infer(self, resp: Response, rtt_us: float) -> InferResult:
        self._check_envelope(resp)
        t = resp.timings
        timings = Timings(
            queue_us=t.queue_us,
            serve_us=t.serve_us,
            upload_us=t.upload_us,
            vision_us=t.vision_us,
            llm_us=t.llm_us,
            head_us=t.head_us,
            refresh_wait_us=t.refresh_wait_us,
            round_trip_us=rtt_us,
        )
        n = resp.chunk_len * resp.action_dim
        if resp.status == Status.OK and 0 < n <= len(resp.actions):
            actions = np.frombuffer(resp.actions, dtype=np.float32, count=n).reshape(resp.chunk_len, resp.action_dim).copy()
        else:
            actions = np.zeros((0, 0), dtype=np.float32)
        try:
            status = Status(resp.status)
        except ValueError:
            status = Status.INTERNAL_ERROR
        result = InferResult(
            actions=actions,
            status=status,
            sequence=resp.sequence,
            episode_id=resp.episode_id,
            version=resp.version,
            kept_tokens=resp.kept_tokens,
            skippable_tokens=resp.skippable_tokens,
            mechanism=_code_name(Mechanism, resp.mechanism),
            provenance=_code_name(Provenance, resp.provenance),
            chunk_index=resp.chunk_index,
            sessions=resp.sessions,
            clients=resp.clients,
            pending=resp.pending,
            timings=timings,
            server_recv_ns=resp.server_recv_ns,
            server_send_ns=resp.server_send_ns,
        )
        if resp.status != Status.OK:
            raise errors.error_for(resp.status, resp.error_field, _detail(resp), result)
        return result
