"""Multipoint-BAX as an Xopt generator: a VOCS and a problem in an ordinary ``Xopt`` loop (optional extra ``xopt``).

:class:`MultipointXoptGenerator` is an Xopt 3.2 generator (a pydantic model deriving ``xopt.generator.Generator``,
itself a ``gest_api`` generator) that runs :class:`multipoint.interop.generator.MultipointGenerator` on a problem named
by its registry name (bundled or plugin) or by ``"package.module:factory"`` (a user's own module), with options:

- ``generate(n)`` (what ``Xopt.step()`` calls through ``suggest``) returns the next joint query's point as Xopt
  inputs: every control and measurement variable by its VOCS name, physical units, and nothing else (no
  ``"_id"``: Xopt's own generators return none, and Badger's evaluator sets every key of a point on its
  environment). Multipoint-BAX chooses one point from all the data before it, so ``n`` is 1 (the evaluator's
  ``max_workers``);
- ``add_data(df)`` (what ``Xopt.add_data`` calls through ``ingest``) takes Xopt's rows in as measurements: a
  row with ``xopt_error`` true (Xopt's mark of a failed evaluation) or a missing / NaN observable is a failed
  measurement, its reason the last line of ``xopt_error_str`` (the exception the evaluator raised, e.g.
  :class:`MeasurementFailed`'s message). A row whose variables are those of the latest suggestion is that
  suggestion's measurement; any other row is a point measured elsewhere (Xopt's ``random_evaluate``, a user's
  data), learned from all the same;
- :meth:`~MultipointXoptGenerator.estimate` reads the recommendation at any time (controls, the objective's
  posterior mean and std, its 95 % interval), as :meth:`MultipointGenerator.estimate` does.

The VOCS follows Xopt's conventions: ``variables`` are the problem's joint-domain variables with its bounds
(:func:`xopt_vocs` makes it; another name, a missing one or other bounds are refused, naming the variable),
``observables`` include the problem's observables by name, ``constants`` are allowed when they name no variable
or observable (Xopt adds them to each evaluator input: a machine setting the evaluator may use; the optimiser
ignores them), and there are no objectives or constraints (the objective is the problem's virtual objective,
computed on the model from the observables).

Serialisation (``Xopt.yaml()``, ``Xopt.dump()``, ``Xopt.from_yaml``, ``Xopt(yaml_text)``): the generator's
fields are its configuration, and ``state`` (written by the generator after each ingested row) holds the exact
measurements, the model's warm start and the estimates' minimisers, as a run record does; Xopt's own ``data``
keeps only 10 significant digits (pandas ``to_json``), so a generator read back from YAML restores from
``state``, checks that Xopt's data rows are those measurements and goes on exactly as the uninterrupted one.
Xopt finds a generator by name in ``xopt.generators.generators``; importing this module registers
``"multipoint_bax"`` there (Xopt 3.2.2 has no other way to name a generator from outside: see docs/xopt.md).

The evaluator: :func:`evaluator_function` makes Xopt's ``Evaluator`` function from a problem object (one point
per call; measurement ``k`` of the function gets the run loop's measurement context ``k``, so an Xopt run
measures what :func:`multipoint.optimiser.loop.run_loop` measures at the same seed); :func:`evaluate` is the same for a
problem named in ``function_kwargs`` (what an Xopt YAML file names). A failed measurement (a NaN row with its
reason, the problem contract) raises :class:`MeasurementFailed`: Xopt records ``xopt_error`` true and the
traceback in ``xopt_error_str``; with ``strict: false`` the run goes on and the generator learns the failure
(with Xopt's default ``strict: true``, Xopt stops at the first failure, as it does for any evaluator).

Followed sources (Xopt 3.2.2 as installed from the package index): ``xopt/generator.py`` (``Generator``:
pydantic fields, ``suggest`` -> ``generate``, ``ingest`` -> ``add_data``, ``StateOwner.set_data``,
``validate_vocs`` and ``supports_no_objective``), ``xopt/base.py`` (``Xopt.step``, ``evaluate_data``,
``add_data``, ``validate_data``, ``yaml``/``json``/``dump``, the ``deepcopy`` of the generator on
construction), ``xopt/evaluator.py`` (``Evaluator``, ``safe_function``, ``process_safe_outputs``:
``xopt_error``/``xopt_error_str``, ``validate_outputs`` in strict mode), ``xopt/generators/__init__.py``
(``generators``, ``get_generator``), ``xopt/pydantic.py`` (``XoptBaseModel``, ``from_yaml``,
``remove_none_values``, the serialisation of non-finite floats as ``"nan"``), ``xopt/utils.py``
(``get_function``, ``get_function_defaults``, ``safe_call``), ``xopt/vocs.py`` (``validate_input_data``).
"""

from __future__ import annotations

import importlib
import json
import math
from types import SimpleNamespace
from typing import Any, Callable, ClassVar, Optional

import pandas as pd
import torch
from pydantic import Field, PrivateAttr, field_validator

try:
    from xopt import generators as _xopt_generators
    from xopt.generator import Generator as _XoptGenerator
    from xopt.generator import StateOwner
except ImportError as exc:  # pragma: no cover - only without the extra
    raise ImportError("multipoint.interop.xopt needs Xopt: pip install -e '.[xopt]' (xopt==3.2.2)") from exc

from gest_api.vocs import VOCS, ContinuousVariable

from multipoint.common.seeding import MeasurementContext, measure_with_context
from multipoint.contract.options import call_factory
from multipoint.contract.problem import MultipointProblem
from multipoint.contract.registry import UnknownProblemError, make_problem
from multipoint.interop.generator import FAILED_KEY, REASON_KEY, MultipointGenerator, vocs_for
from multipoint.optimiser.bax import BAXConfig

GENERATOR_NAME = "multipoint_bax"
"""The name Xopt (and Badger) know the generator by: ``generator: {name: multipoint_bax, ...}`` in YAML."""


class MeasurementFailed(RuntimeError):
    """Raised by the evaluator functions for a failed measurement; the message is the problem's reason."""


def build_problem(problem: str, options: dict | None = None) -> MultipointProblem:
    """The problem named ``problem``: a registry name (``multipoint problems`` lists them) or
    ``"package.module:factory"`` (a factory or problem class in a user's module), built with ``options``.

    Raises:
        ValueError: a bad name or option (what was expected named), or a factory that returns no problem.
    """
    options = dict(options or {})
    if ":" not in problem:
        try:
            return make_problem(problem, **options)
        except UnknownProblemError as exc:  # a LookupError: pydantic reports only ValueErrors as the field's
            raise ValueError(str(exc)) from None
    module, _, attr = problem.partition(":")
    try:
        factory = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"problem={problem!r}: {exc}; expected 'package.module:factory', importable") from None
    built = call_factory(factory, options, f"problem {problem!r}")
    if not isinstance(built, MultipointProblem):
        raise ValueError(
            f"problem={problem!r}: the factory returned {type(built).__name__}, expected a MultipointProblem"
        )
    return built


def xopt_vocs(problem: MultipointProblem, constants: dict | None = None) -> VOCS:
    """The VOCS an Xopt run of ``problem`` uses: the joint domain's variables with their bounds, the problem's
    observables, and ``constants`` (``{name: value}``, passed to the evaluator) if given."""
    vocs = vocs_for(problem)
    if not constants:
        return vocs
    return VOCS(variables=dict(vocs.variables), observables=list(vocs.observables), constants=dict(constants))


def _reason(error_text: Any) -> str:
    """The reason of a failed row from Xopt's ``xopt_error_str`` (a traceback): its last line, without the
    exception's name when it is :class:`MeasurementFailed`."""
    if not isinstance(error_text, str) or not error_text.strip():
        return "failed evaluation"
    last = [line for line in error_text.strip().splitlines() if line.strip()][-1].strip()
    for prefix in (f"{MeasurementFailed.__module__}.{MeasurementFailed.__qualname__}: ", "MeasurementFailed: "):
        if last.startswith(prefix):
            return last[len(prefix) :]
    return last


def _is_true(v: Any) -> bool:
    """Xopt's ``xopt_error`` as a bool: NaN (a row without the column, after a concat) and None are not true."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return False
    return bool(v)


class MultipointXoptGenerator(_XoptGenerator, StateOwner):
    """Multipoint-BAX in an Xopt loop (see the module docstring).

    Fields (the YAML keys under ``generator``):
        vocs: the VOCS (:func:`xopt_vocs`); checked against the problem.
        problem: the problem's registry name, or ``"package.module:factory"``.
        problem_options: its options (the factory's, validated).
        seed: the optimiser's seed (``BAXConfig.seed``).
        config: the optimiser's other settings (:class:`~multipoint.optimiser.bax.BAXConfig` fields; a ``BAXConfig`` is
            taken too, its seed then being ``seed`` unless that is given as well).
        state: written by the generator: the measurements ingested so far and the model's state (see the module
            docstring); leave it out to start a new run.

    Raises:
        ValueError: a VOCS that does not fit the problem, a bad problem or option, a config with a seed that
            contradicts ``seed``, or a ``state`` that is not this configuration's.
    """

    name: ClassVar[str] = GENERATOR_NAME
    supports_no_objective: bool = Field(True, frozen=True, exclude=True)

    problem: str = Field(description="the problem: a registry name, or 'package.module:factory'")
    problem_options: dict = Field(default_factory=dict, description="the problem factory's options")
    seed: int = Field(0, description="the optimiser's seed (BAXConfig.seed)")
    config: dict = Field(default_factory=dict, description="the optimiser's settings (BAXConfig fields but seed)")
    state: Optional[dict] = Field(None, description="written by the generator: exact measurements, model state")

    _problem: MultipointProblem = PrivateAttr()
    _inner: MultipointGenerator = PrivateAttr()
    _issued: Optional[tuple[int, dict]] = PrivateAttr(None)  # (measurement index, point) of the latest suggestion
    _restored: bool = PrivateAttr(False)  # restored from state, no row ingested since

    def __init__(self, **kwargs):
        cfg = kwargs.get("config")
        if isinstance(cfg, BAXConfig):
            cfg = cfg.model_dump(mode="json")
            kwargs.setdefault("seed", cfg.pop("seed"))
            cfg.pop("seed", None)
            kwargs["config"] = cfg
        super().__init__(**kwargs)

    @field_validator("config", mode="after")
    @classmethod
    def _config_is_baxconfig(cls, v: dict) -> dict:
        if "seed" in v:
            raise ValueError(f"config.seed={v['seed']!r}: give the optimiser's seed as the generator's seed field")
        BAXConfig(**v)  # refused here, naming the field, rather than at the first step
        return v

    def model_post_init(self, context: Any) -> None:
        super().model_post_init(context)
        problem = build_problem(self.problem, self.problem_options)
        self._check_vocs(problem)
        config = BAXConfig(**self.config, seed=self.seed)
        self._problem = problem
        self._inner = MultipointGenerator(vocs_for(problem), problem, config)
        if self.state is not None:
            self._restore(self.state)

    # -- the VOCS ---------------------------------------------------------------------------------------

    def _check_vocs(self, problem: MultipointProblem) -> None:
        rows = problem.domain.describe()
        names = [r["name"] for r in rows]
        got = dict(self.vocs.variables)
        missing = [n for n in names if n not in got]
        extra = [n for n in got if n not in names]
        if missing or extra:
            raise ValueError(
                f"vocs.variables: {sorted(got)}; expected problem {self.problem!r}'s joint domain {names} "
                f"(missing {missing}, unknown {extra}; multipoint.interop.xopt.xopt_vocs(problem) makes the VOCS)"
            )
        for r in rows:
            v = got[r["name"]]
            if not isinstance(v, ContinuousVariable):
                raise ValueError(f"vocs.variables[{r['name']!r}]: {type(v).__name__}, expected a continuous variable")
            lo, hi = (float(x) for x in v.domain)
            if [lo, hi] != [float(r["lower"]), float(r["upper"])]:
                where = "outside" if lo < r["lower"] or hi > r["upper"] else "inside"
                raise ValueError(
                    f"vocs.variables[{r['name']!r}].domain=[{lo}, {hi}] is {where} problem {self.problem!r}'s "
                    f"bounds [{r['lower']}, {r['upper']}]: expected exactly those (the problem's virtual objective "
                    "is defined on its own domain; a narrower range is a problem option where it offers one)"
                )
        observables = list(problem.observable_names)
        lacking = [o for o in observables if o not in self.vocs.observables]
        if lacking:
            raise ValueError(
                f"vocs.observables: {sorted(self.vocs.observables)}; expected problem {self.problem!r}'s observables "
                f"{observables} (missing {lacking})"
            )
        for field in ("objectives", "constraints"):
            if getattr(self.vocs, field):
                raise ValueError(
                    f"vocs.{field}: {sorted(getattr(self.vocs, field))}; expected none: the objective is the "
                    "problem's virtual objective, computed on the model from the observables"
                )
        clash = [c for c in self.vocs.constants if c in names or c in observables]
        if clash:
            raise ValueError(
                f"vocs.constants: {clash} name a variable or observable of problem {self.problem!r}; expected "
                "other names (a constant is passed to the evaluator; the problem's variables are all optimised)"
            )

    # -- Xopt's generator API -----------------------------------------------------------------------------

    def generate(self, n_candidates: int | None = 1) -> list[dict]:
        """The next joint point, ``[{variable: value}]`` (physical units); asked again before it is measured,
        the same point.

        Raises:
            ValueError: ``n_candidates`` other than 1 (Xopt asks ``evaluator.max_workers`` points a step).
        """
        if n_candidates not in (None, 1):
            raise ValueError(
                f"n_candidates={n_candidates!r}: expected 1 (Multipoint-BAX chooses each joint point from every "
                "measurement before it: run Xopt with an evaluator of max_workers=1)"
            )
        (point,) = self._inner.suggest(1)
        k = point.pop("_id")
        self._issued = (k, dict(point))
        return [point]

    def add_data(self, new_data: pd.DataFrame) -> None:
        """Take Xopt's evaluated rows in (see the module docstring), and keep them in ``data`` as Xopt does."""
        new_data = pd.DataFrame(new_data)
        rows = new_data.to_dict(orient="records")
        names = self._inner.names
        for i, r in enumerate(rows):
            missing = [n for n in names if n not in r or _missing(r[n])]
            if missing:
                raise ValueError(f"add_data row {i}: variables {missing} missing; expected every VOCS variable")
        if self._restored and self._holds(rows):  # the full data again, as Badger's Routine passes it on loading
            self.data = new_data
            self._ingest(rows[self._inner.bax.n_observations :])
            return
        super().add_data(new_data)
        self._ingest(rows)

    def set_data(self, data: pd.DataFrame) -> None:
        """Xopt's full data, as a YAML file holds it: the rows the generator's ``state`` already holds must be its
        measurements (to Xopt's 10 digits); the rows after them are ingested.

        Raises:
            ValueError: a row that is not the measurement the state holds there (named), or fewer rows than it.
        """
        data = pd.DataFrame(data)
        rows = data.to_dict(orient="records")
        self._holds(rows, strict=True)
        self.data = data
        self._ingest(rows[self._inner.bax.n_observations :])

    def _holds(self, rows: list[dict], strict: bool = False) -> bool:
        """Whether ``rows`` begin with the generator's measurements (to Xopt's 10 digits); ``strict``: raise
        ValueError naming the first row that differs instead of answering False."""
        known = self._inner.bax.X
        n = known.shape[0]
        if len(rows) < n:
            if strict:
                raise ValueError(f"data: {len(rows)} rows; the generator's state holds {n} measurements")
            return False
        for i in range(n):
            for j, name in enumerate(self._inner.names):
                v, want = rows[i].get(name), float(known[i, j])
                if v is None or _missing(v) or not math.isclose(float(v), want, rel_tol=1e-8, abs_tol=1e-12):
                    if strict:
                        raise ValueError(
                            f"data row {i}: {name}={v}; the generator's state measured {want} there (the data "
                            "was changed after it was written)"
                        )
                    return False
        return True

    def finalize(self) -> None:
        """Nothing to close (the state lives in the generator's fields)."""

    # -- the estimate ---------------------------------------------------------------------------------------

    def estimate(self) -> dict | None:
        """The current recommendation (:meth:`MultipointGenerator.estimate`): ``{"controls", "objective",
        "objective_std", "interval", "n_valid", "n_measurements"}``, ``None`` during the initial design."""
        return self._inner.estimate()

    @property
    def problem_object(self) -> MultipointProblem:
        """The problem built from ``problem`` and ``problem_options``."""
        return self._problem

    @property
    def multipoint(self) -> MultipointGenerator:
        """The gest-api generator this one drives (its ``bax`` is the optimiser)."""
        return self._inner

    # -- internals ------------------------------------------------------------------------------------------

    def _ingest(self, rows: list[dict]) -> None:
        if not rows:
            return
        inner, names = self._inner, self._inner.names
        for r in rows:
            res: dict[str, Any] = {n: float(r[n]) for n in names}
            for o in inner.observable_names:
                v = r.get(o)
                res[o] = None if _missing(v) else (float(v) if isinstance(v, (int, float)) else v)
            if _is_true(r.get(FAILED_KEY)):
                res[FAILED_KEY] = True
                res[REASON_KEY] = _reason(r.get(REASON_KEY))
            if self._issued is not None and self._issued[0] == inner.bax.n_observations:
                if all(res[n] == self._issued[1][n] for n in names):
                    res["_id"] = self._issued[0]
            inner.ingest([res])
            self._issued = None
        self._restored = False
        self.state = self._state()

    def _state(self) -> dict:
        bax = self._inner.bax
        return dict(
            format=1,
            problem=self.problem,
            problem_options=json.loads(json.dumps(self.problem_options)),
            seed=self.seed,
            X=bax.X.tolist(),
            Y=bax.Y.tolist(),
            failures={str(i): r for i, r in enumerate(bax.reasons) if r is not None},  # YAML drops None from lists
            warm_start=bax.checkpoint(),
            argmins=[[int(n), c.tolist()] for n, c in bax.argmin_history],
        )

    def _restore(self, state: dict) -> None:
        for key, now in (("problem", self.problem), ("seed", self.seed)):
            if key in state and state[key] != now:
                raise ValueError(
                    f"state.{key}={state[key]!r}: the generator's {key} is {now!r}; expected its own state"
                )
        X = torch.tensor(_floats(state.get("X", [])), dtype=torch.float64)
        Y = torch.tensor(_floats(state.get("Y", [])), dtype=torch.float64)
        n = X.shape[0]
        if n == 0:
            return
        d, m = len(self._inner.names), len(self._inner.observable_names)
        failures = {int(i): str(r) for i, r in (state.get("failures") or {}).items()}
        if X.shape != (n, d) or Y.shape != (n, m) or any(not 0 <= i < n for i in failures):
            raise ValueError(
                f"state: X {tuple(X.shape)}, Y {tuple(Y.shape)}, failures at {sorted(failures)}; expected "
                f"({n}, {d}), ({n}, {m}) and failures among the {n} measurements for problem {self.problem!r}"
            )
        recorded = SimpleNamespace(
            n_measured=n,
            X=X,
            Y=Y,
            reasons=[failures.get(i) for i in range(n)],
            model_state=state.get("warm_start"),
            argmins=[(int(k), torch.tensor(_floats(c), dtype=torch.float64)) for k, c in state.get("argmins", [])],
        )
        self._inner.bax.restore(recorded)
        self._restored = True

    def __deepcopy__(self, memo: dict) -> "MultipointXoptGenerator":
        """A copy built again from the fields (``state`` included), as Xopt's construction makes one: the problem
        is built anew rather than copied (a machine's connection does not deep-copy)."""
        fields = {k: getattr(self, k) for k in ("vocs", "problem", "problem_options", "seed", "config", "state")}
        copy = type(self)(**json.loads(json.dumps({k: v for k, v in fields.items() if k != "vocs"})), vocs=self.vocs)
        if self.data is not None:
            copy.data = self.data.copy()
        copy._issued = None if self._issued is None else (self._issued[0], dict(self._issued[1]))
        return copy


def _missing(v: Any) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def _floats(v: Any) -> Any:
    """Nested lists of numbers back from YAML, where Xopt writes non-finite floats as ``"nan"``/``"inf"``."""
    if isinstance(v, list):
        return [_floats(x) for x in v]
    return float(v)


# -- evaluators ---------------------------------------------------------------------------------------------


def _measure_one(problem: MultipointProblem, inputs: dict, seed: int, k: int) -> dict:
    names = [r["name"] for r in problem.domain.describe()]
    missing = [n for n in names if n not in inputs]
    if missing:
        raise ValueError(f"evaluator inputs: {sorted(inputs)}; variables {missing} missing")
    x = torch.tensor([[float(inputs[n]) for n in names]], dtype=torch.float64)
    res = measure_with_context(problem, x, MeasurementContext.for_measurement(seed, k))
    if res.reasons[0] is not None or not bool(torch.isfinite(res.values[0]).all()):
        raise MeasurementFailed(res.reasons[0] or "non-finite value")
    return {o: float(v) for o, v in zip(problem.observable_names, res.values[0])}


def _measurement_seed(problem: MultipointProblem, seed: int | None) -> int:
    if seed is not None:
        return int(seed)
    noise = problem.capabilities.noise_seed
    return 0 if noise is None else int(noise)


def evaluator_function(problem: MultipointProblem, seed: int | None = None, start: int = 0) -> Callable[[dict], dict]:
    """Xopt's ``Evaluator`` function for ``problem``: ``f(inputs) -> {observable: value}``, one point per call.

    Call ``k`` (from ``start``) measures with the run loop's context for measurement ``k``
    (``MeasurementContext.for_measurement(seed, k)``), so an Xopt run measures what
    :func:`multipoint.optimiser.loop.run_loop` would. ``seed``: the measurement seed (default the problem's
    ``noise_seed``, else 0; the run loop uses the optimiser's seed when the problem has no noise seed). A failed
    measurement raises :class:`MeasurementFailed` with the problem's reason (Xopt: ``xopt_error``).
    """
    measurement_seed = _measurement_seed(problem, seed)
    count = [int(start)]

    def evaluate_point(inputs: dict) -> dict:
        k = count[0]
        count[0] += 1
        return _measure_one(problem, inputs, measurement_seed, k)

    return evaluate_point


_EVALUATORS: dict[str, Callable[[dict], dict]] = {}


def evaluate(inputs: dict, problem: str = "", problem_options: dict | None = None, seed: int | None = None) -> dict:
    """Xopt's ``Evaluator`` function for a problem named in ``function_kwargs`` (an Xopt YAML file's
    ``evaluator: {function: multipoint.interop.xopt.evaluate, function_kwargs: {problem: NAME, problem_options:
    ...}}``).

    The problem is built once per process and set of arguments, then measured as :func:`evaluator_function`
    does, counting its measurements from 0 in this process (a run continued in a new process draws a simulated
    problem's noise from measurement 0 again: only a machine's measurements do not depend on it).
    """
    if not problem:
        raise ValueError("evaluator function_kwargs.problem: missing; expected a problem's registry name")
    key = json.dumps([problem, problem_options or {}, seed], sort_keys=True)
    if key not in _EVALUATORS:
        _EVALUATORS[key] = evaluator_function(build_problem(problem, problem_options), seed)
    return _EVALUATORS[key](inputs)


def forget_evaluators() -> None:
    """Drop the problems :func:`evaluate` built (the next call builds them again and counts from 0)."""
    _EVALUATORS.clear()


# Xopt (and so Badger) look generators up by name in this dict (xopt/generators/__init__.py)
_xopt_generators.generators.setdefault(GENERATOR_NAME, MultipointXoptGenerator)
