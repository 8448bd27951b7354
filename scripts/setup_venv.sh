#!/usr/bin/env bash
# Create or update the project's virtual environment .venv/ inside the checkout.
#
#   bash scripts/setup_venv.sh
#
# Uses Python 3.12 or 3.11 (the ROS 2 Jazzy wheels exist only for those); PYTHON=/path/to/python
# chooses one. Installs requirements.txt, then this package in editable mode (--no-deps), then
# compiles the numba kernels into the shared kernel cache and the executables' kernels ahead of
# time (`sensorless-impedance warm-cache`, ~/.cache/sensorless_impedance/numba), so that no node
# compiles them at its first start and none imports numba.
# Idempotent and cheap: a hash of requirements.txt, setup.py, the kernels' source, the venv's
# Python version and the checkout's path is kept in .venv/.setup-hash, and nothing is done while
# it matches.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
STAMP="$VENV/.setup-hash"

log() { echo "setup_venv: $*" >&2; }

# "MAJOR.MINOR" of an interpreter, or nothing if it does not run. (pyenv puts a shim for every
# installed version on PATH, which fails when that version is not selected: so run it, don't
# just look it up.)
python_version() {
    "$1" -c 'import sys; print("%d.%d" % sys.version_info[:2])' 2>/dev/null || true
}

supported() { [[ "$1" == "3.11" || "$1" == "3.12" ]]; }

find_python() {
    local candidates=(python3.12 python3.11 python3) c
    if [[ -n "${PYTHON:-}" ]]; then
        candidates=("$PYTHON")
    fi
    for c in "${candidates[@]}"; do
        command -v "$c" >/dev/null 2>&1 || continue
        if supported "$(python_version "$c")"; then
            echo "$c"
            return 0
        fi
    done
    return 1
}

wanted_hash() {  # $1: the venv's Python version
    {
        cat "$ROOT/requirements.txt" "$ROOT/setup.py" "$ROOT/sensorless_impedance/core/kernels.py"
        echo "python=$1"
        echo "root=$ROOT"
    } | sha256sum | cut -d' ' -f1
}

venv_version=""
if [[ -x "$VENV/bin/python" ]]; then
    venv_version="$(python_version "$VENV/bin/python")"
fi
if [[ -n "${PYTHON:-}" && "$venv_version" != "$(python_version "$PYTHON")" ]]; then
    venv_version=""  # another interpreter was asked for: make the venv anew
fi

if supported "$venv_version"; then
    if [[ -f "$STAMP" && "$(cat "$STAMP")" == "$(wanted_hash "$venv_version")" ]]; then
        exit 0  # up to date
    fi
else
    if ! py="$(find_python)"; then
        if [[ -n "${PYTHON:-}" ]]; then
            log "error: PYTHON=$PYTHON is not a Python 3.12 or 3.11 that runs."
        else
            log "error: no Python 3.12 or 3.11 found (tried python3.12, python3.11, python3)."
        fi
        log "The ROS 2 Jazzy wheels (ros-jazzy-rclpy, ...) exist only for Python 3.11 and 3.12."
        log "Install one of them, or point PYTHON at one: PYTHON=/usr/bin/python3.12 bash $0"
        exit 1
    fi
    venv_version="$(python_version "$py")"
    log "creating $VENV with $py (Python $venv_version)"
    rm -rf "$VENV"
    if ! "$py" -m venv "$VENV"; then
        log "error: '$py -m venv' failed (on Debian/Ubuntu: apt-get install python3-venv)."
        exit 1
    fi
fi

rm -f "$STAMP"  # written back only once every step below has succeeded
log "installing requirements.txt into $VENV (a few minutes the first time)"
"$VENV/bin/python" -m pip install --quiet --upgrade pip
"$VENV/bin/python" -m pip install --quiet -r "$ROOT/requirements.txt"
"$VENV/bin/python" -m pip install --quiet -e "$ROOT" --no-deps
log "compiling the numba kernels into the shared cache (about half a minute the first time)"
"$VENV/bin/sensorless-impedance" warm-cache >&2
wanted_hash "$venv_version" > "$STAMP"
log "ready: $VENV"
