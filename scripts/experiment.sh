#!/usr/bin/env bash
# Run the simulated experiment (default: the embedded scenario "paper") and write the bag,
# metrics.json and figures to results/ (relative to the current directory; run from the checkout).
#
#   bash scripts/experiment.sh [ARGS...]     # ARGS go to `sensorless-impedance experiment`
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup_venv.sh"
exec "$ROOT/.venv/bin/sensorless-impedance" experiment "$@"
