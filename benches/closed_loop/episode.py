"""One closed-loop episode in its own process (started by harness.py, in the simulator's venv).

    python episode.py --spec '{"sim": "libero", "suite": "libero_spatial", "task": 0, "init_state": 0,
                               "service": "cleangate/oft-tiny/v1", "episode_id": 1, ...}' --out result.json

Writes one JSON object to --out: the simulator's result (success, steps, ...) plus `chunks`, one record per
served chunk (status, version, kept tokens, server timings, round trip). If the simulator crashes the
process dies without writing --out, and the harness records the episode as crashed.
"""

import argparse
import json
import os
import sys
import time
import traceback

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from common import ChunkPolicy  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", required=True, help="episode spec as JSON")
    ap.add_argument("--out", required=True, help="where to write the result JSON")
    a = ap.parse_args()
    spec = json.loads(a.spec)
    t0 = time.perf_counter()
    if spec["sim"] == "libero":
        import sim_libero as sim
    elif spec["sim"] == "metaworld":
        import sim_metaworld as sim
    else:
        raise SystemExit(f"unknown sim {spec['sim']!r}")
    policy = ChunkPolicy(spec["service"], float(spec.get("request_timeout_ms", 30000)), int(spec["episode_id"]),
                         spec.get("actuation_ms"))
    try:
        result = sim.run_episode(spec, policy)
        result["outcome"] = "serve_error" if result.get("ended") == "serve_error" else "completed"
    except Exception:
        result = {"success": False, "steps": 0, "outcome": "sim_error", "error": traceback.format_exc()[-4000:]}
    finally:
        policy.close()
    result["chunks"] = policy.chunks
    result["worker_s"] = round(time.perf_counter() - t0, 3)
    tmp = a.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(result, f)
    os.replace(tmp, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
