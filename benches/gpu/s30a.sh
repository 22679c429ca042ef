#!/usr/bin/env bash
# Session 30 (H100): why the wgmma flash kernels (g4 / g8, attention_flash_hopper.cu) are no faster than the mma.sync
# ones. (1) ptxas' own report on the sm_90a family, compiled by nvcc as NVRTC compiles it (common.cuh + the two
# sources): registers, spills and any "wgmma ... serialized" performance warning (C7515-style); (2) the SASS of the
# g8 / g4 d128 kernels: how many HGMMA and WARPGROUP.DEPBAR / ARRIVE the main loop holds; (3) ncu (full set) on the
# g8 and k2w6 d128 launches of the flash table, for the stall reasons.
#   run(command="CAP=200 bash benches/gpu/s30a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s30a
gpu_setup s30a
NVCC="$(command -v nvcc || echo /usr/local/cuda/bin/nvcc)"
src=/tmp/s30a_hopper.cu
cat kernels/cuda/common.cuh kernels/cuda/attention_flash.cu kernels/cuda/attention_flash_hopper.cu > "$src"
timeout 240 "$NVCC" -arch=sm_90a -cubin -std=c++17 -Xptxas -v,-warn-spills -o /tmp/s30a_hopper.cubin "$src" > "$OUT/ptxas.txt" 2>&1
echo "---- nvcc rc $? at $(el) s"
grep -iE "serializ|C75|warning" "$OUT/ptxas.txt" | sort | uniq -c | head -20
grep -A3 -E "entry function '(attention_flash_(g8|g4|g8p)_bf16_d128)'" "$OUT/ptxas.txt" | grep -E "entry|registers|spill" | head -12
CUOBJDUMP="$(command -v cuobjdump || echo /usr/local/cuda/bin/cuobjdump)"
"$CUOBJDUMP" -sass /tmp/s30a_hopper.cubin > "$OUT/hopper.sass" 2>&1
python3 - "$OUT/hopper.sass" <<'PY'
import re, sys, collections
cur, funcs = None, {}
for line in open(sys.argv[1]):
    m = re.match(r"\s*Function : (\S+)", line)
    if m:
        cur = m.group(1); funcs[cur] = []; continue
    m = re.match(r"\s*/\*([0-9a-f]{4,})\*/\s+(.*?);", line)
    if m and cur: funcs[cur].append(m.group(2).strip())
for name in ("attention_flash_g8_bf16_d128", "attention_flash_g4_bf16_d128", "attention_flash_g8p_bf16_d128"):
    ins = funcs.get(name, [])
    c = collections.Counter(re.sub(r"^@!?U?P\w+\s+", "", i).split()[0] for i in ins)
    keys = [k for k in c if k.startswith(("HGMMA", "WARPGROUP", "WARPSYNC", "BAR", "LDGSTS", "DEPBAR", "MUFU", "SHFL"))]
    print(name, len(ins), "instructions;", ", ".join(f"{k} {c[k]}" for k in sorted(keys)))
    # each HGMMA with the instruction after it (a DEPBAR right after every HGMMA is the serialised form)
    for i, t in enumerate(ins):
        if t.startswith("HGMMA") or "WARPGROUP" in t:
            print("   ", t[:110], "| next:", ins[i + 1][:60] if i + 1 < len(ins) else "")
PY
gpu_mark ncu
NCU="$(command -v ncu || echo /usr/local/cuda/bin/ncu)"
timeout 120 "$NCU" -k "regex:attention_flash_(g8|k2w6)_bf16_d128" -c 4 --set full --clock-control none \
  -o "$OUT/ncu_g8" -f "$BIN/cuda_check" --flash-variants > "$OUT/ncu_run.txt" 2>&1
echo "---- ncu rc $? at $(el) s"; tail -3 "$OUT/ncu_run.txt"
"$NCU" --import "$OUT/ncu_g8.ncu-rep" --page details > "$OUT/ncu_details.txt" 2>&1
grep -E "^  [a-z_]+|Grid Size|Block Size|Duration|Issue Slots Busy|Eligible Warps|Warp Cycles Per Issued|Registers Per|Achieved Occupancy|Executed Instructions  |L1/TEX Hit|L2 Hit|Tensor" \
  "$OUT/ncu_details.txt" | sed -E 's/ {2,}/  /g' | head -70
"$NCU" --import "$OUT/ncu_g8.ncu-rep" --page raw --csv --metrics smsp__pcsamp_warps_issue_stalled_wait,smsp__average_warp_latency_issue_stalled_barrier > /dev/null 2>&1
"$NCU" --import "$OUT/ncu_g8.ncu-rep" --page source --print-source sass --csv > "$OUT/ncu_source.csv" 2> "$OUT/ncu_source.err"
echo "source page rc $? ($(wc -l < "$OUT/ncu_source.csv") lines)"
echo "rc:$rcs total $(el) s"
