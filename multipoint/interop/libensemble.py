"""Multipoint-BAX under libEnsemble: the gest-api generator driven by libEnsemble, measurements in its workers.

libEnsemble 1.6 (PyPI ``libensemble`` 1.6.1) takes a gest-api generator object as ``GenSpecs(generator=...)``
(``libensemble/specs.py``: ``GenSpecs.generator``, ``GenSpecs.vocs``, whose validator derives ``persis_in`` and
``out`` from the VOCS and adds ``"_id"`` to both when the generator's ``returns_id`` is true). A generator that
is not one of libEnsemble's own classes runs in ``StandardGenRunner`` (``libensemble/utils/runners.py``): as a
persistent generator it calls ``suggest(initial_batch_size)`` once, then, each time results come back,
``ingest(results)`` (the rows of the history array, fields ``persis_in``, as dicts of numpy scalars:
``np_to_list_dicts`` in ``libensemble/utils/misc.py``) and ``suggest(batch_size)``; ``finalize()`` at the end.
With ``LibeSpecs(gen_on_manager=True)`` that runs in the manager's process on the caller's object
(``libensemble/libE.py`` puts the caller's generator back into ``gen_specs``), so the caller reads
:meth:`~multipoint.interop.generator.MultipointGenerator.estimate` after the run. Each evaluation is a
``sim_f(H, persis_info, sim_specs, libE_info)`` call in a worker process (``libensemble/worker.py``), which
libEnsemble records in the history array's ``sim_worker``.

Multipoint-BAX chooses each model-based joint point from every measurement before it, so after the initial
design the generator suggests one at a time (``batch_size=1``) and the measurements do not overlap (libEnsemble's
allocation gives each to the first idle worker). The initial design's points depend on the seed and their index
alone: :func:`ensemble_specs` asks for all that are left at once (``initial_batch_size``), and libEnsemble
measures them in parallel in its workers, then gives them back together, in ``sim_id`` (= ``_id``) order.

:func:`measure_sim` is the simulator: it measures a bundled problem (built in the worker from its registry name
and options) at the suggested point with the measurement context of the run loop
(``MeasurementContext.for_measurement(seed, _id)``), so libEnsemble measures what ``multipoint run`` would. A
failed measurement comes back as NaN observables with ``xopt_error`` true and its reason in ``xopt_error_str``
(the failure fields :class:`~multipoint.interop.generator.MultipointGenerator` reads), which
:func:`ensemble_specs` adds to the fields the generator is sent.

Everything here was read from the installed libEnsemble 1.6.1 source (the files named above and
``libensemble/alloc_funcs/start_only_persistent.py``, whose ``only_persistent_gens`` gives results back to the
generator once every point it suggested is measured); MPI comms were not tried (unverified).
"""

from __future__ import annotations

import json
import math
import os

import numpy as np
import torch

try:
    from libensemble.alloc_funcs.start_only_persistent import only_persistent_gens
    from libensemble.specs import AllocSpecs, ExitCriteria, GenSpecs, LibeSpecs, SimSpecs
except ImportError as exc:  # pragma: no cover - only without the extra
    raise ImportError(
        "multipoint.interop.libensemble needs libEnsemble: pip install -e '.[libensemble]' (libensemble==1.6.1)"
    ) from exc

from multipoint.common.seeding import MeasurementContext, measure_with_context
from multipoint.contract.problem import MultipointProblem
from multipoint.contract.registry import make_problem
from multipoint.interop.generator import FAILED_KEY, REASON_KEY, MultipointGenerator
from multipoint.optimiser.loop import measurement_seed

REASON_CHARS = 200
"""Characters of a failure's reason kept in the history array (a fixed-width numpy string field)."""
PID_KEY = "worker_pid"
"""Output field of :func:`measure_sim`: the process id of the worker that measured the point."""

_PROBLEMS: dict[tuple, MultipointProblem] = {}  # per worker process: (name, options) -> problem


def _problem(name: str, options: dict) -> MultipointProblem:
    key = (name, json.dumps(options, sort_keys=True, default=str))
    if key not in _PROBLEMS:
        _PROBLEMS[key] = make_problem(name, **options)
    return _PROBLEMS[key]


def measure_sim(H: np.ndarray, persis_info: dict, sim_specs: dict, libE_info: dict) -> tuple[np.ndarray, dict]:
    """libEnsemble ``sim_f``: measure the rows of ``H`` (fields: the joint domain's variables and ``"_id"``).

    ``sim_specs["user"]``: ``problem`` (registry name), ``options`` (its options), ``variables`` (the joint
    domain's names in order), ``observables``, ``measurement_seed`` (the run's, see
    :func:`multipoint.optimiser.loop.measurement_seed`). Returns the observables (physical units, NaN where the
    measurement failed), ``xopt_error`` / ``xopt_error_str`` and ``worker_pid`` per row, as ``sim_specs["out"]``.
    """
    user = sim_specs["user"]
    problem = _problem(user["problem"], dict(user.get("options") or {}))
    out = np.zeros(len(H), dtype=sim_specs["out"])
    for i in range(len(H)):
        x = torch.tensor([[float(H[name][i]) for name in user["variables"]]], dtype=torch.float64)
        context = MeasurementContext.for_measurement(int(user["measurement_seed"]), int(H["_id"][i]))
        res = measure_with_context(problem, x, context)
        reason = res.reasons[0]
        for name, value in zip(user["observables"], res.values[0].tolist()):
            out[name][i] = value if reason is None else math.nan
        out[FAILED_KEY][i] = reason is not None
        out[REASON_KEY][i] = (reason or "")[:REASON_CHARS]
        out[PID_KEY][i] = os.getpid()
    return out, persis_info


def ensemble_specs(
    generator: MultipointGenerator,
    problem_name: str,
    problem_options: dict | None,
    n_measurements: int,
    nworkers: int = 2,
) -> dict:
    """The keyword arguments of ``libensemble.Ensemble`` that run ``generator`` for ``n_measurements``
    measurements of the bundled problem ``problem_name`` (built with ``problem_options`` in each worker; it
    must be the generator's problem) by :func:`measure_sim` in ``nworkers`` worker processes (local comms), the
    generator on the manager. Run with ``Ensemble(**specs).run()``; the history array's ``sim_worker`` says
    which worker measured each point.

    Raises:
        ValueError: ``n_measurements`` or ``nworkers`` below 1, or a problem that ``problem_name`` and
            ``problem_options`` build other than the generator's (its description or noise seed, named).
    """
    if n_measurements < 1:
        raise ValueError(f"n_measurements={n_measurements!r}: expected at least 1")
    if nworkers < 1:
        raise ValueError(f"nworkers={nworkers!r}: expected at least 1")
    built = make_problem(problem_name, **dict(problem_options or {}))  # what each worker measures
    ours = generator.problem
    for what, got, expected in (
        ("description", built.describe(), ours.describe()),
        ("noise seed", built.capabilities.noise_seed, ours.capabilities.noise_seed),
    ):
        if got != expected:
            raise ValueError(
                f"problem_name={problem_name!r}, problem_options={problem_options!r}: the problem they build "
                f"has the {what} {got!r}, the generator's problem {expected!r}; expected the generator's problem"
            )
    vocs = generator.vocs
    failure_fields = [(FAILED_KEY, bool), (REASON_KEY, f"U{REASON_CHARS}")]
    sim_specs = SimSpecs(
        sim_f=measure_sim,
        inputs=[*generator.names, "_id"],
        outputs=[(o, float) for o in generator.observable_names] + failure_fields + [(PID_KEY, int)],
        user=dict(
            problem=problem_name,
            options=dict(problem_options or {}),
            variables=list(generator.names),
            observables=list(generator.observable_names),
            measurement_seed=measurement_seed(generator.bax, generator.problem),
        ),
    )
    first = min(generator.bax.initial_points_left or 1, int(n_measurements))  # the initial design's rest, at once
    gen_specs = GenSpecs(generator=generator, vocs=vocs, batch_size=1, initial_batch_size=first)
    gen_specs.persis_in = [*gen_specs.persis_in, FAILED_KEY, REASON_KEY]
    return dict(
        sim_specs=sim_specs,
        gen_specs=gen_specs,
        alloc_specs=AllocSpecs(alloc_f=only_persistent_gens),
        exit_criteria=ExitCriteria(sim_max=int(n_measurements)),
        libE_specs=LibeSpecs(nworkers=int(nworkers), comms="local", gen_on_manager=True, final_gen_send=True),
    )
