#!/usr/bin/env bash
# Set up the environment if needed, then run the whole test suite. Extra arguments go to pytest.
# The tests run in parallel, one process per core (pytest-xdist), each with one torch thread so that the
# processes do not oversubscribe the cores; TEST_WORKERS=0 runs them in this process, TEST_WORKERS=N in N.
# --dist loadgroup hands out one test at a time, so the long tests (marked slow, collected first) start together.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
workers="${TEST_WORKERS:-auto}"
parallel=()
if [ "$workers" != "0" ]; then
    parallel=(-n "$workers" --dist loadgroup)
    export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
fi
exec "${VENV:-.venv}/bin/python" -m pytest "${parallel[@]}" "$@"
