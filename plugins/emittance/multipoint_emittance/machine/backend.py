"""Beam physics behind the simulated IOC: any :class:`~multipoint_emittance.source.BeamSizeSource`.

The IOC asks its backend for the noise-free rms sizes (m) at the magnets' *readbacks* (the beam follows
the field, not the setpoint) and adds the diagnostic's own noise. :func:`make_backend` picks the injector
simulator of :mod:`multipoint_emittance.simulator` when it offers one for the machine, else a closed-form
:class:`~multipoint_emittance.analytic.AnalyticBeam` laid out from the machine configuration.
"""

from __future__ import annotations

import importlib
import logging
from typing import Any

import torch

from ..analytic import AnalyticBeam
from ..optics import ScanOptics
from ..source import BeamSizeSource
from .config import MachineConfig

log = logging.getLogger(__name__)

# Twiss at the Q5 entrance of the analytic beam, chosen so both waists lie inside LCLS-like negative
# scans (x near -3 kG, y near -4 kG for a 2.1 m drift at 135 MeV).
_ANALYTIC_TWISS = {"beta0": (5.0, 8.0), "alpha0": (5.7, -3.3)}
_NORMALISED_EMITTANCE = (0.55e-6, 0.5e-6)  # m rad at the optimum


def scan_optics(config: MachineConfig, diagnostic: str) -> ScanOptics:
    """Q5 entrance to ``diagnostic`` (a drift) for ``config``, in the physics plugin's terms."""
    d = config.diagnostics[diagnostic].drift_m
    drift = ((1.0, d), (0.0, 1.0))
    return ScanOptics(
        energy_ev=config.energy_mev * 1e6,
        quad_length=config.scan_quad.length_m,
        downstream={"x": drift, "y": drift},
        quad_bounds_kg=config.scan_quad.bounds,
    )


def analytic_backend(config: MachineConfig, diagnostic: str) -> AnalyticBeam:
    """A closed-form beam whose emittance is smallest at 60% of each control's bound range.

    Widths are half of each range, so the emittance changes by tens of percent across the box.
    """
    optics = scan_optics(config, diagnostic)
    lo = torch.tensor([m.bounds[0] for m in config.controls], dtype=torch.float64)
    hi = torch.tensor([m.bounds[1] for m in config.controls], dtype=torch.float64)
    dc = len(config.controls)
    eps0 = tuple(e / optics.beta_gamma for e in _NORMALISED_EMITTANCE)
    growth = [[1.0 / (1 + i) for i in range(dc)], [1.0 / (1 + (dc - 1 - i)) for i in range(dc)]]
    slopes = [[0.2 if i == 0 else 0.0 for i in range(dc)], [0.2 if i == 0 else 0.0 for i in range(dc)]]
    return AnalyticBeam(
        optics,
        control_names=config.control_names,
        centre=(lo + 0.6 * (hi - lo)).tolist(),
        width=(0.5 * (hi - lo)).tolist(),
        eps0=eps0,
        growth=growth,
        beta_slope=slopes,
        alpha_slope=slopes,
        **_ANALYTIC_TWISS,
    )


def _simulator_backend(config: MachineConfig, diagnostic: str) -> BeamSizeSource | None:
    """The physics simulator's injector for this machine, noise-free, with the diagnostic's drift.

    ``None`` when :mod:`multipoint_emittance.simulator` is missing or has no preset of this machine's name.
    """
    try:
        sim: Any = importlib.import_module("multipoint_emittance.simulator")
    except ImportError:
        return None
    presets, simulator = getattr(sim, "PRESETS", {}), getattr(sim, "InjectorSimulator", None)
    if simulator is None or config.name not in presets:
        return None
    preset = presets[config.name]
    drift = config.diagnostics[diagnostic].drift_m
    if preset.screen_drift_m != drift:  # e.g. LCLS OTR2 sits 2.26 m after Q5, the preset's wire 2.11 m
        preset = preset.model_copy(update={"screen_drift_m": drift})
    backend = simulator(preset, relative_noise=0.0)
    if tuple(backend.control_names) != config.control_names:
        log.warning(
            "simulator controls %s differ from %s; using the analytic beam", backend.control_names, config.control_names
        )
        return None
    return backend


def make_backend(config: MachineConfig, diagnostic: str, kind: str = "auto") -> BeamSizeSource:
    """The beam-size backend of the IOC for one diagnostic.

    Args:
        kind: ``"analytic"``, ``"simulator"`` (error if unavailable) or ``"auto"`` (simulator if available).
    """
    if kind not in ("auto", "analytic", "simulator"):
        raise ValueError(f"backend={kind!r}: expected 'auto', 'analytic' or 'simulator'")
    if kind != "analytic":
        backend = _simulator_backend(config, diagnostic)
        if backend is not None:
            return backend
        if kind == "simulator":
            raise ValueError(f"backend='simulator': multipoint_emittance.simulator has no injector for {config.name}")
    return analytic_backend(config, diagnostic)


def true_sizes(backend: BeamSizeSource, controls: list[float], quad_kg: float) -> tuple[float, float]:
    """Noise-free (or the backend's own) rms sizes (m) at one setting; NaN if the backend failed."""
    if hasattr(backend, "true_sizes"):
        s = backend.true_sizes(torch.tensor([controls], dtype=torch.float64), torch.tensor([quad_kg]))
        return float(s[0, 0]), float(s[0, 1])
    out = backend.beam_sizes(torch.tensor([controls], dtype=torch.float64), torch.tensor([quad_kg]))
    return float(out.sigma[0, 0]), float(out.sigma[0, 1])
