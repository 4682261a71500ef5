"""The machine adapter: a :class:`~multipoint_emittance.source.BeamSizeSource` over EPICS (pyepics).

Usage::

    cfg = load_machine_config("lcls")
    with MachineAdapter(cfg, event_log="run/events.jsonl") as machine:
        sizes = machine.beam_sizes(controls, quad_kg)   # (n, 3) in kG m / kG, (n,) in kG

Entering connects every PV a measurement reads or writes (or refuses, writing nothing) and saves the
starting setpoints; leaving restores them, also on an exception or Ctrl-C. Each measurement checks the
targets against bounds and drive limits, writes and verifies the magnets (a batch the server refuses is put
back), checks the beam, and measures on the configured diagnostic. A failed measurement gives NaN and its
reason; when going on is unsafe (a magnet PV lost, magnets repeatedly not following, too many failures in a
row) the adapter restores the magnets and raises :class:`MachineUnsafe`. A restore is tried once, every
magnet whatever happens to the others; ``not_restored`` says which magnets it could not verify, and why.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from multipoint.common.runtime import hold_stop_signals

from ..source import BeamSizes
from . import diagnostics
from .config import MachineConfig
from .epics_io import EpicsIO
from .errors import DryRunChecked, MachineUnsafe, MagnetNotSettled, MeasurementFailed, PVDisconnected
from .events import EventSink, JsonlEventLog, make_sink
from .magnets import apply_setpoints, restore_setpoints, within

log = logging.getLogger(__name__)


class MachineAdapter:
    """Beam sizes from a real (or simulated) injector over Channel Access.

    Args:
        config: the machine configuration.
        diagnostic: name of the diagnostic to use (default ``config.diagnostic``).
        dry_run: read everything, write nothing; every measurement returns NaN with reason ``"dry-run: ..."``
            (a check that passed is not a failure: it does not count towards ``max_consecutive_failures``).
        event_log: receives every get/put event: a callable taking a dict, a JSON-lines file path, or ``None``.
        allow_unverified_pvs: let a live run start although PVs it writes or trusts are ``verified: false`` in
            the configuration's ``pv_sources`` (the operator has checked them on the machine).

    Attributes:
        control_names: the control columns of ``beam_sizes`` (e.g. ``("SOL1", "CQ1", "SQ1")``).
        start_setpoints: setpoints saved on entry (or adopted from a run record, :meth:`adopt_start`), by
            magnet name (machine units): where every restore goes back to.
        not_restored: after a restore, each magnet it could not verify back, with why (empty: all verified).
        unverified_pvs: the PVs of this run marked ``verified: false`` (a dry run reads them and says so).
    """

    def __init__(
        self,
        config: MachineConfig,
        diagnostic: str | None = None,
        dry_run: bool = False,
        event_log: EventSink | str | Path | None = None,
        allow_unverified_pvs: bool = False,
    ):
        if diagnostic is not None and diagnostic != config.diagnostic:
            config = config.with_diagnostic(diagnostic)
        self.config = config
        self.control_names: tuple[str, ...] = config.control_names
        self.dry_run = dry_run
        self.allow_unverified_pvs = allow_unverified_pvs
        self.unverified_pvs = config.unverified_pvs()
        self._sink = make_sink(event_log)
        self._io: EpicsIO | None = None
        self.start_setpoints: dict[str, float] = {}
        self.not_restored: dict[str, str] = {}
        self._dirty = False  # True once anything was written since the last restore
        self._magnet_failures = 0
        self._failures = 0

    def log_events_to(self, event_log: EventSink | str | Path) -> None:
        """Send every later get/put event to ``event_log`` as well (e.g. the run record's directory)."""
        previous, new = self._sink, make_sink(event_log)

        def both(event: dict) -> None:
            previous(event)
            new(event)

        self._sink = both
        if self._io is not None:
            self._io.sink = both

    # -- lifecycle -----------------------------------------------------------------------------------------

    @property
    def io(self) -> EpicsIO:
        if self._io is None:
            raise RuntimeError("MachineAdapter is not open: use `with adapter:` or call open() first")
        return self._io

    def open(self) -> MachineAdapter:
        """Connect every PV a measurement reads or writes and save the starting setpoints.

        Raises:
            MachineUnsafe: a live run with unverified PVs and no override, or a PV (magnet, beam state or
                diagnostic) did not connect; nothing written.
        """
        self._check_unverified()
        t = self.config.timing
        self._io = EpicsIO(self._sink, self.dry_run, t.connection_timeout_s, t.put_timeout_s)
        missing = self._io.connect(self.pvs())
        if missing:
            # A run that cannot measure would still move the magnets: refuse before the first write.
            self._io = None
            raise MachineUnsafe(f"PVs did not connect: {missing}; nothing written", restored=True)
        try:
            self.start_setpoints = {m.name: self._io.get_float(m.setpoint_pv) for m in self.config.magnets}
        except PVDisconnected as err:
            self._io = None
            raise MachineUnsafe(f"cannot read the starting setpoints: {err}; nothing written", restored=True) from None
        self._dirty = False
        self.not_restored = {}
        self._magnet_failures = self._failures = 0
        return self

    def _check_unverified(self) -> None:
        """A live run refuses PVs that no public source confirms, unless overridden; a dry run reports them."""
        if not self.unverified_pvs:
            return
        listed = ", ".join(self.unverified_pvs)
        if not self.dry_run and not self.allow_unverified_pvs:
            raise MachineUnsafe(
                f"live run refused: these PVs it writes or trusts are verified: false in the machine configuration's "
                f"pv_sources: {listed}. Check them on the machine, then pass allow_unverified_pvs=true "
                "(-o allow_unverified_pvs=true); nothing written",
                restored=True,
            )
        log.warning(
            "%s uses PVs that no public source confirms (verified: false): %s%s",
            self.config.name,
            listed,
            "" if self.dry_run else " (allowed by allow_unverified_pvs)",
        )

    def pvs(self) -> list[str]:
        """Every PV a measurement reads or writes: magnets (setpoint, readback, drive limits), beam state, and
        the selected diagnostic (its reads and writes, e.g. a wire scan's request and abort PVs)."""
        limits = [pv for m in self.config.magnets if m.read_drive_limits for pv in m.drive_limit_pvs]
        return list(dict.fromkeys(self.config.run_pvs() + limits))

    def adopt_start(self, setpoints: dict[str, float]) -> None:
        """Take ``setpoints`` (by magnet name, e.g. recorded when a run first opened the machine) as the starting
        setpoints every restore goes back to. The magnets count as moved if any setpoint differs from them now,
        so closing restores them even if nothing is written here."""
        names = [m.name for m in self.config.magnets]
        if sorted(setpoints) != sorted(names):
            raise ValueError(f"starting setpoints for {sorted(setpoints)}: expected the magnets {names}")
        moved = any(not within(v, float(setpoints[k]), 0.0, 1e-9) for k, v in self.start_setpoints.items())
        self.start_setpoints = {k: float(setpoints[k]) for k in names}
        self._dirty = self._dirty or (moved and not self.dry_run)

    def close(self) -> bool:
        """Restore the starting setpoints and drop the connection; return whether the restore was verified."""
        if self._io is None:
            return True
        try:
            return self.restore()
        finally:
            self._io.disconnect()
            sink = self._sink
            if isinstance(sink, JsonlEventLog):
                sink.close()
            self._io = None

    def __enter__(self) -> MachineAdapter:
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> None:
        ok = self.close()
        if not ok and exc_type is None:
            raise MachineUnsafe(
                "the starting setpoints could not be restored and verified: "
                + "; ".join(f"{k}: {v}" for k, v in self.not_restored.items()),
                restored=False,
            )

    def restore(self) -> bool:
        """Write the starting setpoints (BCTRL, never BACT) back and wait for the readbacks, once.

        Ctrl-C (and SIGTERM, SIGHUP) is held off until the restore is done. Every magnet is tried whatever
        happens to the others; those not verified back within tolerance are logged and kept in
        ``not_restored`` (with the PV and its value), not raised. A restore that failed is not tried again
        until something is written again (each try waits out the magnet timeout). Returns ``True`` if every
        magnet was verified back.
        """
        if not self._dirty or self.dry_run:
            return not self.not_restored
        targets = [(m, self.start_setpoints[m.name]) for m in self.config.magnets]
        with hold_stop_signals():
            report = restore_setpoints(self.io, targets, self.config.timing)
            self.not_restored = {name: why for name, why in report.items() if why is not None}
            self._dirty = False
        for name, why in self.not_restored.items():
            log.error("not restored: %s: %s", name, why)
        return not self.not_restored

    # -- measurements ---------------------------------------------------------------------------------------

    def beam_sizes(self, controls: Tensor, quad_kg: Tensor) -> BeamSizes:
        """Measure beam sizes at ``n`` settings, in order.

        Args:
            controls: ``(n, dc)`` control settings in the order of ``control_names`` (machine units).
            quad_kg: ``(n,)`` scan-quad settings in kG.

        Returns:
            ``BeamSizes`` with ``sigma`` ``(n, 2)`` in metres at the diagnostic (NaN where a measurement
            failed), ``reasons`` (``None`` or why), and ``sigma_err`` ``(n, 2)`` in metres.

        Raises:
            MachineUnsafe: after restoring the starting setpoints, when going on would be unsafe.
        """
        controls = torch.as_tensor(controls, dtype=torch.float64)
        quad_kg = torch.as_tensor(quad_kg, dtype=torch.float64).reshape(-1)
        if controls.ndim != 2 or controls.shape[1] != len(self.control_names) or controls.shape[0] != len(quad_kg):
            raise ValueError(
                f"controls {tuple(controls.shape)} and quad_kg {tuple(quad_kg.shape)}: expected (n, "
                f"{len(self.control_names)}) and (n,)"
            )
        n = controls.shape[0]
        sigma = np.full((n, 2), np.nan)
        err = np.full((n, 2), np.nan)
        reasons: list[str | None] = []
        for i in range(n):
            try:
                s, e = self.measure_one(controls[i].tolist(), float(quad_kg[i]))
                sigma[i], err[i] = s, e
                reasons.append(None)
                self._failures = 0
            except DryRunChecked as checked:  # a dry run's measurement: every check passed, nothing written
                reasons.append(str(checked))
                self._failures = 0
            except MeasurementFailed as failure:
                reasons.append(str(failure))
                self._failures += 1
                if self._failures >= self.config.safety.max_consecutive_failures:
                    self._unsafe(f"{self._failures} measurements failed in a row; last: {failure}")
        return BeamSizes(sigma=torch.from_numpy(sigma), reasons=reasons, sigma_err=torch.from_numpy(err))

    def measure_one(self, controls: list[float], quad_kg: float) -> tuple[np.ndarray, np.ndarray]:
        """One beam-size measurement: set the magnets, check the beam, measure.

        Returns ``(sigma, sigma_err)``, each ``(2,)`` in metres. Raises :class:`MeasurementFailed` with the
        reason (:class:`DryRunChecked` in a dry run whose checks passed), or :class:`MachineUnsafe` (after
        restoring).
        """
        cfg = self.config
        targets = list(zip(cfg.magnets, [*controls, quad_kg]))
        # Conservatively dirty before writing: a failed write may still have changed something, and a
        # restore with nothing to undo only reads.
        self._dirty = self._dirty or not self.dry_run
        try:
            apply_setpoints(self.io, targets, cfg.timing)
        except MagnetNotSettled as failure:
            self._magnet_failures += 1
            if self._magnet_failures >= cfg.safety.max_magnet_failures:
                self._unsafe(f"magnets did not follow {self._magnet_failures} times in a row; last: {failure}")
            raise
        except PVDisconnected as lost:
            self._unsafe(f"magnet PV lost: {lost}")
        self._magnet_failures = 0
        if self.dry_run:
            self._dry_reads()
            setting = ", ".join(f"{m.name}={v:.6g}" for m, v in targets)
            raise DryRunChecked(f"dry-run: nothing written (would set {setting})")
        diagnostics.wait_for_beam(self.io, cfg.beam_state)
        return diagnostics.measure(self.io, cfg.selected_diagnostic)

    def _dry_reads(self) -> None:
        """In dry-run, read what a measurement would read: readbacks, beam state, diagnostic."""
        try:
            for m in self.config.magnets:
                self.io.get(m.readback_pv)
            diagnostics.beam_problem(self.io, self.config.beam_state)
            diagnostics.read_all(self.io, self.config.selected_diagnostic)
        except PVDisconnected as err:
            raise MeasurementFailed(f"dry-run: {err}") from None

    def _unsafe(self, reason: str) -> None:
        log.error("stopping: %s", reason)
        restored = self.restore()
        raise MachineUnsafe(reason, restored=restored)

    def readbacks(self) -> dict[str, float]:
        """Current readbacks by magnet name (machine units)."""
        return {m.name: self.io.get_float(m.readback_pv) for m in self.config.magnets}

    def at_start(self) -> bool:
        """True when every readback is within tolerance of its starting setpoint."""
        rb = self.readbacks()
        return all(within(rb[m.name], self.start_setpoints[m.name], m.atol, m.rtol) for m in self.config.magnets)
