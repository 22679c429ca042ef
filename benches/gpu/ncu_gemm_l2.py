#!/usr/bin/env python3
"""The decoder GEMMs' L2 and DRAM load in an ncu CSV of cuBLASLt's kernels (s27b.sh: `--section SpeedOfLight`,
`--metrics lts__t_bytes.sum.per_second` where ncu takes it, `--csv --print-units base`, one row per launch and
metric). Groups launches by kernel name and grid and prints, per group, the launch count and the median of each
metric: how close each GEMM runs to the L2's and the DRAM's sustained peak. The question (CUDA_NOTES, "Why the o and
down GEMMs are slow"): do the o- and down-projections' 96 × 128 tiles sit at the L2's limit while QKV and gate/up
sit at the tensor cores'?

    python3 benches/gpu/ncu_gemm_l2.py CSV
"""
import collections
import csv
import statistics
import sys

WANT = ("Duration", "L2 Cache Throughput", "DRAM Throughput", "Compute (SM) Throughput", "Memory Throughput",
        "lts__t_bytes.sum.per_second")


def main(path):
    try:
        rows = [r for r in csv.reader(open(path)) if len(r) > 10]
    except OSError as e:
        print(f"{path}: {e}")
        return 1
    if len(rows) < 2:
        print(f"{path}: no ncu rows")
        return 1
    head = rows[0]
    col = {k: head.index(k) for k in ("ID", "Kernel Name", "Grid Size", "Metric Name", "Metric Unit", "Metric Value")}
    groups = collections.defaultdict(lambda: collections.defaultdict(list))
    units = {}
    launches = collections.defaultdict(set)
    for r in rows[1:]:
        metric = r[col["Metric Name"]]
        if metric not in WANT:
            continue
        try:
            value = float(r[col["Metric Value"]].replace(",", ""))
        except ValueError:
            continue
        key = (r[col["Kernel Name"]].split("(")[0][:48], r[col["Grid Size"]])
        groups[key][metric].append(value)
        units[metric] = r[col["Metric Unit"]]
        launches[key].add(r[col["ID"]])
    if not groups:
        print(f"{path}: none of {WANT} in the CSV")
        return 1
    shown = [m for m in WANT if m in units]
    print("  " + "  ".join(["kernel".ljust(48), "grid".ljust(14), "n".rjust(4)] +
                           [f"{m[:22]} ({units[m]})".rjust(30) for m in shown]))

    def total(key):
        d = groups[key].get("Duration", [0.0])
        return statistics.median(d) * len(launches[key])

    for key in sorted(groups, key=total, reverse=True)[:16]:
        cells = []
        for m in shown:
            v = groups[key].get(m)
            cells.append((f"{statistics.median(v):.4g}" if v else "–").rjust(30))
        print("  " + "  ".join([key[0].ljust(48), key[1].ljust(14), str(len(launches[key])).rjust(4)] + cells))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
