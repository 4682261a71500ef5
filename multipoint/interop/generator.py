"""Multipoint-BAX as a standard generator (``gest-api``): ``suggest`` / ``ingest`` for any problem.

The generator standard of CAMPA (PyPI ``gest-api`` 0.2, GitHub campa-consortium/gest-api) is what Xopt 3.2's
generators derive from and what optimas and libEnsemble drive. :class:`MultipointGenerator` wraps
:class:`multipoint.optimiser.bax.MultipointBAX` for a :class:`~multipoint.contract.problem.MultipointProblem` through
its public
methods only (``suggest``, ``initial_step``, ``observe``, ``estimate``, ``describe``, ``checkpoint``, ``restore``)
and keeps its state in the project's run record (:mod:`multipoint.record.store`), so that:

- :meth:`~MultipointGenerator.suggest` returns the next joint query's point: every control and measurement
  variable by its VOCS name (physical units), with an ``"_id"`` (the measurement's index). Multipoint-BAX
  chooses one point at a time from all the data before it, so ``num_points`` is 1 (or ``None``), except during
  the initial design, whose remaining points can be asked for (and measured in parallel) at once;
- :meth:`~MultipointGenerator.ingest` takes evaluated points (the variables and every observable). A point
  whose observable is missing, ``None`` or NaN, or whose ``"xopt_error"`` is true (Xopt's convention for a
  failed evaluation) is a failure, with the reason ``"xopt_error_str"`` gives (else one naming what is
  missing); the optimiser learns from failures as from a failed measurement of its own run;
- :meth:`~MultipointGenerator.estimate` reads the current recommendation at any time: the controls, the
  objective's posterior mean and std there, and a 95 % interval over the posterior samples;
- with ``record_dir`` every ingested point is appended to a run record (``run.json``, ``measurements.jsonl``,
  ``estimates.jsonl``, ``steps.jsonl``: the files ``multipoint run`` writes, so ``multipoint report`` reads
  it and, given the problem's registry name, ``multipoint resume`` can go on measuring with the problem's own
  ``measure``), and suggestions not yet ingested to ``generator.json``; a generator built again on the same
  directory continues where the last one stopped, as ``multipoint resume`` does.

The VOCS (:func:`vocs_for`): ``variables`` are the joint domain's variables with their bounds (a VOCS with
other names or other bounds is refused, naming the variable); ``observables`` the problem's observables.
The objective is not evaluated point by point: the problem's virtual objective computes it from the
observables on the model (that is the method), so the VOCS has no objectives, constraints or constants.

The calls happen in the order of the project's run loop (:func:`multipoint.optimiser.loop.run_loop`): each
model-based suggestion refreshes the estimate first; so a generator driven by hand with the measurements a
run would make at the same seed suggests the same points and recommends the same controls.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import torch

try:
    from gest_api.generator import Generator as _GestGenerator
    from gest_api.vocs import VOCS, ContinuousVariable
except ImportError as exc:  # pragma: no cover - only without the extra
    raise ImportError("multipoint.interop.generator needs gest-api: pip install -e '.[gest]' (gest-api==0.2)") from exc

from multipoint.contract.problem import MultipointProblem
from multipoint.optimiser.bax import BAXConfig, MultipointBAX
from multipoint.optimiser.loop import start_info
from multipoint.optimiser.steps import Estimate, RunResult, StepInfo, StepReport
from multipoint.record.store import (
    RecordError,
    RunRecord,
    describe_changes,
    jsonable,
    read_json,
    read_record,
    write_json_atomic,
)

FAILED_KEY = "xopt_error"
"""A result whose value here is true is a failed evaluation (Xopt's evaluator convention)."""
REASON_KEY = "xopt_error_str"
"""Why a failed evaluation failed (Xopt's evaluator convention); optional."""
PENDING_FILE = "generator.json"
"""In ``record_dir``: the suggestions not yet ingested (so that their ``_id`` survives a restart)."""


def vocs_for(problem: MultipointProblem) -> VOCS:
    """The VOCS of ``problem``: its joint domain's variables (controls, then measurement variables) with their
    bounds, and its observables."""
    rows = problem.domain.describe()
    return VOCS(
        variables={r["name"]: [float(r["lower"]), float(r["upper"])] for r in rows},
        observables=list(problem.observable_names),
    )


class MultipointGenerator(_GestGenerator):
    """A ``gest_api`` generator running Multipoint-BAX on ``problem``.

    Args:
        vocs: the VOCS (:func:`vocs_for` makes the one that fits; anything else is refused with why).
        problem: the problem: its domain, observables and virtual objective (its ``measure`` is not called:
            whoever drives the generator measures).
        config: the optimiser's settings (:class:`~multipoint.optimiser.bax.BAXConfig`; a dict is validated), seed
            included.
        record_dir: where the state is kept; if it holds a record of this generator, the state is read back
            from it (the configuration and problem must be the recorded ones).
        problem_name, problem_options: written to ``run.json`` (the registry name lets ``multipoint resume``
            and ``multipoint report`` rebuild the problem); default ``problem.name`` and ``{}``.
        n_measurements: the budget written to ``run.json`` (a resume's default target); default 100.

    Raises:
        ValueError: a VOCS that does not fit the problem (the variable or field named), or a record that is not
            this generator's (what changed).
    """

    returns_id = True

    def __init__(
        self,
        vocs: VOCS,
        problem: MultipointProblem,
        config: BAXConfig | dict | None = None,
        record_dir: str | Path | None = None,
        problem_name: str | None = None,
        problem_options: dict | None = None,
        n_measurements: int = 100,
    ):
        self.problem = problem
        self._rows = problem.domain.describe()
        self.names = [r["name"] for r in self._rows]
        self.control_names = [r["name"] for r in self._rows if r["role"] == "control"]
        self.observable_names = list(problem.observable_names)
        super().__init__(vocs)
        self.vocs = vocs
        self.config = config if isinstance(config, BAXConfig) else BAXConfig(**(config or {}))
        self.bax = MultipointBAX.for_problem(problem, self.config)
        self._pending: dict[int, dict] = {}  # _id -> {"point": {...}, "info": StepInfo, "estimate": Estimate|None}
        self._estimate: tuple[int, Estimate | None] | None = None  # (measurements, estimate) last made
        self.record: RunRecord | None = None
        self.record_dir = Path(record_dir) if record_dir is not None else None
        if self.record_dir is not None:
            if (self.record_dir / "run.json").exists():
                self._restore(self.record_dir)
            # the record the run loop writes: problem_name as given, else as the registry built the problem
            self.record = RunRecord(
                self.record_dir,
                problem_name=problem_name,
                problem_options=None if problem_name is None else dict(problem_options or {}),
            )
            info = start_info(self.bax, problem, int(n_measurements))
            info["seeds"] = dict(
                optimiser=self.bax.seed, measurement=None, measurement_from="none: measured by the generator's caller"
            )
            self.record.on_start(jsonable(info))

    # -- gest-api ---------------------------------------------------------------------------------------

    def _validate_vocs(self, vocs: VOCS) -> None:
        """Refuse a VOCS whose variables are not the joint domain's (names and bounds), whose observables
        lack one of the problem's, or that declares objectives, constraints or constants."""
        got = dict(vocs.variables)
        missing = [n for n in self.names if n not in got]
        extra = [n for n in got if n not in self.names]
        if missing or extra:
            raise ValueError(
                f"vocs.variables: {sorted(got)}; expected the joint domain's {self.names} "
                f"(missing {missing}, unknown {extra})"
            )
        for r in self._rows:
            v = got[r["name"]]
            if not isinstance(v, ContinuousVariable):
                raise ValueError(f"vocs.variables[{r['name']!r}]: {type(v).__name__}, expected a continuous variable")
            if [float(x) for x in v.domain] != [float(r["lower"]), float(r["upper"])]:
                raise ValueError(
                    f"vocs.variables[{r['name']!r}].domain={list(v.domain)}: expected the problem's "
                    f"bounds [{r['lower']}, {r['upper']}]"
                )
        lacking = [o for o in self.observable_names if o not in vocs.observables]
        if lacking:
            raise ValueError(
                f"vocs.observables: {sorted(vocs.observables)}; expected the problem's observables "
                f"{self.observable_names} (missing {lacking})"
            )
        for field in ("objectives", "constraints", "constants"):
            if getattr(vocs, field):
                raise ValueError(
                    f"vocs.{field}: {sorted(getattr(vocs, field))}; expected none: the objective is "
                    "the problem's virtual objective, computed on the model from the observables"
                )

    def suggest(self, num_points: int | None = None) -> list[dict]:
        """The next points to measure, ``[{variable: value, ..., "_id": n}, ...]`` (``n``: the measurement's index).

        One point (``num_points`` 1 or ``None``): Multipoint-BAX chooses each model-based point from every
        measurement before it. During the initial design ``num_points`` may be up to
        :attr:`MultipointBAX.initial_points_left <multipoint.optimiser.bax.MultipointBAX.initial_points_left>`:
        those points depend on the seed and their index alone, so they can be measured at once (in parallel);
        ingested in ``_id`` order they are what the run loop measures one by one.
        Asked again before they are ingested, the same points (and ``_id``) come back.

        Raises:
            ValueError: ``num_points`` other than 1 or ``None`` outside the initial design, or more than the
                initial design has left (gest-api: a generator gives exactly ``num_points`` or refuses).
        """
        k = 1 if num_points is None else num_points
        left = self.bax.initial_points_left
        if not isinstance(k, int) or isinstance(k, bool) or k < 1 or (k > 1 and k > left):
            raise ValueError(
                f"num_points={num_points!r}: expected 1 or None (Multipoint-BAX suggests one joint point "
                f"at a time, from every measurement before it), or during the initial design at most the "
                f"{left} initial points left"
            )
        n = self.bax.n_observations
        if n not in self._pending:
            x = self.bax.suggest()
            info = self.bax.last_step
            if info is None:  # pragma: no cover - suggest always sets it
                raise RuntimeError("MultipointBAX.suggest() left last_step None")
            est = None
            if info.kind != "initial":  # as the run loop: the estimate with the data before this measurement
                est = self._estimate_at(n)
            self._pending[n] = dict(point=dict(zip(self.names, (float(v) for v in x[0]))), info=info, estimate=est)
        for m in range(n + 1, n + k):  # initial points beyond the next: the ones the loop draws at those steps
            if m not in self._pending:
                info = self.bax.initial_step(m)
                point = dict(zip(self.names, (float(v) for v in info.point[0])))
                self._pending[m] = dict(point=point, info=info, estimate=None)
        self._save_pending()
        return [dict(self._pending[m]["point"], _id=m) for m in range(n, n + k)]

    def ingest(self, results: list[dict]) -> None:
        """Take evaluated points in: each with every VOCS variable and observable (see the module docstring
        for failures); with ``"_id"`` one this generator suggested, without it a point measured elsewhere.

        Raises:
            ValueError: a missing variable, an unknown ``_id`` (named), or a point outside the domain.
        """
        for i, r in enumerate(results):
            if not isinstance(r, dict):
                raise ValueError(f"results[{i}]: {type(r).__name__}, expected a dict")
            missing = [n for n in self.names if n not in r]
            if missing:
                raise ValueError(f"results[{i}]: variables {missing} missing; expected every VOCS variable")
            pid = r.get("_id")
            if pid is not None and pid not in self._pending:
                raise ValueError(
                    f"results[{i}]: _id={pid!r} was not suggested by this generator (pending: "
                    f"{sorted(self._pending)}); ingest a point measured elsewhere without _id"
                )
        # points this generator suggested go in by _id (the order the run loop measures them), after the rest
        for r in sorted(results, key=lambda r: (r.get("_id") is not None, r.get("_id") or 0)):
            self._ingest_one(r)
        self._save_pending()

    def finalize(self) -> None:
        """End the run: with a record, append the final estimate on all the data (as a finished run's record
        ends) and close its files. A generator built again on the record continues from there."""
        if self.record is not None:
            est = self._estimate_at(self.bax.n_observations) if self.bax.model_ready else None
            self.record.on_end(RunResult(self.bax.X, self.bax.Y, list(self.bax.reasons), est, []))
            self.record = None

    # -- the estimate -------------------------------------------------------------------------------------

    def estimate(self) -> dict | None:
        """The current recommendation: ``{"controls": {name: value}, "objective": mean, "objective_std": std,
        "interval": (lo, hi), "n_valid": samples, "n_measurements": n}`` (the objective in the problem's units;
        ``interval``: the estimate's reported interval, :attr:`multipoint.optimiser.steps.Estimate.bounds`), or
        ``None`` during the initial design.

        The estimate made for the latest suggestion when no point was ingested since; else a new one on all the
        data (kept: asked again, or followed by a suggestion, it is not made twice).
        """
        n = self.bax.n_observations
        if n in self._pending and self._pending[n]["estimate"] is not None:
            est = self._pending[n]["estimate"]
        elif self._estimate is not None and self._estimate[0] == n:
            est = self._estimate[1]
        elif not self.bax.model_ready:
            return None
        else:
            est = self._estimate_at(n)
        return None if est is None else self._estimate_dict(est, n)

    def _estimate_at(self, n: int) -> Estimate | None:
        if self._estimate is not None and self._estimate[0] == n:
            return self._estimate[1]
        est = self.bax.estimate()
        self._estimate = (n, est)
        return est

    def _estimate_dict(self, est: Estimate, n: int) -> dict:
        lo, hi = est.bounds
        return dict(
            controls=dict(zip(self.control_names, est.controls.tolist())),
            objective=est.objective_mean,
            objective_std=est.objective_std,
            interval=(lo, hi),
            n_valid=est.n_valid,
            n_measurements=n,
        )

    # -- internals ------------------------------------------------------------------------------------------

    def _ingest_one(self, r: dict) -> None:
        n = self.bax.n_observations
        pid = r.get("_id")
        pending = self._pending.pop(pid) if pid is not None else None
        x = torch.tensor([[float(r[name]) for name in self.names]], dtype=torch.float64)
        y, why = [], []
        for o in self.observable_names:
            v = r.get(o)
            number = float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None
            ok = number is not None
            y.append(math.nan if number is None else number)
            if not ok:
                why.append(f"{o}={v!r}" if o in r else f"{o} missing")
        failed = bool(r.get(FAILED_KEY)) or bool(why)
        reason = None
        if failed:
            given = r.get(REASON_KEY)
            reason = str(given) if given else ("failed evaluation" if not why else "not measured: " + ", ".join(why))
            y = [math.nan] * len(y)  # a failed evaluation's numbers are not trusted
        values = torch.tensor([y], dtype=torch.float64)
        self.bax.observe(x, values, [reason])
        # a model-based suggestion for this index was made without this point: drop it (it is recomputed);
        # initial-design points do not depend on the data and stay suggested
        self._pending = {k: v for k, v in self._pending.items() if k > n or v["info"].kind == "initial"}
        if self.record is not None:
            info = pending["info"] if pending is not None else StepInfo(step=n, point=x[0], kind="external")
            est = pending["estimate"] if pending is not None else None
            self.record.on_step(
                StepReport(
                    n,
                    x[0],
                    values[0],
                    reason,
                    info,
                    est,
                    measure_time=0.0,
                    wall_time=time.time(),
                    model_state=self.bax.checkpoint(),
                )
            )

    def _save_pending(self) -> None:
        if self.record_dir is not None:
            write_json_atomic(
                self.record_dir / PENDING_FILE, dict(pending={str(k): v["point"] for k, v in self._pending.items()})
            )

    def _restore(self, d: Path) -> None:
        """Read the state back from ``d``, the ``record_dir``: the measurements, the model's warm start and the
        estimates' minimisers, as ``multipoint resume`` does."""
        try:
            recorded_run = read_record(d)
        except RecordError as exc:
            raise ValueError(f"record_dir {str(d)!r}: {exc}") from None
        head = recorded_run.header.fields()
        now = dict(
            config=jsonable(self.bax.describe()),
            domain=jsonable(self.problem.domain.describe()),
            observables=self.observable_names,
        )
        recorded = dict(
            config=head["config"], domain=head["problem"]["domain"], observables=head["problem"]["observables"]
        )
        changes = describe_changes(recorded, now)
        if changes:
            raise ValueError(f"record_dir {str(d)!r} holds another generator's record: {'; '.join(changes)}")
        self.bax.restore(recorded_run)  # measurements, warm start, minimisers: as the uninterrupted run
        n = self.bax.n_observations
        path = d / PENDING_FILE
        if path.exists():
            # the suggestions not yet measured: made again (the next one, and initial points after it), they
            # are the same points
            saved = {int(k): p for k, p in read_json(path).get("pending", {}).items() if int(k) >= n}
            if saved:
                count = max(saved) - n + 1
                self.suggest(count if count <= self.bax.initial_points_left else 1)
            for k, point in saved.items():
                if k in self._pending and self._pending[k]["point"] != point:
                    raise ValueError(
                        f"{path}: the pending suggestion {point} is not the one this generator "
                        f"makes again ({self._pending[k]['point']}): the record was changed"
                    )
