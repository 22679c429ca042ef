"""Closed-loop harness: runs simulator episodes against cleangate, one process per episode, paired across arms.

Every arm runs the same (task, initial state) list. Per arm the harness starts `cleangate serve` with the
arm's options (passed through verbatim) on a unique service name, waits until it is ready, runs the
episodes, stops it with SIGINT; or, with --service, it uses a running service as the only arm.

    # LIBERO-Spatial, two arms, 5 initial states per task, in the libero venv:
    $VENVS/libero/bin/python benches/closed_loop/harness.py --sim libero --suite libero_spatial \\
        --init-states 0-4 --model /models/openvla-7b-oft-finetuned-libero-spatial \\
        --arm dense="--mechanism dense" --arm vc="--preset vc" --out runs/spatial
    # Meta-World, against a service that is already running:
    $VENVS/metaworld/bin/python benches/closed_loop/harness.py --sim metaworld --tasks drawer-open-v3 \\
        --service cleangate/oft-tiny/v1 --out runs/mw
    # only the summary of an earlier run:
    python benches/closed_loop/harness.py --summarize runs/spatial/episodes.jsonl

Outputs in --out: episodes.jsonl (one line per episode: sim, suite, task, init_state, arm, success, steps,
outcome, every chunk's status/version/kept tokens/latencies), summary.md and summary.json (success per arm
and task with 95 % Wilson intervals, serve and round-trip p50/p95/p99 per arm), server-<arm>.log,
metrics-<arm>.json (the server's --metrics-out) and the per-episode worker logs of failed episodes.
"""

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from collections import Counter, OrderedDict
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))

from stats import percentiles, read_jsonl, wilson, write_jsonl  # noqa: E402


def parse_range(text: str) -> list:
    """'0-4,7' -> [0, 1, 2, 3, 4, 7]."""
    out = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            a, b = part.split("-", 1)
            out.extend(range(int(a), int(b) + 1))
        else:
            out.append(int(part))
    return out


def parse_arm(text: str):
    """'dense=--mechanism dense' -> ('dense', ['--mechanism', 'dense'])."""
    if "=" not in text:
        return text, []
    name, opts = text.split("=", 1)
    return name.strip(), shlex.split(opts)


def episode_list(args) -> list:
    """The (task, initial state) pairs every arm runs, in order."""
    if args.sim == "libero":
        if args.tasks:
            tasks = parse_range(args.tasks)
        else:
            tasks = list(range(libero_task_count(args)))
    elif args.tasks:
        tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    else:
        from sim_metaworld import DEFAULT_SUITE

        tasks = list(DEFAULT_SUITE)
    inits = parse_range(args.init_states)
    return [(t, i) for t in tasks for i in inits]


def libero_task_count(args) -> int:
    """Tasks in the suite, asked in the worker's interpreter (the orchestrator may lack libero)."""
    code = (f"import sys; sys.path.insert(0, {str(HERE)!r}); import sim_libero; "
            f"print(sim_libero.task_count({args.suite!r}))")
    out = subprocess.run([args.python, "-c", code], capture_output=True, text=True, timeout=600)
    if out.returncode != 0:
        raise SystemExit(f"cannot list {args.suite} tasks:\n{out.stderr[-2000:]}")
    return int(out.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------------------------------------
# the server of one arm


class Server:
    """`cleangate serve` for one arm; stopped with SIGINT (exit code recorded)."""

    def __init__(self, args, arm: str, opts: list, out: Path):
        self.arm = arm
        self.opts = opts
        self.service = None
        if "--service-name" in opts:
            self.service = opts[opts.index("--service-name") + 1]
        else:
            self.service = f"cleangate/harness-{arm}-{os.getpid()}/v1"
        cmd = [str(args.cleangate_bin), "serve"]
        if "--model" not in opts:
            cmd += ["--model", args.model]
        if "--service-name" not in opts:
            cmd += ["--service-name", self.service]
        if "--metrics-out" not in opts:
            cmd += ["--metrics-out", str(out / f"metrics-{arm}.json")]
        cmd += opts
        self.cmd = cmd
        self.log_path = out / f"server-{arm}.log"
        self.log = open(self.log_path, "w")
        print(f"[harness] arm {arm}: {' '.join(shlex.quote(c) for c in cmd)}", flush=True)
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT)
        self.exit_code = None

    def wait_ready(self, timeout_s: float):
        import cleangate

        deadline = time.monotonic() + timeout_s
        client = None
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise SystemExit(f"cleangate serve for arm {self.arm} exited with {self.proc.returncode}; "
                                 f"see {self.log_path}")
            try:
                if client is None:
                    client = cleangate.Client(self.service, timeout_ms=2000, connect_timeout_ms=1000)
                h = client.health()
                if h.ready:
                    client.close()
                    return h
                if h.state == "failed":
                    raise SystemExit(f"arm {self.arm}: model failed to load: {h.detail}")
            except cleangate.CleangateError:
                pass
            time.sleep(0.2)
        if client is not None:
            client.close()
        raise SystemExit(f"arm {self.arm}: not ready after {timeout_s} s; see {self.log_path}")

    def stop(self, timeout_s: float = 60.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self.exit_code = self.proc.returncode
        self.log.close()
        return self.exit_code


# ---------------------------------------------------------------------------------------------------
# one episode = one worker process


def run_worker(args, spec: dict, out: Path, tag: str) -> dict:
    result_path = out / "work" / f"{tag}.json"
    log_path = out / "work" / f"{tag}.log"
    result_path.parent.mkdir(parents=True, exist_ok=True)
    if result_path.exists():
        result_path.unlink()
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")
    if env["MUJOCO_GL"] == "osmesa":
        env.setdefault("PYOPENGL_PLATFORM", "osmesa")
    elif env["MUJOCO_GL"] == "egl":
        env.setdefault("PYOPENGL_PLATFORM", "egl")
    cmd = [args.python, str(HERE / "episode.py"), "--spec", json.dumps(spec), "--out", str(result_path)]
    t0 = time.perf_counter()
    with open(log_path, "w") as log:
        try:
            proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, timeout=args.episode_timeout_s)
            code = proc.returncode
        except subprocess.TimeoutExpired:
            code = "timeout"
    wall = time.perf_counter() - t0
    rec = None
    if result_path.exists():
        try:
            rec = json.loads(result_path.read_text())
        except ValueError:
            rec = None
    if rec is None:
        tail = log_path.read_text(errors="replace")[-3000:] if log_path.exists() else ""
        rec = {"success": False, "steps": 0, "outcome": "timeout" if code == "timeout" else "crashed",
               "chunks": [], "log_tail": tail}
    elif rec.get("outcome") == "completed" and not args.keep_logs:
        log_path.unlink(missing_ok=True)
    rec["exit_code"] = code
    rec["wall_s"] = round(wall, 3)
    result_path.unlink(missing_ok=True)
    return rec


def run(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    episodes_path = out / "episodes.jsonl"
    if episodes_path.exists() and not args.append:
        episodes_path.unlink()
    episodes = episode_list(args)
    if args.service:
        arms = [(args.arm_name, None)]
    else:
        arms = [parse_arm(a) for a in (args.arm or ["default="])]
    names = [a for a, _ in arms]
    if len(set(names)) != len(names):
        raise SystemExit(f"arm names must be unique: {names}")
    print(f"[harness] {args.sim}: {len(episodes)} episodes x {len(arms)} arms -> {out}", flush=True)
    spec_base = {
        "sim": args.sim, "suite": args.suite if args.sim == "libero" else "metaworld", "fast": args.fast,
        "render": args.render, "hard_reset": not args.libero_soft_reset, "max_steps": args.max_steps,
        "request_timeout_ms": args.request_timeout_ms, "actuation_ms": args.actuation_ms,
        "cameras": args.mw_cameras.split(",") if args.mw_cameras else None,
    }
    servers = {}
    for arm, opts in arms:
        server = None
        if opts is None:
            service = args.service
        else:
            server = Server(args, arm, opts, out)
            servers[arm] = server
            try:
                h = server.wait_ready(args.ready_timeout_s)
            except BaseException:
                server.stop()
                raise
            service = server.service
            print(f"[harness] arm {arm}: ready on {service} (state {h.state}, mechanism {h.mechanism})",
                  flush=True)
        try:
            for k, (task, init) in enumerate(episodes):
                spec = dict(spec_base, task=task, init_state=init, service=service, episode_id=k + 1)
                tag = f"{arm}-{task}-{init}"
                rec = run_worker(args, spec, out, tag)
                rec.update({"sim": args.sim, "suite": spec["suite"], "task": task, "init_state": init, "arm": arm,
                            "arm_options": " ".join(opts) if opts is not None else f"--service {args.service}",
                            "service": service})
                write_jsonl(episodes_path, rec)
                statuses = Counter(c.get("status") for c in rec.get("chunks", []))
                print(f"[harness] {arm} task {task} init {init}: {rec['outcome']} success={rec['success']} "
                      f"steps={rec.get('steps')} chunks={dict(statuses)} {rec['wall_s']:.1f}s", flush=True)
        finally:
            if server is not None:
                code = server.stop()
                print(f"[harness] arm {arm}: server exited {code}", flush=True)
    records = read_jsonl(episodes_path)
    summary = summarize(records, servers)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
    md = summary_markdown(summary)
    (out / "summary.md").write_text(md)
    print(md)
    if args.require_ok:
        bad = [r for r in records if r["outcome"] != "completed" or not r.get("chunks")
               or any(c.get("status") != "ok" for c in r["chunks"])]
        bad_servers = {a: s.exit_code for a, s in servers.items() if s.exit_code != 0}
        if bad or bad_servers:
            print(f"[harness] --require-ok: {len(bad)} episodes with a non-ok chunk or outcome; "
                  f"servers with non-zero exit: {bad_servers}", file=sys.stderr)
            return 1
    return 0


# ---------------------------------------------------------------------------------------------------
# summary


def summarize(records: list, servers: dict = None) -> dict:
    arms = OrderedDict()
    for r in records:
        arms.setdefault(r["arm"], []).append(r)
    out = {"arms": OrderedDict()}
    for arm, recs in arms.items():
        tasks = OrderedDict()
        for r in recs:
            tasks.setdefault(str(r["task"]), []).append(r)

        def rate(rs):
            done = [x for x in rs if x["outcome"] not in ("crashed", "timeout", "sim_error")]
            s = sum(1 for x in done if x["success"])
            lo, hi = wilson(s, len(done))
            return {"successes": s, "n": len(done), "rate": (s / len(done)) if done else None,
                    "wilson95": [round(lo, 4), round(hi, 4)],
                    "crashed": sum(1 for x in rs if x["outcome"] in ("crashed", "timeout", "sim_error")),
                    "serve_errors": sum(1 for x in rs if x["outcome"] == "serve_error")}

        chunks = [c for r in recs for c in r.get("chunks", [])]
        ok = [c for c in chunks if c.get("status") == "ok"]
        steps = sum(r.get("steps", 0) + r.get("wait_steps", 0) for r in recs)
        sim_s = sum(r.get("sim_s", 0.0) for r in recs)
        entry = {
            "options": recs[0].get("arm_options", ""),
            "overall": rate(recs),
            "tasks": OrderedDict((t, rate(rs)) for t, rs in tasks.items()),
            "chunks": len(chunks),
            "chunk_status": dict(Counter(c.get("status") for c in chunks)),
            "serve_us": percentiles([c["serve_us"] for c in ok if "serve_us" in c]),
            "round_trip_us": percentiles([c["round_trip_us"] for c in ok if "round_trip_us" in c]),
            "kept_tokens": dict(Counter(c.get("kept_tokens") for c in ok)),
            "sim_steps": steps,
            "sim_steps_per_s": round(steps / sim_s, 2) if sim_s > 0 else None,
        }
        if servers and arm in servers:
            entry["server_exit_code"] = servers[arm].exit_code
        out["arms"][arm] = entry
    return out


def _fmt_rate(x: dict) -> str:
    if not x["n"]:
        return f"n/a ({x['crashed']} crashed)" if x["crashed"] else "n/a"
    lo, hi = x["wilson95"]
    extra = f", {x['crashed']} crashed" if x["crashed"] else ""
    return f"{x['successes']}/{x['n']} = {x['rate']:.2f} [{lo:.2f}, {hi:.2f}]{extra}"


def summary_markdown(summary: dict) -> str:
    arms = list(summary["arms"].items())
    lines = ["## Success per arm and task (95 % Wilson interval)", ""]
    tasks = []
    for _, a in arms:
        for t in a["tasks"]:
            if t not in tasks:
                tasks.append(t)
    lines.append("| task | " + " | ".join(n for n, _ in arms) + " |")
    lines.append("|---|" + "---|" * len(arms))
    for t in tasks:
        lines.append(f"| {t} | " + " | ".join(_fmt_rate(a["tasks"][t]) if t in a["tasks"] else "" for _, a in arms) + " |")
    lines.append("| **all** | " + " | ".join(_fmt_rate(a["overall"]) for _, a in arms) + " |")
    lines += ["", "## Serve latency per arm (server-reported serve_us; client round trip), µs", ""]
    lines.append("| arm | options | chunks | statuses | serve p50 | p95 | p99 | round trip p50 | p95 | p99 | sim steps/s |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|---|")
    for n, a in arms:
        s, r = a["serve_us"], a["round_trip_us"]
        g = lambda d, k: f"{d[k]:.0f}" if k in d else "-"  # noqa: E731
        lines.append(f"| {n} | `{a['options']}` | {a['chunks']} | {a['chunk_status']} | {g(s, 'p50')} | {g(s, 'p95')} | "
                     f"{g(s, 'p99')} | {g(r, 'p50')} | {g(r, 'p95')} | {g(r, 'p99')} | {a['sim_steps_per_s']} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description="closed-loop episodes against cleangate",
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--sim", choices=["libero", "metaworld"])
    ap.add_argument("--suite", default="libero_spatial", help="LIBERO suite (libero_spatial|object|goal|10|90)")
    ap.add_argument("--tasks", default="", help="LIBERO task ids ('0-9') or Meta-World names ('drawer-open-v3,...'); "
                    "default: all tasks of the suite / the 10-task Meta-World suite")
    ap.add_argument("--init-states", default="0", help="initial state ids per task, e.g. '0-49'")
    ap.add_argument("--arm", action="append", help='NAME="cleangate serve options" (repeatable), passed verbatim')
    ap.add_argument("--service", help="use this running service instead of starting servers (one arm)")
    ap.add_argument("--arm-name", default="given", help="the arm's name with --service")
    ap.add_argument("--model", default="synthetic:oft-tiny", help="--model for every arm that does not set it")
    ap.add_argument("--cleangate-bin", type=Path,
                    default=Path(os.environ.get("CLEANGATE_BIN", REPO / "target" / "release" / "cleangate")))
    ap.add_argument("--python", help="interpreter of the episode workers (default: this one)")
    ap.add_argument("--out", default="closed_loop_out")
    ap.add_argument("--append", action="store_true", help="append to an existing episodes.jsonl")
    ap.add_argument("--fast", action="store_true", help="fast rendering: shadows, reflections and MSAA off")
    ap.add_argument("--render", choices=["query", "every"], default="query",
                    help="render only the steps the policy reads (default; same images) or every step")
    ap.add_argument("--libero-soft-reset", action="store_true",
                    help="OffScreenRenderEnv(hard_reset=False): skip the model rebuild of env.reset() (~5 s)")
    ap.add_argument("--max-steps", type=int, default=0, help="override the step limit (0: suite/env default)")
    ap.add_argument("--mw-cameras", default="", help="Meta-World cameras, default 'corner,gripperPOV'")
    ap.add_argument("--actuation-ms", type=float, default=None, help="W sent with every request (default: server's)")
    ap.add_argument("--request-timeout-ms", type=float, default=30000)
    ap.add_argument("--episode-timeout-s", type=float, default=3600)
    ap.add_argument("--ready-timeout-s", type=float, default=900)
    ap.add_argument("--keep-logs", action="store_true", help="keep the logs of completed episodes too")
    ap.add_argument("--require-ok", action="store_true",
                    help="exit 1 unless every episode completed, every chunk was answered ok and every server exited 0")
    ap.add_argument("--summarize", metavar="EPISODES_JSONL", help="only print the summary of an episodes.jsonl")
    args = ap.parse_args()
    if args.summarize:
        print(summary_markdown(summarize(read_jsonl(args.summarize))))
        return 0
    if not args.sim:
        ap.error("--sim is required")
    if not args.python:
        args.python = sys.executable
    if not args.service and not args.cleangate_bin.exists():
        raise SystemExit(f"cleangate binary not found: {args.cleangate_bin} (build it or pass --cleangate-bin)")
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
