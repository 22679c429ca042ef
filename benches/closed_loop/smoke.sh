#!/usr/bin/env bash
# Closed-loop smoke test (CI): one LIBERO-Spatial episode and one Meta-World episode end to end against
# `cleangate serve --model synthetic:oft-tiny` (random weights: success is not expected; every chunk must
# be answered Ok, every episode must complete and the server must exit 0 on SIGINT).
#
#   benches/closed_loop/smoke.sh            (CLEANGATE_BIN, CLEANGATE_VENV_DIR, MUJOCO_GL=egl|osmesa)
#
# 1. GL: MUJOCO_GL=egl (default) needs libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 libgl1
#    libglx-mesa0 (Mesa llvmpipe on a CPU-only box); MUJOCO_GL=osmesa needs libosmesa6. Missing packages
#    are installed with apt-get when running as root (CI: a fresh Debian 12), else the script stops.
# 2. The simulator venvs: setup_venvs.sh (created once from PyPI, then reused).
# 3. Each simulator: harness.py starts the server, runs 1 episode with fast rendering, --require-ok.
# Prints each stage's wall time.
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
export CLEANGATE_VENV_DIR="${CLEANGATE_VENV_DIR:-$HOME/.cache/cleangate/venvs}"
BIN="${CLEANGATE_BIN:-$REPO/target/release/cleangate}"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
OUT="${SMOKE_OUT:-$(mktemp -d /tmp/cleangate-smoke.XXXXXX)}"
t_all=$(date +%s)
stamp() { echo "smoke: $1 took $(( $(date +%s) - $2 )) s"; }

[ -x "$BIN" ] || { echo "smoke: cleangate binary not found at $BIN (cargo build --release, or set CLEANGATE_BIN)" >&2; exit 1; }

# -- 1. GL packages --------------------------------------------------------------------------------
t=$(date +%s)
case "$MUJOCO_GL" in
  egl) pkgs=(libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 libgl1 libglx-mesa0) ;;
  osmesa) pkgs=(libosmesa6 libgl1-mesa-dri); export PYOPENGL_PLATFORM=osmesa ;;
  *) echo "smoke: MUJOCO_GL must be egl or osmesa, not '$MUJOCO_GL'" >&2; exit 1 ;;
esac
missing=()
for p in "${pkgs[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "smoke: apt-get install ${missing[*]}"
    DEBIAN_FRONTEND=noninteractive apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  else
    echo "smoke: missing Debian packages ${missing[*]} (install them as root)" >&2; exit 1
  fi
fi
stamp "GL packages" "$t"

# -- 2. venvs ----------------------------------------------------------------------------------------
t=$(date +%s)
"$HERE/setup_venvs.sh" libero metaworld
stamp "venvs" "$t"

# -- 3. one episode per simulator ---------------------------------------------------------------------
common=(--cleangate-bin "$BIN" --model synthetic:oft-tiny --arm "smoke=--status-interval-s 0" --init-states 0
        --fast --require-ok --request-timeout-ms 120000 --ready-timeout-s 900)

t=$(date +%s)
"$CLEANGATE_VENV_DIR/libero/bin/python" "$HERE/harness.py" --sim libero --suite libero_spatial --tasks 0 \
  --libero-soft-reset --out "$OUT/libero" "${common[@]}"
stamp "LIBERO-Spatial episode" "$t"

t=$(date +%s)
"$CLEANGATE_VENV_DIR/metaworld/bin/python" "$HERE/harness.py" --sim metaworld --tasks drawer-open-v3 \
  --out "$OUT/metaworld" "${common[@]}"
stamp "Meta-World episode" "$t"

echo "smoke: ok (outputs in $OUT)"
stamp "total" "$t_all"
