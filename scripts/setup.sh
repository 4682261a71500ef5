#!/usr/bin/env bash
# Create (or update) the project's virtual environment: pinned CPU torch first, then the project.
# Idempotent; used by demo.sh, test.sh and .ci/run. VENV overrides the location (default .venv).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${VENV:-.venv}"
PY="${PYTHON:-python3}"
# (also when an interrupted setup left a venv without pip: venv completes an existing directory)
if [ ! -x "$VENV/bin/python" ] || [ ! -x "$VENV/bin/pip" ]; then
    "$PY" -m venv "$VENV"
fi
# torch first and pinned: an unpinned torch would pull a multi-GB CUDA build
if ! "$VENV/bin/python" -c "import torch, sys; sys.exit(0 if torch.__version__.startswith('2.13.0') else 1)" 2>/dev/null; then
    "$VENV/bin/pip" install --quiet --disable-pip-version-check "torch==2.13.0"
fi
# the test extra and the optional extras whose tests run in CI (EXTRAS overrides the list)
EXTRAS="${EXTRAS:-test,crosscheck,softioc,gest,xopt,badger,libensemble}"
stamp="$VENV/.multipoint-installed"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ scripts/setup.sh -nt "$stamp" ] \
        || [ "$(cat "$stamp")" != "$EXTRAS" ]; then
    # the distribution was called "multipoint" before it took a name of its own, "multipoint-bax": an old
    # editable install would register every problem twice
    "$VENV/bin/pip" uninstall --quiet --yes multipoint >/dev/null 2>&1 || true
    "$VENV/bin/pip" install --quiet --disable-pip-version-check -e ".[$EXTRAS]"
    echo "$EXTRAS" > "$stamp"
fi
