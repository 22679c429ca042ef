#!/usr/bin/env bash
# GPU machine: static SASS opcode histograms of compiled kernels. Reads the NVRTC disk cache (nvrtc_cache.rs:
# a 52-byte header — "CGKC", format, image kind, length, sha256 — then the CUBIN), disassembles every cached
# CUBIN with cuobjdump into OUT_DIR/*.sass, and for each KERNEL named prints its instruction count, the
# histogram of opcodes (predicates and modifiers after the first dot dropped) over the whole function and
# over its main loop (the longest backward branch's body; in the flash kernels, one key tile).
#   bash benches/gpu/sass_hist.sh CACHE_DIR OUT_DIR KERNEL...
set -uo pipefail
cache=$1 out=$2
shift 2
mkdir -p "$out"
CUOBJDUMP="$(command -v cuobjdump || echo /usr/local/cuda/bin/cuobjdump)"
python3 - "$cache" "$out" "$CUOBJDUMP" "$@" <<'PY'
import os, re, subprocess, sys, collections
cache, out, tool, names = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4:]
funcs = {}
for f in sorted(os.listdir(cache)):
    data = open(os.path.join(cache, f), "rb").read()
    if len(data) < 52 or data[:4] != b"CGKC" or int.from_bytes(data[8:12], "little") != 0:
        continue
    cubin = os.path.join(out, f + ".cubin")
    open(cubin, "wb").write(data[52:])
    r = subprocess.run([tool, "-sass", cubin], capture_output=True, text=True)
    if r.returncode != 0:
        print(f"cuobjdump {f}: {r.stderr.strip()[:200]}")
        continue
    open(os.path.join(out, f + ".sass"), "w").write(r.stdout)
    os.remove(cubin)
    cur = None
    for line in r.stdout.splitlines():
        m = re.match(r"\s*Function : (\S+)", line)
        if m:
            cur = m.group(1)
            funcs[cur] = []
            continue
        m = re.match(r"\s*/\*([0-9a-f]{4,})\*/\s+(.*?);", line)
        if m and cur:
            funcs[cur].append((int(m.group(1), 16), m.group(2).strip()))
def opcode(ins):
    t = ins.split()
    if t and t[0].startswith("@"):
        t = t[1:]
    return t[0].split(".")[0] if t else "?"
for want in names:
    hit = [k for k in funcs if want in k]
    if not hit:
        print(f"{want}: not in the cache ({len(funcs)} functions)")
        continue
    ins = funcs[hit[0]]
    # Main loop: the backward branch spanning the most instructions.
    best = None
    for i, (addr, text) in enumerate(ins):
        m = re.search(r"\bBRA\b.*?(0x[0-9a-f]+)", text)
        if m:
            tgt = int(m.group(1), 16)
            if tgt < addr:
                j = next((k for k, (a, _) in enumerate(ins) if a >= tgt), 0)
                if best is None or i - j > best[1] - best[0]:
                    best = (j, i)
    print(f"---- {hit[0]}: {len(ins)} instructions" + (f"; main loop {best[1] - best[0] + 1}" if best else ""))
    for label, part in (("function", ins), ("loop", ins[best[0]:best[1] + 1] if best else [])):
        if not part:
            continue
        c = collections.Counter(opcode(t) for _, t in part)
        print(f"  {label:<8} " + " ".join(f"{k}:{v}" for k, v in c.most_common(28)))
PY
