#!/usr/bin/env bash
# Sourced by the GPU scripts (final.sh, s3b.sh, s3c.sh): the shared preamble and the CUDA test run.
#   gpu_setup NAME  — cd to the repo root, OUT (default /tmp/NAME_out), BIN=.gpubin with bins.tar.xz (and
#                     old.tar.xz into $BIN/old) extracted, CLEANGATE_FIXTURES, CLEANGATE_KERNEL_CACHE (default
#                     /tmp/NAME_kcache), the card's name printed.
#   gpu_tests       — kernels unit tests and the service test binaries whose CUDA bodies the graph work
#                     touches (parity, cuda_graphs, skip_mechanisms, refresh_engine) with CLEANGATE_CUDA_TESTS=1;
#                     logs in $OUT/*_tests.log, the result lines printed; appends "name=rc" to $rcs.
#   gpu_rollout CHUNKS TIMEOUT [ARGS] — rollout_gpu (W = 400 ms, episodes of 50) with $CHUNKS / $ROLLOUT_TIMEOUT
#                     overriding the defaults given; log in $OUT/rollout.log, printed; appends rollout=rc.
#   el              — seconds since gpu_setup (or since $GPU_T0, when a calling script exported it).
#   gpu_dense_old   — the dense serve of the previous binaries ($BIN/old, when old.tar.xz was carried), stage lines.
#   gpu_torch       — the PyTorch baseline of the same shapes on the same card ($OUT/torch.log); appends torch=rc.
#   gpu_profile CAP — with more than 60 s left under CAP: profile.sh (ncu, one dense serve) into $OUT/profile.
#   gpu_tests_sparse — the skip_mechanisms and refresh_engine CUDA tests.
#   gpu_tests_core  — the kernels unit tests and the CUDA parity and cuda_graphs cases only (the ones a kernel
#                     change touches; 15 s), logs and rcs as gpu_tests.
#   gpu_flash_table [NAMES] — cuda_check --flash-variants (timeout $FLASH_TIMEOUT, default 120 s) into $OUT/flash_variants.log (cuda_check reads
#                     CLEANGATE_KERNEL_CACHE as set); prints the rows of the configurations matching the
#                     regex NAMES (default: all), shortened; appends variants=rc to $rcs.
#   gpu_dense LABEL BIN [VAR=VALUE...] — BIN/oft_serve_gpu's dense serve, 20 runs, with those variables set;
#                     log in $OUT/serve_LABEL.log, the stage lines printed.
#   gpu_clock_start / gpu_mark NAME / gpu_clock_summary — the SM clock and power logged by nvidia-smi, summarised
#                     per marked phase.
#   cap_left / gpu_dense_gap / gpu_torch_gap / gpu_spaced_serves / gpu_rollout_arms / gpu_packed_out / gpu_sweep /
#   gpu_flash_sass / gpu_flash_ncu / gpu_ptxas_tma / gpu_tune_vision / gpu_rollout_fitting / gpu_rollout_and_close /
#   gpu_rollout_short / gpu_demo / gpu_tests_serve_host / gpu_tests_gpu_resize / gpu_tests_decoder / gpu_stop_if_failed / gpu_rollout_ab / gpu_sweep_ab / TARGET_ARMS —
#   below, where they are defined.
gpu_setup() {
  cd "$(dirname "${BASH_SOURCE[0]}")/../.." || return 1
  OUT="${OUT:-/tmp/$1_out}"
  mkdir -p "$OUT"
  BIN=.gpubin
  [ -f "$BIN/bins.tar.xz" ] && tar xJf "$BIN/bins.tar.xz" -C "$BIN"
  if [ -f "$BIN/old.tar.xz" ]; then mkdir -p "$BIN/old" && tar xJf "$BIN/old.tar.xz" -C "$BIN/old"; fi
  export CLEANGATE_FIXTURES="$PWD/tests/fixtures"
  # The NVRTC cache of this run (one per script, so a script's first call compiles what it measures).
  export CLEANGATE_KERNEL_CACHE="${CLEANGATE_KERNEL_CACHE:-/tmp/$1_kcache}"
  mkdir -p "$CLEANGATE_KERNEL_CACHE"
  echo "==== machine $(date -u +%FT%TZ)"
  gpu_t0=${GPU_T0:-$(date +%s)}  # a calling script may pass its own start (GPU_T0)
  nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv,noheader
  rcs=""
}

gpu_tests() {
  CLEANGATE_OWN_GEMM=1 CLEANGATE_CUDA_TESTS=1 timeout 120 "$BIN/kernels_tests" --test-threads 4 > "$OUT/kernels_tests.log" 2>&1
  rcs="$rcs kernels=$?"
  SUITE_TIMEOUT=90 gpu_service_suites
  grep -hE "^test result|FAILED|panicked at" "$OUT"/*_tests.log | head -20
}

gpu_rollout() {
  local chunks=$1 limit=$2
  shift 2
  timeout "${ROLLOUT_TIMEOUT:-$limit}" "$BIN/rollout_gpu" --chunks "${CHUNKS:-$chunks}" --window-ms 400 --episode 50 \
    "$@" > "$OUT/rollout.log" 2>&1
  rcs="$rcs rollout=$?"
  grep -v "loading" "$OUT/rollout.log"
}

# gpu_rollout_arms — a rollout phase mark, then the in-rollout benchmark's arms ($ARMS, default the five of
#                     issue 7) with 300 serves each, its timeout the time left under CAP; the table printed.
gpu_rollout_arms() {
  gpu_mark rollout
  local left=$(( $(cap_left) - 5 ))
  echo "---- rollout, ${ARMS:-five arms}, ${left} s left"
  ROLLOUT_TIMEOUT=$left gpu_rollout 300 "$left" --arms "${ARMS:-vc+refresh,vp+refresh,dense,vc,vp}" | tail -24
}

el() { echo $(( $(date +%s) - gpu_t0 )); }

gpu_dense_old() {
  [ -d "$BIN/old" ] || return 0
  timeout 90 "$BIN/old/oft_serve_gpu" --runs 20 --warmup 3 > "$OUT/serve_old.log" 2>&1
  echo "---- old binaries, dense (rc $?)"; grep -E "^  (vision|llm|head|serve) " "$OUT/serve_old.log"
}

gpu_torch() {
  timeout 150 python3 benches/gpu/torch_baseline.py --iters 30 --json "$OUT/torch_baseline.json" > "$OUT/torch.log" 2>&1
  rcs="$rcs torch=$?"
  echo "---- PyTorch baseline (same card)"; tail -7 "$OUT/torch.log"
}

gpu_profile() {
  local left=$(( $1 - $(el) ))
  [ "$left" -gt 60 ] || return 0
  echo "---- per-kernel profile of one dense serve (ncu, ${left} s left)"
  OUT="$OUT/profile" PROFILE_TIMEOUT=$(( left - 15 )) bash benches/gpu/profile.sh 2>&1 | tail -36
}

# gpu_tests_sparse — the skip_mechanisms and refresh_engine CUDA tests (≈ 30 s), logs and rcs as gpu_tests.
gpu_tests_sparse() {
  local t
  for t in skip_mechanisms refresh_engine; do
    CLEANGATE_CUDA_TESTS=1 timeout 90 "$BIN/${t}_tests" --test-threads 1 > "$OUT/${t}_tests.log" 2>&1
    rcs="$rcs $t=$?"
  done
  grep -hE "^test result|FAILED|panicked at" "$OUT"/skip_mechanisms_tests.log "$OUT"/refresh_engine_tests.log | head
}
gpu_tests_core() {
  CLEANGATE_OWN_GEMM=1 CLEANGATE_CUDA_TESTS=1 timeout 60 "$BIN/kernels_tests" --test-threads 4 --nocapture > "$OUT/kernels_tests.log" 2>&1
  rcs="$rcs kernels=$?"
  local t filter
  for t in parity cuda_graphs; do
    filter=""
    [ "$t" = parity ] && filter=parity_cuda
    CLEANGATE_CUDA_TESTS=1 timeout 60 "$BIN/${t}_tests" --test-threads 1 $filter > "$OUT/${t}_tests.log" 2>&1
    rcs="$rcs $t=$?"
  done
  grep -hE "^test result|FAILED|panicked at" "$OUT"/*_tests.log | head
}

gpu_dense() {
  local label=$1 bin=$2
  shift 2
  env "$@" timeout 100 "$bin/oft_serve_gpu" --runs 20 --warmup 3 > "$OUT/serve_$label.log" 2>&1
  echo "---- dense, $label (rc $?) at $(el) s"; grep -E "^  (vision|llm|head|serve) " "$OUT/serve_$label.log"
}

gpu_flash_table() {
  timeout "${FLASH_TIMEOUT:-120}" "$BIN/cuda_check" --flash-variants > "$OUT/flash_variants.log" 2>&1
  local rc=$?
  rcs="$rcs variants=$rc"
  echo "---- flash configurations (rc $rc) at $(el) s"
  grep -E "^flash (${1:-[a-z0-9]+}) |differ|error" "$OUT/flash_variants.log" \
    | sed -E 's/ +min [0-9.]+ ms//; s/\(attention_flash_/(/' | cut -c1-150
}

# gpu_clock_start — nvidia-smi logs the SM clock and power every 100 ms into $OUT/clocks.csv;
# gpu_mark NAME — a phase starts now ($OUT/phases.txt); gpu_clock_summary — stops the log and prints each
# phase's mean SM clock and power over the samples above 150 W (the GPU busy).
gpu_clock_start() {
  # clocks_throttle_reasons.active: the bitmask of why the clock is below its maximum (0x4 power cap,
  # 0x20 SW thermal, 0x40 HW thermal, 0x80 power brake...); session 9 saw the sag but not its reason.
  nvidia-smi --query-gpu=timestamp,clocks.sm,power.draw,clocks_throttle_reasons.active --format=csv,noheader,nounits \
    -lms 100 > "$OUT/clocks.csv" 2>/dev/null &
  gpu_smi=$!
}
gpu_mark() { echo "$(date +%s.%N) $1" >> "$OUT/phases.txt"; }
gpu_clock_summary() {
  gpu_mark end
  kill "$gpu_smi" 2>/dev/null
  python3 - "$OUT/clocks.csv" "$OUT/phases.txt" <<'PY'
import sys, datetime
rows = []
for line in open(sys.argv[1]):
    p = [x.strip() for x in line.split(",")]
    try:
        t = datetime.datetime.strptime(p[0], "%Y/%m/%d %H:%M:%S.%f").timestamp()
        rows.append((t, float(p[1]), float(p[2]), p[3] if len(p) > 3 else "?"))
    except (ValueError, IndexError):
        pass
ph = [(float(a), b) for a, b in (l.split(maxsplit=1) for l in open(sys.argv[2]))]
print("---- SM clock (MHz) and power (W) per phase: mean over the samples above 150 W (the GPU busy)")
for (t0, name), (t1, _) in zip(ph, ph[1:]):
    busy = [r for r in rows if t0 <= r[0] < t1 and r[2] > 150]
    if busy:
        why = {}
        for r in busy:
            why[r[3]] = why.get(r[3], 0) + 1
        reasons = " ".join(f"{k}:{v}" for k, v in sorted(why.items()))
        print(f"  {name:<14} {sum(r[1] for r in busy) / len(busy):7.0f} MHz {sum(r[2] for r in busy) / len(busy):6.0f} W ({len(busy)} samples) reasons {reasons}")
PY
}

# cap_left — seconds left under $CAP (default 570) since gpu_setup.
# gpu_dense_gap GAP [LIMIT] — oft_serve_gpu's dense serve with --gap-ms GAP ($OUT/serve_gapGAP.log, a phase
#                     mark), stage lines printed; gpu_torch_gap GAP [LIMIT] — the PyTorch baseline the same
#                     way ($OUT/torch_gapGAP.{log,json}). LIMIT: the timeout in seconds (100 / 130).
cap_left() { echo $(( ${CAP:-570} - $(el) )); }
gpu_dense_gap() {
  gpu_mark "dense_gap$1"
  timeout "${2:-100}" "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --gap-ms "$1" > "$OUT/serve_gap$1.log" 2>&1
  echo "---- dense, --gap-ms $1 (rc $?) at $(el) s"; grep -E "^  (vision|llm|head|serve) " "$OUT/serve_gap$1.log"
}
gpu_torch_gap() {
  gpu_mark "torch_gap$1"
  timeout "${2:-130}" python3 benches/gpu/torch_baseline.py --iters 30 --gap-ms "$1" --json "$OUT/torch_gap$1.json" \
    > "$OUT/torch_gap$1.log" 2>&1
  echo "---- PyTorch, --gap-ms $1 (rc $?) at $(el) s"; tail -7 "$OUT/torch_gap$1.log" | head -4
}
# gpu_spaced_serves — with the time under CAP: the dense serve at --gap-ms 200, the PyTorch baseline at 0 and
#                     200, the SM clock logged and summarised per phase (s8c, s9b).
gpu_spaced_serves() {
  gpu_clock_start
  [ "$(cap_left)" -gt 45 ] && gpu_dense_gap 200
  local gap left
  for gap in 0 200; do
    left=$(cap_left); [ "$left" -gt 60 ] || break
    gpu_torch_gap $gap $(( left - 8 ))
  done
  gpu_clock_summary
}

# gpu_packed_out NAME — for a script whose logs outnumber the 8 files a call brings back: the printout is copied
#                     into $OUT/stdout.txt, $OUT is moved to /tmp/NAME_work (then call gpu_setup NAME), and on exit
#                     that folder is packed into $OUT/NAME.tar.xz.
gpu_packed_out() {
  GPU_BACK="${OUT:-/tmp/$1_back}"
  mkdir -p "$GPU_BACK" && GPU_BACK="$(cd "$GPU_BACK" && pwd)"  # absolute: gpu_setup changes directory
  export OUT="/tmp/$1_work"
  GPU_PACK="$1"
  exec > >(tee "$GPU_BACK/stdout.txt") 2>&1
  trap 'tar cJf "$GPU_BACK/$GPU_PACK.tar.xz" -C "$OUT" . 2>/dev/null; echo "packed $(du -h "$GPU_BACK/$GPU_PACK.tar.xz" | cut -f1)"' EXIT
}
# gpu_service_suites — the service's CUDA suites (parity's CUDA cases, cuda_graphs, skip_mechanisms, refresh_engine)
#                     with CLEANGATE_CUDA_TESTS=1 and the caller's environment, each limited to $SUITE_TIMEOUT s
#                     (default 120); logs in $OUT/<name>_tests.log, rcs appended (the result lines are the caller's to
#                     print).
gpu_service_suites() {
  local t filter
  for t in parity cuda_graphs skip_mechanisms refresh_engine; do
    # parity: the CUDA cases only (the CLI case needs the cleangate binary, which the scripts do not carry).
    filter=""
    [ "$t" = parity ] && filter=parity_cuda
    CLEANGATE_CUDA_TESTS=1 timeout "${SUITE_TIMEOUT:-120}" "$BIN/${t}_tests" --test-threads 1 $filter > "$OUT/${t}_tests.log" 2>&1
    rcs="$rcs $t=$?"
  done
}
# gpu_ptxas_tma — ptxas' own report (registers, spills, C75xx performance notes) on the TMA flash family, compiled
#                     by nvcc as NVRTC compiles it (common.cuh + hopper.cuh + attention_flash_tma.cu, sm_90a); the whole
#                     report in $OUT/ptxas.txt, its notes and register lines printed.
gpu_ptxas_tma() {
  local nvcc src=/tmp/gpu_ptxas_tma.cu
  nvcc="$(command -v nvcc || echo /usr/local/cuda/bin/nvcc)"
  cat kernels/cuda/common.cuh kernels/cuda/hopper.cuh kernels/cuda/attention_flash_tma.cu > "$src"
  timeout 120 "$nvcc" -arch=sm_90a -cubin -std=c++17 -Xptxas -v,-warn-spills -o /tmp/gpu_ptxas_tma.cubin "$src" > "$OUT/ptxas.txt" 2>&1
  echo "---- nvcc rc $? at $(el) s"
  grep -E "error|warning|C75|registers|spill" "$OUT/ptxas.txt" | head -16
}
# gpu_sweep LABEL BIN [ARGS] — BIN/oft_serve_gpu's dense serve and issue 6's sweep (20 runs, 20 ms apart; a phase mark; ARGS passed on),
#                     log $OUT/sweep_LABEL.log, the rows printed; appends sweep_LABEL=rc. SWEEP_TIMEOUT: its limit in s
#                     (default 110).
# TARGET_ARMS — the sweep arms that issues 6 and 7's targets read (dense, the two refresh presets, delete / reuse ×
#                     primary / all at r = 0.9), as repeatable --arm arguments: gpu_sweep LABEL BIN "${TARGET_ARMS[@]}".
TARGET_ARMS=(--arm dense --arm "vc+refresh r=0.9" --arm "vp+refresh r=0.9" --arm "delete primary r=0.9"
  --arm "reuse primary r=0.9" --arm "delete all r=0.9" --arm "reuse all r=0.9")
gpu_sweep() {
  local label=$1 bin=$2
  shift 2  # the rest: more oft_serve_gpu arguments
  gpu_mark "sweep $label"
  timeout "${SWEEP_TIMEOUT:-110}" "$bin/oft_serve_gpu" --runs 20 --warmup 3 --sweep --gap-ms 20 "$@" > "$OUT/sweep_$label.log" 2>&1
  rcs="$rcs sweep_$label=$?"
  echo "---- dense + sweep, $label ($bin $*), at $(el) s"
  grep -E "^  (vision|llm|head|serve) |^  (arm|dense|reuse|delete|vc|vp)" "$OUT/sweep_$label.log"
}
# gpu_flash_sass — the SASS of the flash kernels a serve launches (decoder k2w6 / k2 / w8 at d 128, ViTs w8 d 64
#                     and the 4-warp d 80), one file each in $OUT/sass/ (read line by line on the CPU machine), and
#                     their opcode histograms printed. Needs this run's NVRTC cache filled (after gpu_tests_core).
gpu_flash_sass() {
  local all=/tmp/flash_sass_all
  local names="attention_flash_k2w6_bf16_d128 attention_flash_k2_bf16_d128 attention_flash_w8_bf16_d128 attention_flash_w8_bf16_d64 attention_flash_bf16_d80"
  # shellcheck disable=SC2086
  bash benches/gpu/sass_hist.sh "$CLEANGATE_KERNEL_CACHE" "$all" $names 2>&1 | grep -E "^----|^  loop" | cut -c1-220
  mkdir -p "$OUT/sass"
  python3 - "$all" "$OUT/sass" $names <<'PY'
import os, re, sys
src, dst, want = sys.argv[1], sys.argv[2], set(sys.argv[3:])
for f in sorted(os.listdir(src)):
    if not f.endswith(".sass"):
        continue
    cur, lines = None, []
    def flush():
        if cur in want and lines:
            open(os.path.join(dst, cur + ".sass"), "w").write("".join(lines))
    for line in open(os.path.join(src, f)):
        m = re.match(r"\s*Function : (\S+)", line)
        if m:
            flush()
            cur, lines = m.group(1), []
        if cur in want and line.strip():
            lines.append(line)
    flush()
print("sass files:", sorted(os.listdir(dst)))
PY
}
# gpu_flash_ncu LIMIT — Nsight Compute (full set, the clocks left alone: METHOD.md) on the decoder's flash launches in
#                     flash_split's key-group test: per case a one-group launch, then the key-group one, so the first
#                     four matches are 375 rows (w8, k2w6) and 375 + 230 base columns (w8, k2w6). The report, its
#                     details page and its source page (stall samples per SASS instruction, CSV) go to $OUT; the
#                     headline metrics are printed. LIMIT: ncu's timeout in seconds.
gpu_flash_ncu() {
  local ncu
  ncu="$(command -v ncu || echo /usr/local/cuda/bin/ncu)"
  CLEANGATE_CUDA_TESTS=1 timeout "$1" "$ncu" -k "regex:attention_flash_(k2w6|w8)_bf16_d128" -c 4 \
    --set full --clock-control none -o "$OUT/ncu_flash" -f \
    "$BIN/kernels_tests" --test-threads 1 key_groups_match_one_group > "$OUT/ncu_run.txt" 2>&1
  echo "---- ncu (rc $?) at $(el) s"; tail -4 "$OUT/ncu_run.txt"
  "$ncu" --import "$OUT/ncu_flash.ncu-rep" --page details > "$OUT/ncu_details.txt" 2>&1
  grep -E "^  [a-z_]+|Duration|Issue Slots Busy|Issued Ipc|Eligible Warps|Active Warps Per|Warp Cycles Per Issued|No Eligible|Registers Per|Achieved Occupancy|Theoretical Occupancy|L2 Hit|Mem Busy|Executed Instructions  " \
    "$OUT/ncu_details.txt" | sed -E 's/ {2,}/  /g' | head -80
  "$ncu" --import "$OUT/ncu_flash.ncu-rep" --page source --print-source sass --csv > "$OUT/ncu_source.csv" 2> "$OUT/ncu_source.err"
  echo "source page rc $? ($(wc -l < "$OUT/ncu_source.csv") lines)"; head -c 300 "$OUT/ncu_source.err"
}
# gpu_tune_vision — oft_serve_gpu --tune-vision 3 (the ViT GEMMs' algorithms chosen in the embedding graph, then
#                     heuristic and tuned picks in alternating rounds), its timeout the time left under CAP.
gpu_tune_vision() {
  gpu_mark "tune vision"
  local limit=$(( $(cap_left) - 5 ))
  # TUNE_LIMIT bounds the search and its rounds (a caller that still has other work after it).
  [ -n "${TUNE_LIMIT:-}" ] && [ "$limit" -gt "$TUNE_LIMIT" ] && limit=$TUNE_LIMIT
  timeout "$limit" "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --gap-ms 20 --tune-vision 3 > "$OUT/serve_tune.log" 2>&1
  rcs="$rcs serve_tune=$?"
  grep -E "^  (vision|llm|head|serve) |tuning in the graph|^    (SigLIP|DINOv2)|^  (arm|heuristic|tuned)|Error|error" "$OUT/serve_tune.log"
}

# gpu_rollout_fitting FULL HALF — issue 7's five arms in rollout with 300 serves an arm if more than FULL s of CAP
#                     are left, with 150 if more than HALF are, else a line saying it was skipped.
gpu_rollout_fitting() {
  if [ "$(cap_left)" -gt "$1" ]; then
    gpu_rollout_arms
  elif [ "$(cap_left)" -gt "$2" ]; then
    CHUNKS=150 gpu_rollout_arms
  else
    echo "---- rollout skipped: $(cap_left) s left"
  fi
}
# The end of a session script: gpu_rollout_fitting FULL HALF (default: never 300 serves, 150 if 340 s of CAP are
# left), the clock summary, and the rc line.
gpu_rollout_and_close() {
  gpu_rollout_fitting "${1:-999999}" "${2:-340}"
  gpu_clock_summary
  echo "rc:$rcs total $(el) s"
}
# gpu_rollout_short LABEL BIN CHUNKS ARMS [VAR=VALUE...] — BIN/rollout_gpu with CHUNKS serves an arm over ARMS,
#                     W = 400 ms, episodes of 50, no contention phase, those variables set (a phase mark); log
#                     $OUT/rollout_LABEL.log, the arms' rows and A's stage line printed; appends rollout_LABEL=rc.
#                     Timeout $ROLLOUT_SHORT_TIMEOUT, default 30 s (load, warm-up) + 0.3 s a serve (at W = 400 ms
#                     two controllers make 0.2 s a serve; s25c's fixed 75 s cut a third arm off).
gpu_rollout_short() {
  local label=$1 bin=$2 chunks=$3 arms=$4
  shift 4
  local narms limit
  narms=$(echo "$arms" | tr ',' '\n' | grep -c .)
  limit=${ROLLOUT_SHORT_TIMEOUT:-$(( 30 + chunks * narms * 3 / 10 ))}
  gpu_mark "rollout $label"
  env "$@" timeout "$limit" "$bin/rollout_gpu" --chunks "$chunks" --window-ms 400 --episode 50 --arms "$arms" \
    --contention-chunks 0 > "$OUT/rollout_$label.log" 2>&1
  rcs="$rcs rollout_$label=$?"
  echo "---- rollout $label ($arms, $chunks serves${*:+, $*}) at $(el) s"
  grep -E "^  (arm |vc|vp|dense)|A \(.*stage p50" "$OUT/rollout_$label.log"
}
# gpu_demo LABEL BIN [WAIT] — BIN/cleangate demo (vc+refresh, synthetic:oft-7b, 60 chunks at W = 400 ms, one process with
#                     the service and the controller through iceoryx2; --wait and --client-wait WAIT, default event; a
#                     phase mark; timeout $DEMO_TIMEOUT, default 90 s); log $OUT/demo_LABEL.log and metrics
#                     $OUT/demo_LABEL.json, the start-up's ready lines and the latency rows printed; appends demo_LABEL=rc.
gpu_demo() {
  local label=$1 bin=$2 wait=${3:-event}
  gpu_mark "demo $label"
  timeout "${DEMO_TIMEOUT:-90}" "$bin/cleangate" demo --model synthetic:oft-7b --device cuda --preset vc+refresh --chunks 60 \
    --episodes 1 --status-interval-s 0 --wait "$wait" --client-wait "$wait" --metrics-out "$OUT/demo_$label.json" \
    > "$OUT/demo_$label.log" 2>&1
  rcs="$rcs demo_$label=$?"
  echo "---- demo $label, vc+refresh, --wait $wait at $(el) s"
  grep -E "ready on|skip mode warmed|^(round_trip|queue|serve|upload|vision|llm|head|refresh) |^chunks" \
    "$OUT/demo_$label.log" | head -16
}

# gpu_tests_serve_host — the CUDA tests of the serve path's host work (the kernels' image tests: the card's crop
#                     against the CPU's; skip_mechanisms; refresh_engine), result lines printed, rcs appended; a failed
#                     test ends the script (no timing on binaries that fail).
gpu_tests_serve_host() {
  CLEANGATE_CUDA_TESTS=1 timeout 60 "$BIN/kernels_tests" --test-threads 4 image > "$OUT/kernels_tests.log" 2>&1
  rcs="$rcs kernels_image=$?"
  grep -hE "^test result|FAILED|panicked at" "$OUT/kernels_tests.log" | head -4
  gpu_tests_sparse
  gpu_stop_if_failed
}
# gpu_tests_gpu_resize — the CUDA tests of the GPU resize (session 37, off by default: CLEANGATE_GPU_RESIZE=1): the
#                     kernels' image tests (the card's resize_u8 against Pillow's goldens and the direct 2-D filter)
#                     and skip_mechanisms' 256-frame pixel test with the switch on (the graph's crop of the GPU's resize
#                     against the host's). Result lines printed; not in $rcs, so a failure stops no timing (the
#                     benchmarks send 224 frames and never take this path).
gpu_tests_gpu_resize() {
  CLEANGATE_CUDA_TESTS=1 timeout 60 "$BIN/kernels_tests" --test-threads 4 image > "$OUT/kernels_image_tests.log" 2>&1
  local k=$?
  CLEANGATE_GPU_RESIZE=1 CLEANGATE_CUDA_TESTS=1 timeout 60 "$BIN/skip_mechanisms_tests" --test-threads 1 \
    another_size > "$OUT/gpu_resize_tests.log" 2>&1
  echo "gpu resize tests: kernels image rc $k, skip_mechanisms another_size (CLEANGATE_GPU_RESIZE=1) rc $?"
  grep -hE "^test result|FAILED|panicked at" "$OUT/kernels_image_tests.log" "$OUT/gpu_resize_tests.log" | head -6
}
# gpu_tests_decoder — the CUDA tests a decoder change touches: skip_mechanisms and refresh_engine (gpu_tests_sparse), then
#                     cuda_graphs (one thread, 90 s), result lines printed, rcs appended; a failed test ends the script.
gpu_tests_decoder() {
  gpu_tests_sparse
  CLEANGATE_CUDA_TESTS=1 timeout 90 "$BIN/cuda_graphs_tests" --test-threads 1 > "$OUT/cuda_graphs_tests.log" 2>&1
  rcs="$rcs cuda_graphs=$?"
  grep -hE "^test result|FAILED|panicked at" "$OUT/cuda_graphs_tests.log" | head -4
  gpu_stop_if_failed
}
# gpu_stop_if_failed — ends the script when a test recorded in $rcs failed (no timing on binaries that fail).
gpu_stop_if_failed() {
  case "$rcs" in *=[1-9]*) echo "a test failed: no timing"; echo "rc:$rcs total $(el) s"; exit 1 ;; esac
}
# gpu_rollout_ab ROUNDS LIMIT — the two refresh arms in rollout (100 serves an arm, no contention phase), old ($BIN/old)
#                     then new ($BIN) per round, one process each, each limited to LIMIT s and skipped with less than
#                     that left under CAP; logs $OUT/rollout_<old|new><round>.log, the arm and stage lines printed.
gpu_rollout_ab() {
  local round v bin
  for round in $(seq 1 "$1"); do
    for v in old new; do
      bin="$BIN"; [ "$v" = old ] && bin="$BIN/old"
      [ "$(cap_left)" -gt "$2" ] || return 0
      gpu_mark "rollout_$v$round"
      timeout "$2" "$bin/rollout_gpu" --chunks 100 --contention-chunks 0 --window-ms 400 --episode 50 \
        --arms vc+refresh,vp+refresh > "$OUT/rollout_$v$round.log" 2>&1
      rcs="$rcs rollout_$v$round=$?"
      echo "== rollout $v$round at $(el) s"
      grep -E "^  (vc|vp)|stage p50" "$OUT/rollout_$v$round.log" | cut -c1-170
    done
  done
}
# gpu_sweep_ab LIMIT — the target arms' sweep, new then old, each limited to LIMIT s and skipped with less left.
gpu_sweep_ab() {
  local v bin
  for v in new old; do
    bin="$BIN"; [ "$v" = old ] && bin="$BIN/old"
    [ "$(cap_left)" -gt "$1" ] || return 0
    SWEEP_TIMEOUT=$1 gpu_sweep "$v" "$bin" "${TARGET_ARMS[@]}" > /dev/null
    echo "== sweep $v at $(el) s"
    grep -E "^  (arm|dense|vc|vp|reuse|delete)" "$OUT/sweep_$v.log" | cut -c1-120
  done
}
