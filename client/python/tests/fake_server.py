"""A Python stand-in for `cleangate serve` speaking the same wire protocol, for client tests that must not
depend on the Rust binary (timeouts, a server that never answers). Not a model: it answers zeros.

    python fake_server.py SERVICE [--mode ok|silent] [--chunk 8 --dim 7]
Prints "ready" once the services exist; exits on SIGINT/SIGTERM.
"""

import argparse
import ctypes
import signal
import sys

import iceoryx2 as iox2

from cleangate.schema import (
    RESPONSE_MAGIC,
    SCHEMA_VERSION,
    HealthState,
    Qos,
    RequestHeader,
    RequestKind,
    Response,
    Status,
    request_wake_name,
    response_wake_name,
)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("service")
    ap.add_argument("--mode", default="ok", choices=["ok", "silent"])
    ap.add_argument("--chunk", type=int, default=8)
    ap.add_argument("--dim", type=int, default=7)
    a = ap.parse_args()
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node = iox2.NodeBuilder.new().signal_handling_mode(iox2.SignalHandlingMode.Disabled).create(iox2.ServiceType.Ipc)
    rr = (
        node.service_builder(iox2.ServiceName.new(a.service))
        .request_response(iox2.Slice[ctypes.c_uint8], Response)
        .request_header(RequestHeader)
        .max_active_requests_per_client(Qos.MAX_ACTIVE_REQUESTS_PER_CLIENT)
        .max_response_buffer_size(Qos.MAX_RESPONSE_BUFFER)
        .max_servers(Qos.MAX_SERVERS)
        .max_clients(Qos.MAX_CLIENTS)
        .max_nodes(Qos.MAX_NODES)
        .open_or_create()
    )

    def event(name):
        return (
            node.service_builder(iox2.ServiceName.new(name)).event()
            .max_listeners(Qos.MAX_LISTENERS).max_notifiers(Qos.MAX_NOTIFIERS).max_nodes(Qos.MAX_EVENT_NODES)
            .open_or_create()
        )

    req_wake = event(request_wake_name(a.service))
    resp_wake = event(response_wake_name(a.service))
    server = rr.server_builder().create()
    listener = req_wake.listener_builder().create()
    notifier = resp_wake.notifier_builder().create()
    print("ready", flush=True)
    held = []
    while not stop:
        listener.timed_wait(iox2.Duration.from_millis(20))
        while True:
            active = server.receive()
            if active is None:
                break
            if a.mode == "silent":
                held.append(active)  # keep the request open, never answer
                continue
            h = active.user_header().contents
            out = Response()
            out.magic, out.schema_version, out.status = RESPONSE_MAGIC, SCHEMA_VERSION, Status.OK
            out.sequence, out.episode_id, out.kind = h.sequence, h.episode_id, h.kind
            out.health = HealthState.READY
            if h.kind == RequestKind.INFER:
                out.chunk_len, out.action_dim = a.chunk, a.dim
                for i in range(a.chunk * a.dim):
                    out.actions[i] = float(i)
            del h
            active.loan_uninit().write_payload(out).send()
            active.delete()
            notifier.notify()
    return 0


if __name__ == "__main__":
    sys.exit(main())
