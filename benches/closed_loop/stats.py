"""Statistics and JSON lines of the harness (stdlib only, so `harness.py --summarize` runs in any Python):
95 % Wilson intervals, nearest-rank percentiles."""

import json
import math
from typing import Dict, List, Sequence


def wilson(successes: int, n: int, z: float = 1.959963984540054) -> tuple:
    """95 % Wilson score interval for a binomial proportion: (low, high); (0, 1) when n = 0."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def percentiles(values: Sequence[float], qs=(50, 95, 99)) -> Dict[str, float]:
    """Nearest-rank percentiles (what hdrhistogram reports), plus count; {} when empty."""
    v = sorted(values)
    if not v:
        return {"count": 0}
    out = {}
    for q in qs:
        k = max(0, min(len(v) - 1, math.ceil(q / 100.0 * len(v)) - 1))
        out[f"p{q}"] = v[k]
    out["max"] = v[-1]
    out["count"] = len(v)
    return out


def write_jsonl(path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record, sort_keys=True) + "\n")
        f.flush()


def read_jsonl(path) -> List[dict]:
    out = []
    with open(path) as f:
        for line in f:
            line = line.strip()
            if line:
                out.append(json.loads(line))
    return out
