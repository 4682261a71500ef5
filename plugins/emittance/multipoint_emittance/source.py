"""Where beam sizes come from: the contract shared by simulators and machine adapters.

An emittance problem (``multipoint_emittance.problem``) binds a beamline configuration, the control
variables and one :class:`BeamSizeSource`: an injector simulator, the NN surrogate, or a live machine over
EPICS. All three answer the same question: "set the controls and the scan quad to these values, what are
the rms beam sizes at the screen?"
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor


@dataclass
class BeamSizes:
    """Beam sizes measured at ``n`` settings.

    Attributes:
        sigma: ``(n, 2)`` rms sizes (sigma_x, sigma_y) at the screen in metres; NaN where a measurement failed.
        reasons: ``n`` entries: ``None`` for a good measurement, else why it failed.
        sigma_err: ``(n, 2)`` one-standard-deviation errors of ``sigma`` in metres, or ``None`` if unknown.
    """

    sigma: Tensor
    reasons: list[str | None] = field(default_factory=list)
    sigma_err: Tensor | None = None


@runtime_checkable
class BeamSizeSource(Protocol):
    """A simulator or machine that measures beam sizes.

    ``control_names`` are the names of the control columns, in order (e.g. ``("SOL1", "CQ1", "SQ1")``),
    in machine units (SOL1 in kG m, CQ1 and SQ1 in kG). ``quad_kg`` is the scan-quad setting in kG.

    A source may also have ``thin_quad_controls``, a tuple of control names: controls that act on the beam as
    thin quadrupole kicks in linear optics upstream of the scan quad. The beam matrix at the screen is then
    ``M Sigma_0 M^T`` with ``M`` linear in their strengths, so sigma^2 is a quadratic polynomial in them, and the
    problem declares them as its ``quadratic_controls`` (observable ``"sigma2"``). Only where that is exact: a
    simulator in linear optics, not a network or a machine.
    """

    control_names: tuple[str, ...]

    def beam_sizes(self, controls: Tensor, quad_kg: Tensor) -> BeamSizes:
        """Measure at controls ``(n, dc)`` and scan-quad settings ``(n,)``; never raise for a failed shot."""
        ...


@runtime_checkable
class SimulatedSource(BeamSizeSource, Protocol):
    """A source that simulates its measurement error, and says so by having these members.

    ``relative_noise`` is the relative rms error of one simulated size (what the problem's model assumes),
    ``seed`` the seed of its noise; ``beam_sizes`` draws the noise from ``generator`` when given one (the run's
    measurement context: a resumed run then replays it), else from the source's own generator seeded with
    ``seed``. A machine is not one: its errors are the machine's.
    """

    relative_noise: float
    seed: int

    def beam_sizes(self, controls: Tensor, quad_kg: Tensor, generator: torch.Generator | None = None) -> BeamSizes: ...


@runtime_checkable
class GroundTruthSource(Protocol):
    """A source that knows the truth: the beam matrix at the scan-quad entrance, and the known optimum.

    ``true_beam_matrices(controls (C, dc)) -> (C, 2, 3)``: ``(s11, s12, s22)`` per plane (x, y) in m^2, m rad,
    rad^2. ``optimum``: the minimiser of the emittance objective, with ``controls (dc,)`` and ``value`` (m
    rad), or ``None`` if not known.
    """

    optimum: object

    def true_beam_matrices(self, controls: Tensor) -> Tensor: ...
