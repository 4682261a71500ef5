"""The machine side of the emittance plugin: configuration, the EPICS adapter, and a simulated IOC.

- :mod:`.config`: one YAML per machine (``configs/lcls.yaml``, ``configs/facet2.yaml``), pydantic-validated.
- :mod:`.adapter`: :class:`MachineAdapter`, a ``BeamSizeSource`` over pyepics with dry-run, limit checks,
  write-then-verify, beam checks, restore on exit, and an event log of every get/put.
- :mod:`.ioc` / :mod:`.ioc_cli`: a caproto IOC serving a machine's PVs with fault switches.

Submodules that need pyepics, caproto or torch are imported on use, not here.
"""

from .config import ConfigError, MachineConfig, available_machines, load_machine_config
from .errors import MachineUnsafe, MeasurementFailed

__all__ = [
    "ConfigError",
    "MachineAdapter",
    "MachineConfig",
    "MachineUnsafe",
    "MeasurementFailed",
    "available_machines",
    "load_machine_config",
]


def __getattr__(name: str):
    # MachineAdapter pulls in torch; import it only when asked for.
    if name == "MachineAdapter":
        from .adapter import MachineAdapter

        return MachineAdapter
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
