#!/usr/bin/env bash
# Set up the environment if needed, then tune the emittance of the bundled simulated LCLS injector:
# a durable run record and a rerun recording in runs/demo, one measured emittance at the recommended
# controls (--verify), then a report with figures.
# Extra arguments go to `multipoint run` (e.g. --rerun-serve 9876 to watch live, --measurements 120).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
MP="${VENV:-.venv}/bin/multipoint"
OUT="${OUT:-runs/demo-$(date +%Y%m%d-%H%M%S)}"
"$MP" run emittance-lcls-sim --measurements 80 --seed 0 --verify --out "$OUT" --rerun "$OUT/run.rrd" "$@"
"$MP" report "$OUT"
echo "view the recording: ${VENV:-.venv}/bin/rerun $OUT/run.rrd"
