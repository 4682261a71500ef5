"""Optional dependencies of the machine side, each named with the extra that installs it.

The core install of ``multipoint-bax`` needs neither an EPICS client nor a Channel Access server: the machine
adapters take pyepics (extra ``machine``) and the simulated injector IOC takes caproto (extra ``ioc``).
"""

from __future__ import annotations

import importlib
from types import ModuleType

EXTRAS = {"epics": ("pyepics", "machine"), "caproto": ("caproto", "ioc")}


def require(module: str) -> ModuleType:
    """Import ``module`` (a key of :data:`EXTRAS`), or fail saying which package and extra install it."""
    package, extra = EXTRAS[module]
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name != module:
            raise
        raise ModuleNotFoundError(
            f"{package} is not installed; it comes with the '{extra}' extra: pip install 'multipoint-bax[{extra}]'",
            name=module,
        ) from None
