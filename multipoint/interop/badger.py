"""A Badger environment as the machine of a multipoint problem, and Multipoint-BAX run as a Badger routine.

Badger (PyPI ``badger-opt`` 1.6, SLAC's optimisation GUI on Xopt) drives a *routine*: an Xopt object whose
evaluator sets an *environment*'s variables and reads its observables. :class:`EnvironmentProblem` turns an
existing environment into a :class:`~multipoint.contract.problem.MultipointProblem`: the user says which of its
variables
are controls and which are measurement variables, which observables the problem observes, and how a scan of
them reduces to the objective (the reducer of a :class:`~multipoint.contract.virtual.ScanObjective`). Its ``measure``
sets each joint point on the environment and reads the observables back, so the project's own loop
(``multipoint run``'s :func:`multipoint.optimiser.loop.run_loop`) can run on it; :func:`make_routine` builds a Badger
``Routine`` with :class:`multipoint.interop.xopt.MultipointXoptGenerator` for the same problem, and :func:`run_routine`
runs it through Badger's own loop (``badger.core.run_routine``) for a number of measurements.

Badger takes an outside generator without changes of its own when it is given as an object (``Routine(generator=
...)``) or, in a routine's YAML, by the name ``multipoint_bax`` once :mod:`multipoint.interop.xopt` is imported (which
registers the name where Xopt looks generators up); what it lacks to list or load the generator without that
import is written down in docs/xopt.md ("Badger").

Failures follow the problem contract: a NaN row with its reason, never an exception, for an observable the
environment does not return, returns as NaN or as a non-number, or an error the environment raises while
setting or reading.

Followed sources (badger-opt 1.6.0 as installed from the package index): ``badger/environment.py``
(``BaseEnvironment``: ``variables``, ``observables``, ``get_variables``, ``set_variables``, ``get_observables``,
``get_bounds``; ``validate_setpoints`` refuses a point outside the bounds with ``BadgerEnvVarError``: points are
checked against the domain, which lies within them, before they are set), ``badger/routine.py`` (``Routine``: its
generator by object or ``get_generator(name)``, its evaluator ``evaluate_point``), ``badger/core.py``
(``run_routine``: ``initial_points``, ``generator.generate(1)``, ``evaluate_data``, the ``active_callback``
protocol), ``badger/factory.py`` (``get_env``, ``BADGER_PLUGIN_ROOT``, ``list_generators``).
"""

from __future__ import annotations

import importlib
import math
from typing import Any, Callable, Sequence

import torch
from torch import Tensor

from multipoint.contract.domain import JointDomain, control, measurement
from multipoint.contract.problem import Capabilities, Measurements, MultipointProblem
from multipoint.contract.virtual import ScanObjective


class EnvironmentProblem(MultipointProblem):
    """A multipoint problem measured on a Badger environment.

    Args:
        environment: a Badger environment instance (``badger.environment.BaseEnvironment``; any object with
            ``variables``, ``observables``, ``get_bounds``, ``set_variables`` and ``get_observables``).
        controls: the environment's variables the optimiser sets to minimise the objective.
        measurements: the variables scanned at each control setting (the measurement variables).
        observables: the environment's observables the problem observes (the direct observables).
        reducer: the scan's reduction to the objective, ``(settings (..., M, dm), observables (..., M, m)) ->
            (...)`` (see :class:`~multipoint.contract.virtual.ScanObjective`), or ``"package.module:function"``.
        bounds: ``{variable: [lower, upper]}`` within the environment's bounds (default: its bounds).
        points_per_dim, grid: the scan of the virtual objective (:class:`~multipoint.contract.virtual.ScanObjective`).
        noise_std: ``(m,)`` measurement noise std per observable if known (a model with fixed noise uses it).
        name: the problem's name in records.

    Raises:
        ValueError: a name the environment does not have, a variable named twice, or bounds outside the
            environment's (named, with what was expected).
    """

    def __init__(
        self,
        environment: Any,
        controls: Sequence[str],
        measurements: Sequence[str],
        observables: Sequence[str],
        reducer: Callable | str,
        bounds: dict[str, Sequence[float]] | None = None,
        points_per_dim: int = 15,
        grid: Tensor | None = None,
        noise_std: Sequence[float] | None = None,
        name: str = "badger-environment",
    ):
        self.environment = environment
        self.name = name
        names = list(controls) + list(measurements)
        known = list(getattr(environment, "variables", {}))
        unknown = [n for n in names if n not in known]
        if unknown or len(set(names)) != len(names) or not controls or not measurements:
            raise ValueError(
                f"controls={list(controls)}, measurements={list(measurements)}: expected at least one of each, "
                f"distinct, among the environment's variables {known} (unknown: {unknown})"
            )
        env_obs = list(getattr(environment, "observables", []))
        lacking = [o for o in observables if o not in env_obs]
        if lacking or not observables:
            raise ValueError(
                f"observables={list(observables)}: expected some of the environment's observables {env_obs} "
                f"(unknown: {lacking})"
            )
        hard = environment.get_bounds(names)
        bounds = dict(bounds or {})
        odd = [k for k in bounds if k not in names]
        if odd:
            raise ValueError(f"bounds: {odd} are not among the controls and measurements {names}")
        rows = {}
        for n in names:
            lo, hi = (float(v) for v in hard[n])
            want = [float(v) for v in bounds.get(n, (lo, hi))]
            if len(want) != 2 or not (lo <= want[0] < want[1] <= hi):
                raise ValueError(
                    f"bounds[{n!r}]={want}: expected lower < upper within the environment's bounds [{lo}, {hi}]"
                )
            rows[n] = want
        self.domain = JointDomain(
            [control(n, rows[n][0], rows[n][1]) for n in controls]
            + [measurement(n, rows[n][0], rows[n][1]) for n in measurements]
        )
        self.observable_names = tuple(observables)
        self.variable_names = names
        fn = _import(reducer, "reducer") if isinstance(reducer, str) else reducer
        self.virtual_objective = ScanObjective(self.domain, fn, grid=grid, points_per_dim=points_per_dim)
        self.capabilities = Capabilities(
            noise_std=None if noise_std is None else torch.tensor(list(noise_std), dtype=torch.float64)
        )

    def measure(self, points: Tensor, context: Any = None) -> Measurements:
        """Set each joint point ``(n, d)`` (physical units, the domain's order) on the environment and read the
        observables: ``(n, m)``, a NaN row with its reason where the environment did not give them all.
        The context is ignored (the environment's own noise is the machine's)."""
        points = self.domain.check_points(torch.as_tensor(points, dtype=torch.float64))
        values = torch.full((points.shape[0], len(self.observable_names)), math.nan, dtype=torch.float64)
        reasons: list[str | None] = []
        for i, row in enumerate(points.tolist()):
            try:
                self.environment.set_variables(dict(zip(self.variable_names, row)))
                got = self.environment.get_observables(list(self.observable_names))
            except Exception as exc:  # a machine's error is a failed measurement (the problem contract)
                reasons.append(f"environment: {type(exc).__name__}: {exc}")
                continue
            why = []
            for j, o in enumerate(self.observable_names):
                v = got.get(o) if isinstance(got, dict) else None
                if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                    values[i, j] = float(v)
                else:
                    why.append(f"{o}={v!r}" if isinstance(got, dict) and o in got else f"{o} missing")
            if why:
                values[i] = math.nan
            reasons.append("not measured: " + ", ".join(why) if why else None)
        return Measurements(values, reasons)


def _import(path: str, what: str) -> Any:
    module, _, attr = path.partition(":")
    if not attr:
        raise ValueError(f"{what}={path!r}: expected 'package.module:name'")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"{what}={path!r}: {exc}") from None


def make_problem(
    environment: str,
    controls: list[str],
    measurements: list[str],
    observables: list[str],
    reducer: str,
    environment_params: dict | None = None,
    bounds: dict | None = None,
    points_per_dim: int = 15,
    noise_std: list[float] | None = None,
) -> EnvironmentProblem:
    """An :class:`EnvironmentProblem` from names only, for a YAML file (``problem:
    "multipoint.interop.badger:make_problem"``
    with these as ``problem_options``): ``environment`` is ``"package.module:Class"`` or the name of a Badger
    environment plugin (found under ``BADGER_PLUGIN_ROOT``), built with ``environment_params``; ``reducer`` is
    ``"package.module:function"``."""
    if ":" in environment:
        env_class = _import(environment, "environment")
    else:
        from badger.factory import get_env  # a Badger plugin: needs badger-opt and its plugin root

        env_class, _ = get_env(environment)
    env = env_class(**dict(environment_params or {}))
    return EnvironmentProblem(
        env,
        controls,
        measurements,
        observables,
        reducer,
        bounds=bounds,
        points_per_dim=points_per_dim,
        noise_std=noise_std,
    )


def make_routine(environment: Any, generator: Any, name: str = "multipoint", **fields: Any) -> Any:
    """A Badger ``Routine`` that runs ``generator`` (a :class:`~multipoint.interop.xopt.MultipointXoptGenerator`) on
    ``environment``; ``fields``: other ``Routine`` fields (``strict=False`` keeps going past failed evaluations)."""
    import pandas as pd
    from badger.routine import Routine

    fields.setdefault("initial_points", pd.DataFrame())  # badger.core.run_routine iterates over them
    return Routine(name=name, environment=environment, generator=generator, **fields)


def run_routine(routine: Any, n_measurements: int) -> Any:
    """Run ``routine`` through Badger's own loop (``badger.core.run_routine``) until it holds ``n_measurements``
    rows; returns the routine (its ``data``, its ``generator.estimate()``)."""
    from badger.core import run_routine as badger_run
    from badger.errors import BadgerRunTerminated

    def active() -> int:  # 0: go on, 2: stop (badger.core.check_run_status)
        return 2 if routine.n_data >= n_measurements else 0

    try:
        badger_run(routine, active, lambda candidates: None, None, None, verbose=0)
    except BadgerRunTerminated:
        pass
    return routine
