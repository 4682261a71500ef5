"""Optional extras the tests need: skipped on a developer's machine without them, an error in CI.

CI (``CI=true``, set by the runner of ``.ci/run``) installs every extra through ``scripts/setup.sh``, so a
missing one there is a broken setup, not a reason to skip: :func:`require_extra` then raises.
"""

from __future__ import annotations

import importlib
import os

import pytest


def require_extra(module: str, extra: str):
    """Import ``module`` (from the optional extra ``extra``); skip the calling test module if it is missing,
    unless ``CI`` is set, where the import error is raised (the setup failed to install the extra)."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            raise ImportError(
                f"{module} is missing in CI: scripts/setup.sh installs the {extra!r} extra; check its output ({exc})"
            ) from exc
        pytest.skip(f"{module} not installed (pip install -e '.[{extra}]')", allow_module_level=True)
