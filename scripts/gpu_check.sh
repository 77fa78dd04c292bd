#!/usr/bin/env bash
# GPU check: on a (fresh) machine with a GPU, list the EGL devices, benchmark single, db-2 and 2d-2
# with --require-gpu, run the golden-image tests under IceT's tolerance, and print a summary table.
#
#   scripts/gpu_check.sh [--allow-software] [--size WxH] [--frames N] [--model MODEL]
#
# Results go to $OUT (or ./gpu_check_out): devices.json, bench-<config>.json, *.log, golden.log,
# summary.txt. --allow-software drops --require-gpu: a dry run on llvmpipe. Exit status 0 when
# every step passed, 1 when one failed, 2 when the machine cannot run parrender at all.
# Budget: under 5 minutes on a GPU (first model build and numba compilation included).
set -uo pipefail
cd "$(dirname "$0")/.."

SIZE=1920x1080
FRAMES=60
MODEL=""
REQUIRE=(--require-gpu)
# NAME+pbo runs NAME with --readback pbo: a GPU decides whether PBO readback becomes the default
CONFIGS=(single db-2 2d-2 single+pbo db-2+pbo)
while [ $# -gt 0 ]; do
    case "$1" in
        --allow-software) REQUIRE=() ;;
        --size) SIZE="$2"; shift ;;
        --frames) FRAMES="$2"; shift ;;
        --model) MODEL="$2"; shift ;;
        -h|--help) sed -n '2,9p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "gpu_check: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done

OUT_DIR="${OUT:-./gpu_check_out}"
mkdir -p "$OUT_DIR" || { echo "gpu_check: cannot create $OUT_DIR" >&2; exit 2; }
OUT_DIR="$(cd "$OUT_DIR" && pwd)"
rm -f "$OUT_DIR"/bench-*.json "$OUT_DIR"/bench-*.log "$OUT_DIR"/golden.log "$OUT_DIR"/summary.txt
T0=$SECONDS
note() { printf 'gpu_check [%3ds]: %s\n' "$((SECONDS - T0))" "$*"; }
die() { printf 'gpu_check: error: %s\n' "$*" >&2; exit 2; }

# -- system libraries: EGL and libGL (glvnd), installed only where missing, as .ci/run does ----------
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
missing=0
for lib in libEGL.so.1 libGL.so.1; do have_lib "$lib" || missing=1; done
# an EGL vendor library: NVIDIA's (a GPU) or Mesa's (llvmpipe, the fallback)
have_lib libEGL_nvidia.so.0 || have_lib libEGL_mesa.so.0 || missing=1
if [ "$missing" = 1 ]; then
    note "installing the EGL/GL libraries (libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgbm1)"
    if command -v apt-get >/dev/null 2>&1; then
        export DEBIAN_FRONTEND=noninteractive
        SUDO=""
        [ "$(id -u)" = 0 ] || SUDO="sudo"
        { $SUDO apt-get update -qq && $SUDO apt-get install -y -qq --no-install-recommends \
            libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgbm1 >/dev/null; } \
            || die "EGL/GL libraries are missing and apt-get could not install them (offline?)"
    else
        die "EGL/GL libraries (libEGL.so.1, libGL.so.1, an EGL vendor) are missing and there is no apt-get"
    fi
fi
if command -v nvidia-smi >/dev/null 2>&1; then
    note "nvidia-smi: $(nvidia-smi -L 2>&1 | head -4 | tr '\n' ';')"
    if ! have_lib libEGL_nvidia.so.0; then
        # containers get NVIDIA's EGL library only with the graphics capability
        note "warning: an NVIDIA GPU but no libEGL_nvidia.so.0: EGL will offer only llvmpipe" \
             "(containers need NVIDIA_DRIVER_CAPABILITIES=graphics or all)"
    fi
fi

# -- Python environment ----------------------------------------------------------------------------
PY=.venv/bin/python
if ! "$PY" -c 'import parrender, moderngl, numba, pytest, PIL' >/dev/null 2>&1; then
    note "creating .venv and installing parrender (pip install -e '.[test]')"
    if [ ! -x "$PY" ] || ! "$PY" -c 'import sys' >/dev/null 2>&1; then
        rm -rf .venv
        python3 -m venv .venv || die "python3 -m venv failed (Debian/Ubuntu: apt-get install python3-venv)"
    fi
    { "$PY" -m pip install -q --upgrade pip && "$PY" -m pip install -q -e '.[test]'; } >"$OUT_DIR/pip.log" 2>&1 \
        || die "pip install -e '.[test]' failed (offline?): see $OUT_DIR/pip.log"
fi
# -m parrender.cli, not .venv/bin/parrender: a copied venv's console scripts point at another path
PARRENDER=("$PY" -m parrender.cli)
note "$("$PY" --version 2>&1), $(nproc) cores, output in $OUT_DIR"

failed=()
run_step() {  # run_step NAME TIMEOUT_S CMD...: log to $OUT_DIR/NAME.log, echo it, remember a failure
    local name="$1" limit="$2"
    shift 2
    note "$name: $*"
    timeout --kill-after=10 "$limit" "$@" >"$OUT_DIR/$name.log" 2>&1
    local rc=$?
    cat "$OUT_DIR/$name.log"
    if [ "$rc" != 0 ]; then
        [ "$rc" = 124 ] && note "$name: timed out after ${limit} s"
        note "$name: FAILED (exit $rc)"
        failed+=("$name")
    fi
    return "$rc"
}

# -- 1. devices ------------------------------------------------------------------------------------
run_step devices 60 "${PARRENDER[@]}" devices
"${PARRENDER[@]}" devices --json >"$OUT_DIR/devices.json" 2>/dev/null || true

# -- 2. benchmarks ---------------------------------------------------------------------------------
software=0
model_args=()
[ -n "$MODEL" ] && model_args=("$MODEL")
for config in "${CONFIGS[@]}"; do
    rm -f "$OUT_DIR/bench-$config.json"
    extra=()
    [ "${config%+pbo}" != "$config" ] && extra=(--readback pbo)
    run_step "bench-$config" 100 "${PARRENDER[@]}" bench "${model_args[@]}" -c "${config%+pbo}" --size "$SIZE" \
        --frames "$FRAMES" "${extra[@]}" "${REQUIRE[@]}" --json "$OUT_DIR/bench-$config.json"
    # a software rasterizer fails every config the same way: do not wait for the others
    if [ "${#REQUIRE[@]}" -gt 0 ] && grep -q -- "--require-gpu:" "$OUT_DIR/bench-$config.log"; then
        note "the renderer is a software rasterizer: skipping the remaining benchmarks and the golden tests"
        software=1
        break
    fi
done

# -- 3. golden images under IceT's tolerance ---------------------------------------------------------
# (on a software rasterizer they would test llvmpipe again, which CI does)
if [ "$software" = 0 ]; then
    # PARRENDER_REQUIRE_GPU would make the tests' EGL fixtures skip rather than fail: keep it out
    run_step golden 150 env -u PARRENDER_REQUIRE_GPU PARRENDER_GOLDEN_TOLERANCE=gpu \
        "$PY" -m pytest -q --tb=line -p no:cacheprovider tests/test_render.py::test_golden tests/test_engine_golden.py
    if grep -qE '[0-9]+ skipped' "$OUT_DIR/golden.log"; then
        note "golden: some tests were skipped (see golden.log): no EGL context?"
        failed+=("golden-skipped")
    fi
fi

# -- 4. summary ------------------------------------------------------------------------------------
"$PY" - "$OUT_DIR" "${CONFIGS[@]}" <<'EOF' | tee "$OUT_DIR/summary.txt"
import json, sys
from pathlib import Path

out, configs = Path(sys.argv[1]), sys.argv[2:]
rows = [("config", "workers", "size", "frames", "FPS median", "p95 frame ms", "GL renderer")]
for name in configs:
    path = out / f"bench-{name}.json"
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        status = "failed" if (out / f"bench-{name}.log").exists() else "skipped"
        rows.append((name, "-", "-", "-", status, "-", "-"))
        continue
    s = doc["summary"]
    fps = s.get("fps_median")
    p95 = (s.get("frame_ms") or {}).get("p95")
    rows.append((name, str(doc["config"]["workers"]), "x".join(map(str, doc["size"])), str(s["frames"]),
                 "-" if fps is None else f"{fps:.2f}", "-" if p95 is None else f"{p95:.2f}",
                 doc["machine"]["gl"].get("renderer", "?")))
widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
print()
for r in rows:
    print("  ".join(c.ljust(w) if i in (0, 6) else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))).rstrip())
EOF
golden_line="$(grep -sE '(passed|failed|error)' "$OUT_DIR/golden.log" | tail -1)"
[ "$software" = 1 ] && golden_line="skipped (software rasterizer)"
echo "golden tests (PARRENDER_GOLDEN_TOLERANCE=gpu): ${golden_line:-no result}" | tee -a "$OUT_DIR/summary.txt"
if [ "${#failed[@]}" -gt 0 ]; then
    note "FAILED: ${failed[*]} ($((SECONDS - T0)) s)"
    exit 1
fi
note "all steps passed ($((SECONDS - T0)) s)"
