"""The simulated injectors as beam-size sources: physics, diagnostic noise and range, the known optimum."""

from __future__ import annotations

import torch
from torch import Tensor

from ..source import BeamSizes
from .config import InjectorConfig
from .diagnostic import observe
from .injector import CONTROL_NAMES, InjectorOptics, as_controls
from .machines import PRESETS
from .optimum import InjectorOptimum, stored_optimum


class InjectorSimulator:
    """A :class:`~multipoint_emittance.source.BeamSizeSource` backed by the linear-optics injector.

    Args:
        machine: a preset name (``"lcls"``, ``"facet2"``) or a full :class:`InjectorConfig`.
        relative_noise: overrides the diagnostic's relative beam-size noise (0.1 = 10 %).
        seed: seeds the simulator's own noise generator (used when ``beam_sizes`` gets none); in a run the
            noise comes from each measurement's context, derived from this seed.

    ``optimum`` is the stored optimum of a preset (``None`` for a custom configuration; call
    :func:`.optimum.search_optimum` on ``self.optics``).
    """

    control_names = CONTROL_NAMES
    # CQ1 and SQ1 are one thin normal + skew kick at the solenoid entrance, in linear optics (see .injector):
    # sigma^2 at the screen is exactly quadratic in them, jointly
    thin_quad_controls = ("CQ1", "SQ1")

    def __init__(self, machine: str | InjectorConfig = "lcls", relative_noise: float | None = None, seed: int = 0):
        if isinstance(machine, str):
            if machine not in PRESETS:
                raise ValueError(f"machine={machine!r}: expected one of {sorted(PRESETS)} or an InjectorConfig")
            config, self.optimum = PRESETS[machine], stored_optimum(machine)
        elif isinstance(machine, InjectorConfig):
            config, self.optimum = machine, None
        else:
            raise TypeError(f"machine: got {type(machine).__name__}, expected a preset name or InjectorConfig")
        if relative_noise is not None:
            diag = config.diagnostic.model_validate(
                {**config.diagnostic.model_dump(), "relative_noise": relative_noise}
            )
            config = config.model_copy(update={"diagnostic": diag})
        self.config = config
        self.optics = InjectorOptics(config)
        self.seed = int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)

    @property
    def relative_noise(self) -> float:
        """Relative rms error of one simulated beam size (the problem's noise model uses it)."""
        return self.config.diagnostic.relative_noise

    @property
    def lower_bound(self) -> float:
        """Exact lower bound of the objective (m rad); see :attr:`InjectorOptics.lower_bound`."""
        return self.optics.lower_bound

    def beam_sizes(self, controls: Tensor, quad_kg: Tensor, generator: torch.Generator | None = None) -> BeamSizes:
        """Measure at controls ``(n, 3)`` and scan-quad settings ``(n,)`` kG; NaN rows for failed shots."""
        controls = as_controls(controls)
        true = self.optics.sizes(controls, quad_kg)
        return observe(true, self.config.diagnostic, generator if generator is not None else self.generator)

    def true_sizes(self, controls: Tensor, quad_kg: Tensor) -> Tensor:
        """Noise-free rms sizes ``(n, 2)`` (m), not limited by the diagnostic's range."""
        return self.optics.sizes(controls, quad_kg)

    def true_emittance(self, controls: Tensor) -> Tensor:
        """Normalised emittances ``(C, 2)`` (m rad) from the projected moments at the scan-quad entrance."""
        return self.optics.true_emittance(controls)

    def true_objective(self, controls: Tensor) -> Tensor:
        """``sqrt(eps_nx eps_ny)`` ``(C,)`` (m rad)."""
        return self.optics.true_objective(controls)

    def true_beam_matrices(self, controls: Tensor) -> Tensor:
        """Projected beam-matrix elements ``(C, 2, 3)`` = (s11, s12, s22) per plane at the quad entrance."""
        sig = self.optics.moments(controls)
        planes = [sig[:, i : i + 2, i : i + 2] for i in (0, 2)]
        return torch.stack([torch.stack([b[:, 0, 0], b[:, 0, 1], b[:, 1, 1]], -1) for b in planes], -2)


__all__ = ["InjectorSimulator", "InjectorOptimum"]
