#!/usr/bin/env bash
# Set up .venv/ and run the test suite. Extra arguments go to pytest; paths are relative to the
# checkout, and naming a test file or node id runs only that instead of all of test/.
#
#   bash scripts/test.sh                            # everything
#   bash scripts/test.sh -k operator -x
#   bash scripts/test.sh test/test_operator.py
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup_venv.sh"
cd "$ROOT"

# Headless figures; ROS discovery confined to this machine's loopback.
export MPLBACKEND="${MPLBACKEND:-Agg}"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"

targets=(test)
for arg in "$@"; do
    if [[ "$arg" == *::* || ( "$arg" != -* && -e "$arg" ) ]]; then
        targets=()
        break
    fi
done

# The linter first (configuration: ruff.toml); a finding fails the run as a test would.
"$ROOT/.venv/bin/ruff" check --quiet "$ROOT" || {
    echo "test.sh: error: ruff check found the problems above (configuration: ruff.toml)." >&2
    exit 1
}

status=0
"$ROOT/.venv/bin/python" -m pytest "${targets[@]}" -q "$@" || status=$?
if [[ $status -eq 5 ]]; then
    echo "test.sh: error: pytest collected no tests (exit code 5); that counts as a failure." >&2
    exit 1
fi
exit "$status"
