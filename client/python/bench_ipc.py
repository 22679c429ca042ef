"""IPC overhead of the Python client against the Rust client, measured in one run.

A. Model excluded, the Rust IPC bench's method (benches/src/bin/ipc_rtt.rs): the echo server of that bench
   (`ipc_rtt --role iox --wait spin|event`, a Rust process that validates each header and answers an 8x7
   chunk) serves the Python client, which times `Client.infer()` from before the loan to the decoded
   numpy chunk: loan + header + the copy of two 224x224x3 views into shared memory + send + wait +
   response copied out. `ipc_rtt` itself (Rust client, same boundary) runs in the same script.
   Server and client use the same wait mode (spin/spin, event/event), as ipc_rtt does.
B. With the model (`--with-model`): `cleangate serve --model synthetic:oft-tiny --wait spin|event`, driven
   by the Python client (per request: round trip minus the server-reported serve_us) and by
   `cleangate-controller --pace asap --json` (p(round trip) - p(serve) at the same quantile: the
   controller only reports percentiles). Noisier: the model's CPU forward shares the two cores.

    python client/python/bench_ipc.py [--n 20000] [--warmup 2000] [--with-model]
        (binaries from target/release, or --bin-dir DIR)
"""

import argparse
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np

import cleangate

REPO = Path(__file__).resolve().parents[2]


def pct(values, q):
    v = np.sort(np.asarray(values, dtype=np.float64))
    k = max(0, min(len(v) - 1, int(np.ceil(q / 100.0 * len(v))) - 1))
    return float(v[k])


def start_server(binary: Path, wait: str, service: str):
    proc = subprocess.Popen(
        [str(binary), "serve", "--model", "synthetic:oft-tiny", "--wait", wait, "--service-name", service,
         "--status-interval-s", "0"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    deadline = time.monotonic() + 600
    client = None
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"server exited {proc.returncode}: {proc.stderr.read()[-2000:]}")
        try:
            client = client or cleangate.Client(service, timeout_ms=5000, connect_timeout_ms=1000)
            if client.health().ready:
                client.close()
                return proc
        except cleangate.CleangateError:
            pass
        time.sleep(0.1)
    raise SystemExit("server not ready")


def python_run(service: str, wait: str, n: int, warmup: int):
    rng = np.random.default_rng(0)
    views = [rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for _ in range(2)]
    proprio = np.zeros(8, np.float32)
    rtt, serve, over, frame_in = [], [], [], []
    with cleangate.Client(service, timeout_ms=30000, wait=wait) as c:
        for i in range(warmup + n):
            t0 = time.perf_counter_ns()
            r = c.infer(views, proprio, "put the red cube in the basket", episode=1, reset=i == 0)
            wall_us = (time.perf_counter_ns() - t0) / 1000.0
            if i < warmup:
                continue
            rtt.append(r.timings.round_trip_us)
            serve.append(r.timings.serve_us)
            over.append(r.timings.round_trip_us - r.timings.serve_us)
            frame_in.append(wall_us - r.timings.serve_us)
    return {"round_trip": rtt, "serve": serve, "overhead": over, "frame_in_overhead": frame_in}


def rust_run(controller: Path, service: str, wait: str, n: int):
    out = subprocess.run(
        [str(controller), "--service", service, "--pace", "asap", "--wait", wait, "--chunks", str(n), "--json"],
        capture_output=True, text=True, timeout=3600,
    )
    if out.returncode != 0:
        return {"error": out.stderr[-2000:]}
    return json.loads(out.stdout)


def echo_python_run(ipc_rtt: Path, mode: str, n: int, warmup: int):
    """Method A: Python client against ipc_rtt's Rust echo server. Returns per-request µs lists."""
    service = f"cleangate/pybench-{os.getpid()}-{mode}/v{cleangate.SCHEMA_VERSION}"
    env = dict(os.environ, IOX2_LOG_LEVEL="Error")
    proc = subprocess.Popen([str(ipc_rtt), "--role", "iox", "--wait", mode, "--name", service], env=env)
    rng = np.random.default_rng(0)
    views = [rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for _ in range(2)]
    proprio = np.zeros(8, np.float32)
    full, ipc = [], []
    try:
        with cleangate.Client(service, timeout_ms=5000, connect_timeout_ms=10000, wait=mode) as c:
            for i in range(warmup + n):
                t0 = time.perf_counter_ns()
                r = c.infer(views, proprio, "put the bowl on the plate")
                dt = (time.perf_counter_ns() - t0) / 1000.0
                if r.actions.shape != (8, 7):
                    raise SystemExit("bad response")
                if i >= warmup:
                    full.append(dt)
                    ipc.append(r.timings.round_trip_us)
            # ipc_rtt's quit message: a Health request with episode u64::MAX.
            c.episode = (1 << 64) - 1
            try:
                c.health(timeout_ms=2000)
            except cleangate.CleangateError:
                pass
    finally:
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return full, ipc


def ipc_rtt_rust(ipc_rtt: Path, n: int, warmup: int) -> dict:
    """Runs ipc_rtt (Rust client) and parses its 'mode transport p50 p99' rows."""
    out = subprocess.run([str(ipc_rtt), "--iters", str(n), "--warmup", str(warmup)], capture_output=True,
                         text=True, timeout=3600, env=dict(os.environ, IOX2_LOG_LEVEL="Error"))
    rows = {}
    for line in out.stdout.splitlines():
        parts = line.split()
        if len(parts) >= 4 and parts[0] in ("spin", "event") and parts[1] in ("iceoryx2", "uds"):
            rows[(parts[0], parts[1])] = (float(parts[2]), float(parts[3]))
    return {"rows": rows, "stdout": out.stdout, "rc": out.returncode}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--warmup", type=int, default=2000)
    ap.add_argument("--bin-dir", type=Path, default=REPO / "target" / "release")
    ap.add_argument("--with-model", action="store_true", help="also method B (cleangate serve + controller)")
    ap.add_argument("--model-n", type=int, default=300)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    ipc_rtt = a.bin_dir / "ipc_rtt"
    print(f"## A. model excluded (ipc_rtt echo server), n = {a.n} after {a.warmup} warm-up, µs")
    print("| client | mode (server = client) | frame in + IPC + decode p50 | p99 | IPC only (send -> response) p50 | p99 |")
    print("|---|---|---|---|---|---|")
    resA = {}
    for mode in ("spin", "event"):
        full, ipc = echo_python_run(ipc_rtt, mode, a.n, a.warmup)
        resA[f"python/{mode}"] = {"full": [pct(full, 50), pct(full, 99)], "ipc": [pct(ipc, 50), pct(ipc, 99)]}
        print(f"| python | {mode} | {pct(full, 50):.1f} | {pct(full, 99):.1f} | {pct(ipc, 50):.1f} | {pct(ipc, 99):.1f} |",
              flush=True)
    rust = ipc_rtt_rust(ipc_rtt, a.n, a.warmup)
    for mode in ("spin", "event"):
        p = rust["rows"].get((mode, "iceoryx2"))
        if p:
            resA[f"rust/{mode}"] = {"full": list(p)}
            print(f"| rust (ipc_rtt) | {mode} | {p[0]:.1f} | {p[1]:.1f} | - | - |")
    print(f"(load average {os.getloadavg()[0]:.2f}; {os.cpu_count()} cores)")
    raw = {"A": resA, "ipc_rtt_stdout": rust["stdout"]}
    if not a.with_model:
        if a.json:
            a.json.write_text(json.dumps(raw, indent=2))
        return 0
    binary = a.bin_dir / "cleangate"
    controller = a.bin_dir / "cleangate-controller"
    a.n = a.model_n
    a.warmup = min(a.warmup, 20)
    rows = []
    for swait in ("spin", "event"):
        service = f"cleangate-bench/py-{os.getpid()}-{uuid.uuid4().hex[:8]}/v1"
        proc = start_server(binary, swait, service)
        try:
            for cwait in ("spin", "event"):
                py = python_run(service, cwait, a.n, a.warmup)
                rows.append(("python", swait, cwait, pct(py["round_trip"], 50), pct(py["round_trip"], 99),
                             pct(py["serve"], 50), pct(py["serve"], 99), pct(py["overhead"], 50),
                             pct(py["overhead"], 99), pct(py["frame_in_overhead"], 50),
                             pct(py["frame_in_overhead"], 99)))
                if controller.exists():
                    rs = rust_run(controller, service, cwait, a.n)
                    if "error" in rs:
                        print(f"rust controller failed: {rs['error']}", file=sys.stderr)
                        continue
                    rt, sv = find_summary(rs, "round_trip"), find_summary(rs, "serve")
                    if rt and sv:
                        rows.append(("rust", swait, cwait, rt["p50"], rt["p99"], sv["p50"], sv["p99"],
                                     rt["p50"] - sv["p50"], rt["p99"] - sv["p99"], None, None))
        finally:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
    print("\n## B. with the model (cleangate serve, synthetic:oft-tiny on the CPU)")
    hdr = ("client", "server wait", "client wait", "rtt p50", "rtt p99", "serve p50", "serve p99",
           "IPC overhead p50", "p99", "frame in + IPC p50", "p99")
    print("| " + " | ".join(hdr) + " |")
    print("|" + "---|" * len(hdr))
    for r in rows:
        print("| " + " | ".join(f"{x:.1f}" if isinstance(x, float) else ("-" if x is None else str(x)) for x in r) + " |")
    print(f"(µs; n = {a.n} per row after {a.warmup} warm-up requests; load average {os.getloadavg()[0]:.2f})")
    if a.json:
        raw["B"] = [dict(zip(hdr, r)) for r in rows]
        a.json.write_text(json.dumps(raw, indent=2))
    return 0


def find_summary(report: dict, key: str):
    """The controller JSON's p50/p99 for a row (round_trip, serve): searched by key, layout-agnostic."""
    if isinstance(report, dict):
        for k, v in report.items():
            if k in (key, f"{key}_us") and isinstance(v, dict) and "p50" in v:
                return v
            found = find_summary(v, key)
            if found:
                return found
    return None


if __name__ == "__main__":
    sys.exit(main())
