"""Beam-state checks and the two beam-size diagnostics (wire scanner, OTR screen) over EPICS.

Each ``measure_*`` returns ``(sigma, sigma_err)``: two arrays of shape ``(2,)`` with the rms sizes
(x, y) at the diagnostic and their one-standard-deviation errors, in metres. A failure raises
:class:`MeasurementFailed` with the reason; retries for bad beam are bounded by the configuration.
"""

from __future__ import annotations

import time

import numpy as np

from . import otr
from .config import SIZE_UNITS, BeamStateConfig, OtrConfig, WireConfig
from .epics_io import EpicsIO, Subscription
from .errors import BadBeam, MeasurementFailed, PVDisconnected

Sizes = tuple[np.ndarray, np.ndarray]


def beam_problem(io: EpicsIO, cfg: BeamStateConfig) -> str | None:
    """Why there is no usable beam right now (a state outside the accepted ones), or ``None``.

    The rate and permit are enum records: they are read by their state strings (an index read as a number
    means nothing without the record's state order).
    """
    for name, check in (("rate", cfg.rate), ("permit", cfg.permit)):
        if check is None:
            continue
        state = io.get(check.pv, as_string=True)
        if state not in check.accepted:
            return f"no beam: {check.pv}={state!r} ({name}), expected one of {list(check.accepted)}"
    return None


def wait_for_beam(io: EpicsIO, cfg: BeamStateConfig) -> None:
    """Return once beam is on; poll up to ``cfg.wait_s``.

    Raises:
        MeasurementFailed: still no beam, or the beam-state PVs did not answer.
    """
    deadline = time.monotonic() + cfg.wait_s
    while True:
        try:
            problem = beam_problem(io, cfg)
        except PVDisconnected as err:
            raise MeasurementFailed(f"beam state unknown: {err}") from None
        if problem is None:
            return
        if time.monotonic() >= deadline:
            raise MeasurementFailed(f"{problem} (waited {cfg.wait_s:g} s)")
        time.sleep(cfg.poll_s)


def _wire_once(io: EpicsIO, cfg: WireConfig) -> Sizes:
    # Subscribed before the request: a scan over within a poll interval still shows every state it went through.
    with io.subscribe(cfg.scan_pv) as updates:
        io.put(cfg.scan_pv, cfg.request_value)
        _wait_for_state(
            io,
            cfg,
            updates,
            cfg.running_value,
            cfg.start_timeout_s,
            f"wire scan did not start: {cfg.scan_pv} never read {cfg.running_value:g} (running) "
            f"within {cfg.start_timeout_s:g} s of the request",
            abort=False,
        )
        _wait_for_state(
            io,
            cfg,
            updates,
            cfg.idle_value,
            cfg.scan_timeout_s,
            f"wire scan did not finish within {cfg.scan_timeout_s:g} s",
            abort=True,
        )
    if cfg.after_scan_s > 0:
        time.sleep(cfg.after_scan_s)
    sigma = np.array([io.get_float(cfg.x_rms_pv), io.get_float(cfg.y_rms_pv)]) * SIZE_UNITS[cfg.size_unit]
    if not (np.all(np.isfinite(sigma)) and np.all(sigma >= cfg.min_size_m) and np.all(sigma <= cfg.max_size_m)):
        raise BadBeam(f"bad beam: wire sizes {sigma.tolist()} m outside [{cfg.min_size_m:g}, {cfg.max_size_m:g}] m")
    return sigma, cfg.relative_error * sigma


def _wait_for_state(
    io: EpicsIO, cfg: WireConfig, updates: Subscription, target: float, timeout_s: float, failure: str, abort: bool
) -> None:
    """Wait until ``cfg.scan_pv`` shows ``target``: in its next monitor updates, or in a direct read whenever
    the monitor has been quiet for ``cfg.poll_s``. After ``timeout_s``, the updates still queued and one last
    read decide; then abort (if asked and configured) and fail naming the value read."""
    deadline = time.monotonic() + timeout_s
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            break
        value = updates.next(min(cfg.poll_s, remaining))
        if value is None:  # nothing new for a poll interval: ask the server (a backstop, logged like any read)
            value = io.get_float(cfg.scan_pv)
        if float(value) == target:
            return
    while (value := updates.next(0)) is not None:
        if float(value) == target:
            return
    value = io.get_float(cfg.scan_pv)
    if value == target:
        return
    if abort and cfg.abort_pv is not None:
        io.put(cfg.abort_pv, cfg.abort_value)
        failure += f" (aborted: {cfg.abort_pv}={cfg.abort_value:g})"
    raise MeasurementFailed(f"{failure}; {cfg.scan_pv} reads {value:g}")


def measure_wire(io: EpicsIO, cfg: WireConfig) -> Sizes:
    """Request a wire scan, wait for it (with timeouts), read the rms sizes; retry bad scans ``cfg.retries`` times."""
    return _with_retries(lambda: _wire_once(io, cfg), cfg.retries)


def _next_frame(io: EpicsIO, cfg: OtrConfig, after: float) -> float:
    """Wait until the frame counter moves past ``after``; return the new count."""
    deadline = time.monotonic() + cfg.frame_timeout_s
    while True:
        count = io.get_float(cfg.counter_pv)
        if count != after:
            return count
        if time.monotonic() >= deadline:
            raise MeasurementFailed(f"no new frame on {cfg.counter_pv} within {cfg.frame_timeout_s:g} s")
        time.sleep(cfg.poll_s)


def _otr_once(io: EpicsIO, cfg: OtrConfig) -> Sizes:
    width, height = int(io.get_float(cfg.width_pv)), int(io.get_float(cfg.height_pv))
    resolution_m = io.get_float(cfg.resolution_pv) * 1e-6
    background = None
    if cfg.background_pv is not None:
        background = otr.image_from_array(io.get(cfg.background_pv, as_array=True), width, height, cfg.order)
    images = []
    count = io.get_float(cfg.counter_pv)
    for _ in range(cfg.n_images):
        # Wait for a fresh frame each time, so that N images are N different shots.
        count = _next_frame(io, cfg, count)
        images.append(otr.image_from_array(io.get(cfg.image_pv, as_array=True), width, height, cfg.order))
    image = otr.average_of_good_frames(
        images, background, cfg.border_px, cfg.min_snr, cfg.min_sigma_px, cfg.max_sigma_fraction
    )
    fx, fy = otr.beam_size_px(image, cfg.min_snr, cfg.min_sigma_px, cfg.max_sigma_fraction)
    sigma = np.array([fx.sigma, fy.sigma]) * resolution_m
    err = np.array([fx.sigma_err, fy.sigma_err]) * resolution_m
    return sigma, err


def measure_otr(io: EpicsIO, cfg: OtrConfig) -> Sizes:
    """Average ``cfg.n_images`` background-subtracted frames and fit both projections; retry bad beam."""
    return _with_retries(lambda: _otr_once(io, cfg), cfg.retries)


def _with_retries(attempt, retries: int) -> Sizes:
    reasons = []
    for _ in range(retries + 1):
        try:
            return attempt()
        except BadBeam as err:
            reasons.append(str(err))
        except PVDisconnected as err:
            raise MeasurementFailed(f"diagnostic PV lost: {err}") from None
    raise MeasurementFailed(f"{reasons[-1]} (after {len(reasons)} attempts)")


def read_all(io: EpicsIO, cfg: WireConfig | OtrConfig) -> None:
    """Read every PV of the diagnostic once (dry-run: exercise the reads without triggering anything)."""
    for pv in cfg.read_pvs():
        io.get(pv, as_array=isinstance(cfg, OtrConfig) and pv in (cfg.image_pv, cfg.background_pv))


def measure(io: EpicsIO, cfg: WireConfig | OtrConfig) -> Sizes:
    """Measure with whichever diagnostic ``cfg`` describes."""
    if isinstance(cfg, WireConfig):
        return measure_wire(io, cfg)
    return measure_otr(io, cfg)
