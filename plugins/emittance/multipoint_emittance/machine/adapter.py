"""The machine adapter: a :class:`~multipoint_emittance.source.BeamSizeSource` over EPICS (pyepics).

Usage::

    cfg = load_machine_config("lcls")
    with MachineAdapter(cfg, event_log="run/events.jsonl") as machine:
        sizes = machine.beam_sizes(controls, quad_kg)   # (n, 3) in kG m / kG, (n,) in kG

Entering saves the starting setpoints; leaving restores them, also on an exception or Ctrl-C. Each
measurement checks the targets against bounds and drive limits, writes and verifies the magnets, checks the
beam, and measures on the configured diagnostic. A failed measurement gives NaN and its reason; when going
on is unsafe (a magnet PV lost, magnets repeatedly not following, too many failures in a row) the adapter
restores the magnets and raises :class:`MachineUnsafe`.
"""

from __future__ import annotations

import logging
import signal
import threading
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..source import BeamSizes
from . import diagnostics
from .config import MachineConfig, MagnetConfig
from .epics_io import EpicsIO
from .errors import MachineUnsafe, MagnetNotSettled, MeasurementFailed, PVDisconnected
from .events import EventSink, JsonlEventLog, make_sink
from .magnets import apply_setpoints, within

log = logging.getLogger(__name__)


class MachineAdapter:
    """Beam sizes from a real (or simulated) injector over Channel Access.

    Args:
        config: the machine configuration.
        diagnostic: name of the diagnostic to use (default ``config.diagnostic``).
        dry_run: read everything, write nothing; every measurement returns NaN with reason ``"dry-run: ..."``.
        event_log: receives every get/put event: a callable taking a dict, a JSON-lines file path, or ``None``.

    Attributes:
        control_names: the control columns of ``beam_sizes`` (e.g. ``("SOL1", "CQ1", "SQ1")``).
        start_setpoints: setpoints saved on entry, by magnet name (machine units).
    """

    def __init__(self, config: MachineConfig, diagnostic: str | None = None, dry_run: bool = False,
                 event_log: EventSink | str | Path | None = None):
        if diagnostic is not None and diagnostic != config.diagnostic:
            config = config.with_diagnostic(diagnostic)
        self.config = config
        self.control_names: tuple[str, ...] = config.control_names
        self.dry_run = dry_run
        self._sink = make_sink(event_log)
        self._io: EpicsIO | None = None
        self.start_setpoints: dict[str, float] = {}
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
        """Connect every PV and save the starting setpoints.

        Raises:
            MachineUnsafe: a magnet PV (setpoint, readback or drive limit) did not connect; nothing written.
        """
        t = self.config.timing
        self._io = EpicsIO(self._sink, self.dry_run, t.connection_timeout_s, t.put_timeout_s)
        magnet_pvs = []
        for m in self.config.magnets:
            magnet_pvs += [m.setpoint_pv, m.readback_pv, *(m.drive_limit_pvs if m.read_drive_limits else ())]
        missing = self._io.connect(magnet_pvs)
        if missing:
            self._io = None
            raise MachineUnsafe(f"magnet PVs did not connect: {missing}; nothing written", restored=True)
        other = self._beam_pvs() + self.config.selected_diagnostic.read_pvs()
        missing_other = self._io.connect(other)
        if missing_other:
            # Not unsafe: measurements will fail with the reason until these come back.
            log.warning("diagnostic or beam-state PVs did not connect: %s", missing_other)
        try:
            self.start_setpoints = {m.name: self._io.get_float(m.setpoint_pv) for m in self.config.magnets}
        except PVDisconnected as err:
            self._io = None
            raise MachineUnsafe(f"cannot read the starting setpoints: {err}; nothing written", restored=True) from None
        self._dirty = False
        self._magnet_failures = self._failures = 0
        return self

    def _beam_pvs(self) -> list[str]:
        b = self.config.beam_state
        return [b.rate_pv] + ([b.permit_pv] if b.permit_pv else [])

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
            raise MachineUnsafe("the starting setpoints could not be restored and verified", restored=False)

    def restore(self) -> bool:
        """Write the starting setpoints (BCTRL, never BACT) back and wait for the readbacks.

        Ctrl-C (and SIGTERM, SIGHUP) is held off until the restore is done. Returns ``True`` if every magnet was
        verified back within tolerance; failures are logged, not raised.
        """
        if not self._dirty or self.dry_run:
            return True
        targets = [(m, self.start_setpoints[m.name]) for m in self.config.magnets]
        with _defer_stop_signals():
            ok = True
            try:
                # The start may lie outside the scan bounds; the drive limits are still checked.
                apply_setpoints(self.io, targets, self.config.timing, use_bounds=False, settle=False)
            except (MeasurementFailed, PVDisconnected) as err:
                log.error("restore failed: %s; trying magnet by magnet", err)
                ok = self._restore_each(targets)
            if ok:
                self._dirty = False
            return ok

    def _restore_each(self, targets: list[tuple[MagnetConfig, float]]) -> bool:
        ok = True
        for magnet, value in targets:
            try:
                apply_setpoints(self.io, [(magnet, value)], self.config.timing, use_bounds=False, settle=False)
            except (MeasurementFailed, PVDisconnected) as err:
                log.error("could not restore %s to %g: %s", magnet.name, value, err)
                ok = False
        return ok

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
            except MeasurementFailed as failure:
                reasons.append(str(failure))
                self._failures += 1
                if self._failures >= self.config.safety.max_consecutive_failures:
                    self._unsafe(f"{self._failures} measurements failed in a row; last: {failure}")
        return BeamSizes(sigma=torch.from_numpy(sigma), reasons=reasons, sigma_err=torch.from_numpy(err))

    def measure_one(self, controls: list[float], quad_kg: float) -> tuple[np.ndarray, np.ndarray]:
        """One beam-size measurement: set the magnets, check the beam, measure.

        Returns ``(sigma, sigma_err)``, each ``(2,)`` in metres. Raises :class:`MeasurementFailed` with the
        reason, or :class:`MachineUnsafe` (after restoring).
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
            raise MeasurementFailed(f"dry-run: nothing written (would set {setting})")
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


# the signals that ask a run to stop: Ctrl-C, ``kill``, a closed terminal
STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))


class _defer_stop_signals:
    """Hold off :data:`STOP_SIGNALS` inside the block; the first one held is delivered again at the end, to
    whatever handler was installed before (Ctrl-C: KeyboardInterrupt). Main thread only."""

    def __enter__(self) -> None:
        self._pending: list[int] = []
        self._old: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._hold) for s in STOP_SIGNALS}

    def _hold(self, signum, frame) -> None:
        self._pending.append(signum)

    def __exit__(self, *exc) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)
        if self._pending and exc[0] is None:
            signal.raise_signal(self._pending[0])
