#!/usr/bin/env python3
"""Per-kernel GPU time of the last serve in an ncu CSV (`--graph-profiling node`, `gpu__time_duration.sum`,
`--csv --print-units base`), as profile.sh and s19d.sh take them.

    python3 benches/gpu/ncu_serve.py summary CSV     # the vision / LLM split and the top 30 kernels
    python3 benches/gpu/ncu_serve.py diff NEW OLD    # two builds' serves, the kernels whose time differs most

One serve = the launches from the last embedding graph's first kernel (the crop + normalise of both views) to
the end; within it, the vision stage runs up to the LLM's first RMSNorm. (Counting a third of the list from the
end, as profile.sh once did, cut the eager pass's extra launches into the last "serve"; it is the fallback
where no start kernel is found.)
"""
import collections
import csv
import sys


def last_serve(path):
    """[(kernel name, ms)] of the last serve in `path`, or None where the file has no rows."""
    try:
        rows = [r for r in csv.reader(open(path)) if len(r) > 10]
    except OSError:
        return None
    if not rows:
        return None
    head = rows[0]
    ki, vi = head.index("Kernel Name"), head.index("Metric Value")
    body = rows[1:]
    names = [r[ki].split("(")[0] for r in body]
    starts = [i for i, n in enumerate(names) if n.startswith("crop_normalize2") or n.startswith("normalize2")]
    if starts:
        body = body[starts[-1]:]
    else:
        print(f"{path}: no embedding-graph start kernel found; using the last third of the launches")
        body = body[2 * len(body) // 3:]
    out = []
    for r in body:
        try:
            out.append((r[ki].split("(")[0], float(r[vi].replace(",", "")) / 1e6))  # ns -> ms
        except ValueError:
            continue
    return out


def by_name(serve, width):
    tot = collections.defaultdict(lambda: [0, 0.0])
    for n, ms in serve:
        tot[n[:width]][0] += 1
        tot[n[:width]][1] += ms
    return tot


def summary(path):
    serve = last_serve(path)
    if not serve:
        print("no ncu rows")
        return
    llm_at = next((i for i, (n, _) in enumerate(serve) if "rmsnorm" in n), len(serve))
    for label, part in (("vision + projector", serve[:llm_at]), ("LLM + head", serve[llm_at:])):
        ms = sum(t for _, t in part)
        print(f"{label:<20} {len(part):>5} launches {ms:>8.3f} ms of kernel time (one after another)")
    tot = by_name(serve, 60)
    all_ms = sum(v[1] for v in tot.values())
    print(f"{'kernel':<60} {'count':>6} {'ms':>9} {'share':>6}")
    for name, (n, ms) in sorted(tot.items(), key=lambda kv: -kv[1][1])[:30]:
        print(f"{name:<60} {n:>6} {ms:>9.3f} {100 * ms / all_ms:>5.1f}%")
    print(f"{'total (one serve)':<60} {'':>6} {all_ms:>9.3f}")


def diff(new_path, old_path):
    new, old = last_serve(new_path), last_serve(old_path)
    for label, x in (("new", new), ("old", old)):
        if x:
            print(f"{label}: {len(x)} launches, {sum(t for _, t in x):.3f} ms of kernel time")
        else:
            print(f"{label}: no rows")
    if not (new and old):
        return
    a, b = by_name(new, 56), by_name(old, 56)
    names = sorted(set(a) | set(b), key=lambda n: -abs(a.get(n, [0, 0.0])[1] - b.get(n, [0, 0.0])[1]))
    print(f"{'kernel':<56} {'new n':>6} {'new ms':>8} {'old n':>6} {'old ms':>8}")
    for n in names[:25]:
        x, y = a.get(n, [0, 0.0]), b.get(n, [0, 0.0])
        print(f"{n:<56} {x[0]:>6} {x[1]:>8.3f} {y[0]:>6} {y[1]:>8.3f}")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "summary":
        summary(sys.argv[2])
    elif len(sys.argv) == 4 and sys.argv[1] == "diff":
        diff(sys.argv[2], sys.argv[3])
    else:
        sys.exit(__doc__)
