#!/usr/bin/env bash
# The wheel check (.ci/run runs it after the tests): build the sdist and, from it, the wheel; install
# the wheel with its runtime dependencies into a fresh virtual environment; then, from a folder
# outside the checkout, run the commands a new user runs first. Any failure fails the check.
#
#   scripts/check_wheel.sh            # PYTHON=python3 by default; it needs `build` (the [dist] extra)
#   PYTHON=.venv/bin/python KEEP=1 scripts/check_wheel.sh   # KEEP=1 leaves the work folder behind
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
python="${PYTHON:-python3}"
work="$(mktemp -d "${TMPDIR:-/tmp}/parrender-wheel.XXXXXX")"
if [ "${KEEP:-0}" = 1 ]; then
    echo "check_wheel: work folder $work (kept)"
else
    trap 'rm -rf "$work"' EXIT
fi
fail() { echo "check_wheel: FAILED: $*" >&2; exit 1; }
step() { echo "check_wheel: $* ($(date -u +%H:%M:%S))"; }

"$python" -m build --version >/dev/null 2>&1 ||
    fail "$python has no 'build' module (pip install -e '.[dist]')"

# python -m build makes the sdist, then the wheel from the unpacked sdist: a wheel that runs proves
# the sdist carries everything too
step "building the sdist and the wheel"
"$python" -m build --outdir "$work/dist" "$repo" >"$work/build.log" 2>&1 || { cat "$work/build.log" >&2; fail "python -m build"; }
wheels=("$work"/dist/parrender-*.whl)
sdists=("$work"/dist/parrender-*.tar.gz)
[ -f "${wheels[0]}" ] || fail "no wheel in $work/dist"
[ -f "${sdists[0]}" ] || fail "no sdist in $work/dist"
"$python" -m zipfile -l "${wheels[0]}" >"$work/wheel-files.txt"
for member in parrender/configs/db-2.toml parrender/configs/paths/fly-past.path \
    parrender/render/shaders/mesh.vert.glsl parrender/view/static/view.js parrender/__main__.py; do
    grep -q "^$member " "$work/wheel-files.txt" || fail "the wheel lacks $member"
done
ls -l "$work"/dist

step "installing the wheel into a fresh virtual environment"
"$python" -m venv "$work/venv"
"$work/venv/bin/python" -m pip install -q "${wheels[0]}" || fail "pip install of the wheel"

# a folder outside the checkout, no PYTHONPATH, the kd-tree caches in a throw-away user cache folder
mkdir -p "$work/run"
cd "$work/run"
unset PYTHONPATH
export XDG_CACHE_HOME="$work/cache"
unset PARRENDER_CACHE_DIR
parrender="$work/venv/bin/parrender"
where="$("$work/venv/bin/python" -c 'import parrender; print(parrender.__file__)')"
case "$where" in
    "$work/venv/"*) ;;
    *) fail "parrender imports from $where, not from the installed wheel" ;;
esac
"$work/venv/bin/python" -m parrender --version || fail "python -m parrender --version"

step "parrender bench -c db-2 --frames 3 --size 320x180"
"$parrender" bench -c db-2 --frames 3 --size 320x180 || fail "parrender bench"
step "parrender render -c 2d-2 -o x.png"
"$parrender" render -c 2d-2 -o x.png || fail "parrender render"
[ -s x.png ] || fail "render wrote no x.png"
step "parrender compare -c db-2 --frames 3 -o r/"
"$parrender" compare -c db-2 --frames 3 -o r/ || fail "parrender compare"
for f in r/index.html r/results.json r/summary.md; do
    [ -s "$f" ] || fail "compare wrote no $f"
done
step "passed: the wheel installs and runs bench, render and compare outside the checkout"
