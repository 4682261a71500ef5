"""Registered problems built on the simulators (entry points in the group ``multipoint.problems``).

Each factory validates its options (:class:`SimulatedEmittanceOptions`; ``emittance-lcls-nn-files``:
:class:`NNFilesOptions`), builds its source, and hands it to the emittance problem factory
(:func:`multipoint_emittance.problem.make_emittance_problem`) with the simulator's control bounds (the
paper's simulation bounds, wider than the live-machine ones in the beamline files) and the known optimum.

Options: ``relative_noise`` (default 0.1, the paper's: the simulated size error, which the model assumes),
``seed`` (of the simulated noise), plus every option of
:class:`~multipoint_emittance.problem.EmittanceOptions`. ``emittance-lcls-nn-files`` also takes
``directory`` (the LUME model's folder or ``model_config.yaml``; default: ``$MULTIPOINT_LCLS_NN_DIR``),
``fixed`` (model inputs held off their defaults, by PV name), ``map`` (a LUME map name or YAML path),
``ground_truth`` (compute or read the cached truth of :func:`.nn_truth.adaptive_truth_minimum`; where the map
names the network's own emittance outputs, also the second truth ``"network"`` of
:func:`.nn_truth.network_truth`, in ``capabilities.extra_truths``), ``scan_range_kg`` with
``allow_outside_value_range`` (the scan quad's range, beyond its ``value_range`` only on request) and
``trust_pickles``; see :class:`NNFilesOptions`.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace
from pathlib import Path

import torch
from pydantic import Field, StrictBool

from multipoint.contract.domain import control
from multipoint.contract.options import problem_factory
from multipoint.contract.problem import KnownOptimum

from ..adaptive_scan import AdaptiveScanConfig
from ..problem import EmittanceOptions, EmittanceProblem, make_emittance_problem
from ..virtual_emittance import VirtualScanConfig
from . import nn_truth
from .config import InjectorConfig
from .injector import CONTROL_NAMES
from .lume_model import file_names, files_hash, load_lume_map, outside_message, resolve_config
from .machines import LCLS
from .nn_files import lcls_nn_files_source
from .nn_source import NNInjectorSource
from .nn_truth import (
    ADAPTIVE_TRUTH_VERSION,
    adaptive_truth_matrices,
    adaptive_truth_minimum,
    cached_truth,
    network_truth,
    procedural_beam_matrices,
    stored_truth,
)
from .simulator import InjectorSimulator
from .surrogate import Surrogate


class SimulatedEmittanceOptions(EmittanceOptions):
    """Options of the simulated emittance problems: the simulated noise, and every emittance option."""

    relative_noise: float = Field(
        0.1,
        ge=0,
        le=1,
        description="relative rms error of each simulated beam size "
        "(0.1: 10%, the paper's); the model assumes the same",
    )
    seed: int = Field(0, description="seed of the simulated measurement noise")


def _one_sided_virtual() -> VirtualScanConfig:
    return VirtualScanConfig(require_waist=False)


def _one_sided_adaptive() -> AdaptiveScanConfig:
    return AdaptiveScanConfig(require_waist=False)


ONE_SIDED_EVIDENCE = (
    "a network with the published LCLS one's traits (the x waist beyond QE04's value_range at most controls; as "
    "first built, its own emittance smallest elsewhere), 10% noise, 80 measurements, 10 seeds: with the waist "
    "required in the scan the network's own emittance at the "
    "recommendation ended at 1.35 x its minimum (median; 1.18-1.76) and the procedure's truth was undefined at "
    "30-71 of the 71 estimates; with one-sided fits at 1.08 x (1.01-1.20), 4 seeds within 5% by the procedure's "
    "truth against 1; the paper's scan range, -6 ... 0 kG past the value_range (scan_range_kg, an opt-in), "
    "1.06 x and all 10 seeds within 5% by the procedure's truth (bench/results/lume-traits-*_table.md). Rebuilt "
    "with one optimum (the same sizes): one-sided fits within 5% of the network's own minimum from 47 measurements "
    "(median seed, 8 of 10; bench/results/lume-traits1-*_table.md)"
)


class NNFilesOptions(SimulatedEmittanceOptions):
    """Options of ``emittance-lcls-nn-files``: where the user's LUME model is, how it maps onto the beamline,
    the inputs held off their defaults, and whether to attach a ground truth.

    Unlike the bundled simulators, its scans accept a fit whose waist lies beyond the scanned range (a one-sided
    scan, ``require_waist=false`` in ``virtual`` and ``adaptive``), with the larger error such a fit has: inside
    the published network's QE04 ``value_range`` the x waist lies beyond the upper end at most controls, and
    leaving those scans out leaves the optimiser almost nowhere to go (the benchmark in
    :data:`ONE_SIDED_EVIDENCE`). ``-o virtual.require_waist=true -o adaptive.require_waist=true`` restores the
    stricter rule; a scan range past the ``value_range`` (``scan_range_kg``) is the other way to see the waist.
    """

    virtual: VirtualScanConfig = Field(
        default_factory=_one_sided_virtual,
        description="the virtual scan run on "
        "the posterior samples (here one-sided fits by default: require_waist=false)",
    )
    adaptive: AdaptiveScanConfig = Field(
        default_factory=_one_sided_adaptive,
        description="the machine-side adaptive scan of a full query (here one-sided fits by default)",
    )

    directory: Path | None = Field(
        None, description="the LUME model's folder or its model_config.yaml (None: $MULTIPOINT_LCLS_NN_DIR)"
    )
    fixed: dict[str, float] | None = Field(
        None,
        description="model inputs held off their default_value, by PV "
        "name, in the config's units (each inside its value_range)",
    )
    map: str | None = Field(
        None,
        description="the LUME map from the model's variables to the beamline: a bundled "
        "name or a YAML path (None: lcls-cu-injector)",
    )
    control_bounds: dict[str, tuple[float, float]] | None = Field(
        None,
        description="bounds of some controls by name, [lower, upper] in their units (None: the beamline's); "
        "each must lie inside its model input's value_range",
    )
    ground_truth: StrictBool = Field(
        False,
        description="attach the ground truth (true objective and optimum) of "
        "the adaptive-scan procedure, computed on first use and cached by the files' "
        "hash (minutes on first use); where the map names the network's emittance "
        "outputs, also the extra truth 'network' (its own emittance; seconds)",
    )
    scan_range_kg: tuple[float, float] | None = Field(
        None,
        description="the scan quad's range [lower, upper] in kG (None: the beamline's cut to the scan quad's "
        "value_range), e.g. the paper's [-6, 0]; beyond the value_range only with allow_outside_value_range",
    )
    allow_outside_value_range: StrictBool = Field(
        False,
        description="let scan_range_kg reach beyond the scan quad's value_range (the network extrapolates "
        "there); every input so used is named in a warning and in the problem's record",
    )
    trust_pickles: StrictBool = Field(
        False, description="let lume-torch unpickle the files itself (weights_only=False: runs the files' code)"
    )


# the simulator's own options: the rest are the emittance problem's
_SOURCE_OPTIONS = ("relative_noise",)


def _controls(cfg: InjectorConfig) -> list:
    b, c = cfg.sol1_bounds, cfg.corrector_bounds
    return [
        control("SOL1", b.lower, b.upper, "kG m"),
        control("CQ1", c.lower, c.upper, "kG"),
        control("SQ1", c.lower, c.upper, "kG"),
    ]


def _known(controls, value: float) -> KnownOptimum:
    return KnownOptimum(torch.tensor(list(controls), dtype=torch.float64), float(value))


def _sim_problem(machine: str, beamline: str, options: SimulatedEmittanceOptions) -> EmittanceProblem:
    sim = InjectorSimulator(machine, relative_noise=options.relative_noise, seed=options.seed)
    problem = make_emittance_problem(
        beamline,
        sim,
        controls=_controls(sim.config),
        optimum=_known(sim.optimum.controls, sim.optimum.value),
        **options.problem_arguments(exclude=_SOURCE_OPTIONS),
    )
    problem.name = f"emittance-{machine}-sim"
    return problem


@problem_factory(SimulatedEmittanceOptions)
def make_lcls_sim(options: SimulatedEmittanceOptions) -> EmittanceProblem:
    """``emittance-lcls-sim``: the LCLS-like sliced linear-optics injector, Q525 onto wire WS02."""
    return _sim_problem("lcls", "lcls-ws02", options)


class WireRangeOptions(SimulatedEmittanceOptions):
    """Options of ``emittance-lcls-sim-wire``: the simulated LCLS injector with the wire's measurable range set."""

    max_sigma_m: float = Field(
        2.8e-4,
        gt=0,
        description="the largest rms beam size the wire measures (m); larger "
        "sizes fail, as a wire scan whose beam overfills its range does. The default, 280 µm, "
        "makes about 25% of the joint domain (the paper's box times the Q525 scan) "
        "unmeasurable: chosen for that share, not a machine value",
    )
    min_sigma_m: float = Field(5e-6, gt=0, description="the smallest rms beam size the wire measures (m)")


@problem_factory(WireRangeOptions)
def make_lcls_sim_wire(options: WireRangeOptions) -> EmittanceProblem:
    """``emittance-lcls-sim-wire``: emittance-lcls-sim where the beam overfills the wire in ~25% of the domain.

    The same physics and the same box (SOL1 0.46-0.485 kG m, CQ1/SQ1 +-0.02 kG, the paper's); only the wire's
    measurable range is set (``max_sigma_m``), as the live run at LCLS had to respect where beam-size
    measurements were valid (Miskovich et al.: the live run shrank the CQ1/SQ1 bounds to +-0.015 kG for it).
    A size outside the range is a failed measurement, NaN with the reason, as on the machine.
    """
    sim = InjectorSimulator("lcls", relative_noise=options.relative_noise, seed=options.seed)
    diag = sim.config.diagnostic.model_validate(
        {**sim.config.diagnostic.model_dump(), "max_sigma_m": options.max_sigma_m, "min_sigma_m": options.min_sigma_m}
    )
    sim.config = sim.config.model_copy(update={"diagnostic": diag})  # only what the wire can measure changes
    problem = make_emittance_problem(
        "lcls-ws02",
        sim,
        controls=_controls(sim.config),
        optimum=_known(sim.optimum.controls, sim.optimum.value),
        **options.problem_arguments(exclude=_SOURCE_OPTIONS),
    )
    problem.name = "emittance-lcls-sim-wire"
    return problem


@problem_factory(SimulatedEmittanceOptions)
def make_facet2_sim(options: SimulatedEmittanceOptions) -> EmittanceProblem:
    """``emittance-facet2-sim``: the FACET-II-like injector, IN10 Q525 onto the OTR screen."""
    return _sim_problem("facet2", "facet-ii", options)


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


@problem_factory(SimulatedEmittanceOptions)
def make_lcls_nn(options: SimulatedEmittanceOptions) -> EmittanceProblem:
    """``emittance-lcls-nn``: the bundled NN surrogate of the LCLS-like simulator, at WS02."""
    src = SurrogateSource(options.relative_noise, options.seed)
    problem = make_emittance_problem(
        "lcls-ws02",
        src,
        controls=_controls(LCLS),
        optimum=src.optimum,
        **options.problem_arguments(exclude=_SOURCE_OPTIONS),
    )
    problem.name = "emittance-lcls-nn"
    return problem


@problem_factory(NNFilesOptions)
def make_lcls_nn_files(options: NNFilesOptions) -> EmittanceProblem:
    """``emittance-lcls-nn-files``: the user's LUME injector model (by default the published LCLS network,
    predictions at OTR2), read through lume-torch; see :class:`NNFilesOptions`. The control bounds are the
    beamline's, and each must lie inside its input's ``value_range``."""
    src = lcls_nn_files_source(
        options.directory,
        options.fixed,
        options.map,
        options.relative_noise,
        options.seed,
        trust_pickles=options.trust_pickles,
        scan_range_kg=options.scan_range_kg,
        allow_outside_value_range=options.allow_outside_value_range,
    )
    bl, wanted = src.injector.beamline, options.control_bounds or {}
    unknown = sorted(set(wanted) - set(src.control_names))
    if unknown:
        raise ValueError(
            f"option control_bounds: {unknown} are not controls of this model; expected some of "
            f"{list(src.control_names)}"
        )
    controls = [
        control(c.name, *wanted.get(c.name, (c.lower, c.upper)), c.unit)
        for c in bl.controls
        if c.name in src.control_names
    ]
    src.injector.check_control_bounds({v.name: (v.lower, v.upper) for v in controls})
    problem = LumeEmittanceProblem(bl, src, controls=controls, **options.problem_arguments(exclude=_SOURCE_OPTIONS))
    problem.name = "emittance-lcls-nn-files"
    if options.ground_truth:
        attach_truth(problem, options.directory, options.map, src.injector.fixed_values)
    return problem


class LumeEmittanceProblem(EmittanceProblem):
    """The emittance problem over a LUME model (:class:`.nn_files.LumeSource`); its record also says which
    inputs are used outside their ``value_range`` and which extra truths it has."""

    def describe(self) -> dict:
        """The emittance problem's description plus ``lume``: ``outside_value_range`` (one line per input used
        outside its ``value_range``; empty unless allowed) and ``extra_truths`` (name, definition, optimum)."""
        out = super().describe()
        out["lume"] = dict(
            outside_value_range=[outside_message(e) for e in self.source.injector.outside_value_range],
            extra_truths=[
                dict(
                    name=t.name,
                    definition=t.definition,
                    optimum_value=t.optimum.value,
                    optimum_controls=dict(zip(self.domain.control_names, t.optimum.controls.tolist())),
                )
                for t in self.capabilities.extra_truths
            ],
        )
        return out


def attach_truth(problem: EmittanceProblem, directory, map, fixed: dict) -> None:
    """Give ``problem`` (over a :class:`.nn_files.LumeSource`) the adaptive-scan ground truth, cached, and where
    the map names the network's emittance outputs (and the objective is the emittance) the extra truth
    ``"network"`` of :func:`.nn_truth.network_truth` (computed here: a grid and a refinement, seconds)."""
    src = problem.source
    src.true_beam_matrices = lambda controls: adaptive_truth_matrices(problem, controls)
    # declared before the minimum is searched: the search itself calls problem.true_objective
    problem.capabilities = replace(problem.capabilities, true_objective=True)
    config = resolve_config(directory)
    # the emittance outputs play no part in the procedure: a map naming them shares its cached truth
    spec = dict(
        files=files_hash(file_names(config)),
        map=load_lume_map(map).model_dump(exclude={"emittance"}),
        fixed=fixed,
        beamline=src.injector.beamline.model_dump(),
        domain=problem.domain.describe(),
        adaptive=problem.adaptive.model_dump(),
        diagnostic=src.diagnostic.model_dump(exclude={"relative_noise"}),
        objective=problem.virtual_objective.objective,
        version=ADAPTIVE_TRUTH_VERSION,
        grid=nn_truth.ADAPTIVE_GRID,
        max_relative_error=nn_truth.TRUTH_MAX_RELATIVE_ERROR,
    )
    key = hashlib.sha256(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()[:24]
    truth = cached_truth(key, lambda: adaptive_truth_minimum(problem))
    src.optimum = _known([truth["controls"][n] for n in problem.domain.control_names], truth["value"])
    problem.capabilities = replace(problem.capabilities, optimum=src.optimum)
    if src.injector.emittance_outputs is not None and problem.virtual_objective.objective == "emittance":
        network, _ = network_truth(problem)
        problem.capabilities = replace(problem.capabilities, extra_truths=(*problem.capabilities.extra_truths, network))
