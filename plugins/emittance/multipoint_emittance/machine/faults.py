"""Fault switches of the simulated IOC: what can go wrong, as PVs (switchable at run time) and start values.

Each switch is the PV ``<simulation.fault_prefix>FAULT:<NAME>``:

- ``DISCONNECT`` (string): the PV of that name stops being served (its channels are disconnected).
- ``STUCK`` (string): the magnet of that name (or setpoint PV) accepts puts but its readback never moves.
- ``NO_BEAM`` (0/1): rate and permit go to 0; screens show no beam; wire scans fail.
- ``CORRUPT_IMAGES`` (int): the next N image reads by a client get garbage (-1: all of them).
- ``WIRE_DELAY`` (s): extra duration of every wire scan.
- ``WIRE_NO_START`` (0/1): a wire-scan request is taken (the support PV reads the request value) but no scan
  starts, as when nothing picks requests up.
"""

from __future__ import annotations

from dataclasses import dataclass, fields


@dataclass
class Faults:
    """Current fault state; field names are the switch names in lower case."""

    disconnect: str = ""
    stuck: str = ""
    no_beam: int = 0
    corrupt_images: int = 0
    wire_delay: float = 0.0
    wire_no_start: int = 0

    @staticmethod
    def pv_name(prefix: str, field: str) -> str:
        """The switch PV for ``field`` (e.g. ``"no_beam"`` -> ``"<prefix>FAULT:NO_BEAM"``)."""
        return f"{prefix}FAULT:{field.upper()}"

    @classmethod
    def names(cls) -> list[str]:
        return [f.name for f in fields(cls)]
