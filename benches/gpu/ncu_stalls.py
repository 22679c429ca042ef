#!/usr/bin/env python3
"""Where a kernel's warps wait, from ncu's source page (run here, on the CSV a GPU call brought back).

    python3 benches/gpu/ncu_stalls.py ncu_source.csv [TOP]

The CSV is `ncu --import R.ncu-rep --page source --print-source sass --csv` (common.sh gpu_flash_ncu). ncu
writes one table per profiled kernel, each with a header row; the columns are found by name, not position,
because their set differs between ncu versions. For each kernel this prints the share of stall samples per
opcode, per stall reason (the columns whose name says stall / samples), and the TOP single instructions with
their neighbours' addresses, so a stall can be traced to the source line it belongs to in the SASS listing.
"""
import csv
import collections
import sys


def tables(path):
    """Yields (header, rows) per kernel table: a row whose first cell names the address column starts one."""
    header, rows = None, []
    with open(path, newline="") as f:
        for row in csv.reader(f):
            if not row:
                continue
            if any(c.strip().lower() in ("address", "# address") for c in row[:2]):
                if header is not None and rows:
                    yield header, rows
                header, rows = [c.strip() for c in row], []
            elif header is not None and len(row) == len(header):
                rows.append(row)
    if header is not None and rows:
        yield header, rows


def num(s):
    try:
        return float(s.replace(",", ""))
    except ValueError:
        return 0.0


def main():
    path = sys.argv[1]
    top = int(sys.argv[2]) if len(sys.argv) > 2 else 30
    for k, (h, rows) in enumerate(tables(path)):
        src = next(i for i, c in enumerate(h) if c.lower() == "source")
        addr = next(i for i, c in enumerate(h) if "address" in c.lower())
        samp = [i for i, c in enumerate(h) if "sampl" in c.lower()]
        allc = next((i for i in samp if "all" in h[i].lower()), samp[0] if samp else None)
        # The "(Not Issued)" columns split the same samples again (those taken while the warp issued nothing):
        # summed with the others they would count those samples twice.
        reasons = [i for i, c in enumerate(h) if "stall" in c.lower() and i not in samp and "not issued" not in c.lower()]
        execd = next((i for i, c in enumerate(h) if c.lower().startswith("instructions executed")), None)
        if allc is None:
            print(f"table {k}: no sampling column in {h}")
            continue
        total = sum(num(r[allc]) for r in rows) or 1.0
        print(f"== table {k}: {len(rows)} instructions, {total:.0f} samples, {len(h)} columns")
        by_op = collections.Counter()
        for r in rows:
            op = r[src].strip().split()
            op = [t for t in op if not t.startswith("@")]
            by_op[op[0].split(".")[0] if op else "?"] += num(r[allc])
        print("  by opcode: " + ", ".join(f"{o} {100 * v / total:.1f}%" for o, v in by_op.most_common(14)))
        if reasons:
            sums = {h[i]: sum(num(r[i]) for r in rows) for i in reasons}
            rt = sum(sums.values()) or 1.0
            print("  by reason: " + ", ".join(f"{n} {100 * v / rt:.1f}%" for n, v in sorted(sums.items(), key=lambda x: -x[1])[:12]))
        order = sorted(range(len(rows)), key=lambda i: -num(rows[i][allc]))[:top]
        for i in order:
            r = rows[i]
            extra = f" exec {r[execd]}" if execd is not None else ""
            print(f"  {100 * num(r[allc]) / total:5.1f}%  #{i:5d} {r[addr]:>8} {r[src].strip()[:70]}{extra}")


if __name__ == "__main__":
    main()
