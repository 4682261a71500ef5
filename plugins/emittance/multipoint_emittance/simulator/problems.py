"""Registered problems built on the simulators (entry points in the group ``multipoint.problems``).

Each factory takes keyword options, builds its source, and hands it to the emittance problem factory
(:func:`multipoint_emittance.problem.make_emittance_problem`) with the simulator's control bounds (the
paper's simulation bounds, wider than the live-machine ones in the beamline files) and the known optimum.

Options: ``relative_noise`` (default 0.1, the paper's), ``seed`` (noise), plus any keyword of
:class:`~multipoint_emittance.problem.EmittanceProblem`. ``emittance-lcls-nn-files`` also takes
``directory`` (default: ``$MULTIPOINT_LCLS_NN_DIR``) and ``reference`` (fixed NN inputs by name).
"""

from __future__ import annotations

import torch

from multipoint.domain import control
from multipoint.problem import KnownOptimum

from ..problem import EmittanceProblem, make_emittance_problem
from .config import InjectorConfig
from .nn_files import lcls_nn_files_source
from .nn_source import NNInjectorSource
from .nn_truth import procedural_beam_matrices, stored_truth
from .simulator import InjectorSimulator
from .surrogate import Surrogate
from .machines import LCLS
from .injector import CONTROL_NAMES


def _controls(cfg: InjectorConfig) -> list:
    b, c = cfg.sol1_bounds, cfg.corrector_bounds
    return [control("SOL1", b.lower, b.upper, "kG m"), control("CQ1", c.lower, c.upper, "kG"),
            control("SQ1", c.lower, c.upper, "kG")]


def _known(controls, value: float) -> KnownOptimum:
    return KnownOptimum(torch.tensor(list(controls), dtype=torch.float64), float(value))


def _sim_problem(machine: str, beamline: str, relative_noise: float, seed: int, **options) -> EmittanceProblem:
    sim = InjectorSimulator(machine, relative_noise=relative_noise, seed=seed)
    options.setdefault("optimum", _known(sim.optimum.controls, sim.optimum.value))
    problem = make_emittance_problem(beamline, sim, controls=_controls(sim.config), **options)
    problem.name = f"emittance-{machine}-sim"
    return problem


def make_lcls_sim(relative_noise: float = 0.1, seed: int = 0, **options) -> EmittanceProblem:
    """``emittance-lcls-sim``: the LCLS-like sliced linear-optics injector, Q525 onto wire WS02."""
    return _sim_problem("lcls", "lcls-ws02", relative_noise, seed, **options)


def make_facet2_sim(relative_noise: float = 0.1, seed: int = 0, **options) -> EmittanceProblem:
    """``emittance-facet2-sim``: the FACET-II-like injector, IN10 Q525 onto the OTR screen."""
    return _sim_problem("facet2", "facet-ii", relative_noise, seed, **options)


class SurrogateSource(NNInjectorSource):
    """The bundled surrogate as a source whose ground truth is the procedure of :mod:`.nn_truth`."""

    def __init__(self, relative_noise: float = 0.1, seed: int = 0):
        diag = LCLS.diagnostic.model_validate({**LCLS.diagnostic.model_dump(), "relative_noise": relative_noise})
        super().__init__(Surrogate().sizes, diag, seed)
        truth = stored_truth()
        self.optimum = _known([truth["controls"][n] for n in CONTROL_NAMES], truth["value"])

    def true_beam_matrices(self, controls: torch.Tensor) -> torch.Tensor:
        """Beam matrices ``(C, 2, 3)`` from the fixed dense scan and fit (NaN where the procedure fails)."""
        return procedural_beam_matrices(self.true_sizes, torch.as_tensor(controls, dtype=torch.float64))


def make_lcls_nn(relative_noise: float = 0.1, seed: int = 0, **options) -> EmittanceProblem:
    """``emittance-lcls-nn``: the bundled NN surrogate of the LCLS-like simulator, at WS02."""
    src = SurrogateSource(relative_noise, seed)
    options.setdefault("optimum", src.optimum)
    problem = make_emittance_problem("lcls-ws02", src, controls=_controls(LCLS), **options)
    problem.name = "emittance-lcls-nn"
    return problem


def make_lcls_nn_files(directory=None, reference=None, relative_noise: float = 0.1, seed: int = 0,
                       **options) -> EmittanceProblem:
    """``emittance-lcls-nn-files``: the user's LCLS injector NN files (predictions at OTR2), no known optimum."""
    src = lcls_nn_files_source(directory, reference, relative_noise, seed)
    problem = make_emittance_problem("lcls-otr2", src, controls=_controls(LCLS), **options)
    problem.name = "emittance-lcls-nn-files"
    return problem
