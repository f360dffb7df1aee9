#!/usr/bin/env bash
# Quick start on a fresh clone: set up .venv (if absent) and run the main job or the tests.
#   ./quickstart.sh run          # the main job: falling-ball Case 1 bounces (quick preset) -> results/
#   ./quickstart.sh convergence  # Example 1 convergence studies (both cases) -> results/
#   ./quickstart.sh test         # the default test suite (includes the mpiexec -n 2 tests)
set -euo pipefail
cd "$(dirname "$0")"

find_python() {
    local c
    for c in "${PYTHON:-}" python3.12 python3.13; do
        [ -n "$c" ] || continue
        if command -v "$c" >/dev/null 2>&1 && "$c" -c 'import sys; assert sys.version_info >= (3, 12)' 2>/dev/null; then
            echo "$c"; return 0
        fi
    done
    # pyenv installs that are present but not the active version
    for c in "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.1[2-9]*/bin/python3; do
        if [ -x "$c" ] && "$c" -c 'import sys; assert sys.version_info >= (3, 12)' 2>/dev/null; then
            echo "$c"; return 0
        fi
    done
    echo "error: Python >= 3.12 not found (set PYTHON=/path/to/python3.12)" >&2
    return 1
}

setup() {
    if [ ! -x .venv/bin/python ]; then
        py=$(find_python)
        echo "creating .venv with $py" >&2
        "$py" -m venv .venv
        .venv/bin/python -m pip install -q --upgrade pip
    fi
    # (re)install when the package or a test dependency is missing (mkdocs: the docs test)
    if ! .venv/bin/python -c 'import diffuse_fsi, pytest, mkdocs, material, mkdocstrings_handlers.python, adios2' 2>/dev/null; then
        .venv/bin/python -m pip install -q -e '.[test]'
    fi
}

cmd=${1:-run}
shift || true
setup
case "$cmd" in
    run)
        # serial, one thread: at this size (about 5k cells) 2 ranks are slower than 1 (docs/performance.md)
        OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} exec .venv/bin/diffuse-fsi run falling-ball-case1 --preset quick --out results/falling-ball-case1-quick "$@"
        ;;
    convergence)
        for c in mms-case1 mms-case2; do
            .venv/bin/diffuse-fsi convergence "$c" --levels 0,1,2,3 --out "results/$c" "$@"
        done
        ;;
    test)
        exec .venv/bin/python -m pytest "$@"
        ;;
    *)
        echo "usage: ./quickstart.sh run|convergence|test [args...]" >&2
        exit 2
        ;;
esac
