"""The gest-api generator driven by hand (suggest / ingest) against the project's own run loop at the same seed.

Oracles: the run loop (``MultipointBAX.run``) on the same problem and seed, measuring with the same
measurement contexts; the VOCS the problem implies; the run record reader of multipoint.record.store.
"""

from __future__ import annotations

import math

import pytest
import torch
from extras_helpers import require_extra
from small_bax import small_config

from multipoint.common.seeding import MeasurementContext, measure_with_context
from multipoint.contract.registry import make_problem
from multipoint.optimiser.bax import MultipointBAX
from multipoint.optimiser.loop import measurement_seed
from multipoint.record.store import read_jsonl, read_record

require_extra("gest_api", "gest")
from gest_api.generator import Generator  # noqa: E402
from gest_api.vocs import VOCS  # noqa: E402

from multipoint.interop.generator import MultipointGenerator, vocs_for  # noqa: E402

N = 12  # 6 initial points, then 6 model-based steps


def _loop_run(seed: int, n: int = N):
    problem = make_problem("toy-parabola", seed=4, noise_std=0.02)
    return MultipointBAX.for_problem(problem, small_config(seed)).run(problem, n)


def _evaluate(problem, gen, point: dict) -> dict:
    """Measure a suggested point as the run loop would measure that measurement (same context)."""
    x = torch.tensor([[point[name] for name in gen.names]], dtype=torch.float64)
    k = point["_id"]
    context = MeasurementContext.for_measurement(measurement_seed(gen.bax, problem), k)
    res = measure_with_context(problem, x, context)
    values = {o: float(v) for o, v in zip(gen.observable_names, res.values[0])}
    return dict(point, **values)


def _drive(gen, problem, until: int, ask_estimate: bool = False) -> None:
    while gen.bax.n_observations < until:
        (point,) = gen.suggest()
        gen.ingest([_evaluate(problem, gen, point)])
        if ask_estimate:
            gen.estimate()


def test_it_is_a_gest_generator_with_the_problems_vocs():
    problem = make_problem("toy-parabola", seed=4)
    vocs = vocs_for(problem)
    gen = MultipointGenerator(vocs, problem, small_config(0))
    assert isinstance(gen, Generator) and gen.returns_id
    rows = problem.domain.describe()
    assert vocs.variable_names == [r["name"] for r in rows]
    assert [list(vocs.variables[r["name"]].domain) for r in rows] == [[r["lower"], r["upper"]] for r in rows]
    assert vocs.observable_names == list(problem.observable_names) and not vocs.objectives


def test_a_vocs_that_does_not_fit_the_problem_is_refused_naming_what():
    problem = make_problem("toy-parabola", seed=4)
    rows = problem.domain.describe()
    names = {r["name"]: [r["lower"], r["upper"]] for r in rows}
    first = rows[0]["name"]
    obs = list(problem.observable_names)
    with pytest.raises(ValueError, match=r"missing \['" + first):
        MultipointGenerator(VOCS(variables={k: v for k, v in names.items() if k != first}, observables=obs), problem)
    with pytest.raises(ValueError, match=rf"vocs.variables\['{first}'\].domain=\[-9.0, 9.0\]"):
        MultipointGenerator(VOCS(variables={**names, first: [-9.0, 9.0]}, observables=obs), problem)
    with pytest.raises(ValueError, match="vocs.objectives"):
        MultipointGenerator(VOCS(variables=names, observables=obs, objectives={"f": "MINIMIZE"}), problem)
    with pytest.raises(ValueError, match="vocs.observables"):
        MultipointGenerator(VOCS(variables=names, observables=[]), problem)


def test_by_hand_it_suggests_what_the_run_loop_measures_and_recommends_the_same(one_thread):
    loop = _loop_run(seed=3)
    problem = make_problem("toy-parabola", seed=4, noise_std=0.02)
    gen = MultipointGenerator(vocs_for(problem), problem, small_config(3))
    assert gen.estimate() is None  # the initial design: no model yet
    _drive(gen, problem, N)
    torch.testing.assert_close(gen.bax.X, loop.X, rtol=0, atol=0)
    torch.testing.assert_close(gen.bax.Y, loop.Y, rtol=0, atol=0)
    est = gen.estimate()  # the loop's final estimate, made on all N measurements
    assert list(est["controls"].values()) == loop.estimate.controls.tolist()
    assert est["objective"] == loop.estimate.objective_mean and est["n_measurements"] == N
    lo, hi = est["interval"]
    assert lo <= hi and math.isfinite(lo)
    assert gen.estimate() == est  # asked again: the same estimate, not a new one


def test_the_initial_design_asked_at_once_is_what_the_run_loop_measures_one_by_one(tmp_path, one_thread):
    loop = _loop_run(seed=3)
    problem = make_problem("toy-parabola", seed=4, noise_std=0.02)
    options = dict(record_dir=tmp_path, problem_name="toy-parabola", n_measurements=N)
    gen = MultipointGenerator(vocs_for(problem), problem, small_config(3), **options)
    assert gen.bax.initial_points_left == 6
    batch = gen.suggest(6)
    assert [p["_id"] for p in batch] == list(range(6)) and gen.suggest(6) == batch  # asked again: the same
    del gen  # a restart with the whole batch pending: the same points, the same _id
    gen = MultipointGenerator(vocs_for(problem), problem, small_config(3), **options)
    assert gen.suggest(6) == batch
    gen.ingest([_evaluate(problem, gen, p) for p in reversed(batch)])  # in any order: taken in by _id
    assert gen.bax.initial_points_left == 0 and gen.bax.n_observations == 6
    with pytest.raises(ValueError, match="num_points=2"):
        gen.suggest(2)  # model-based points: one at a time
    _drive(gen, problem, N)
    torch.testing.assert_close(gen.bax.X, loop.X, rtol=0, atol=0)
    torch.testing.assert_close(gen.bax.Y, loop.Y, rtol=0, atol=0)
    assert list(gen.estimate()["controls"].values()) == loop.estimate.controls.tolist()


def test_reading_the_estimate_between_steps_changes_nothing(one_thread):
    loop = _loop_run(seed=3)
    problem = make_problem("toy-parabola", seed=4, noise_std=0.02)
    gen = MultipointGenerator(vocs_for(problem), problem, small_config(3))
    _drive(gen, problem, N, ask_estimate=True)
    torch.testing.assert_close(gen.bax.X, loop.X, rtol=0, atol=0)
    assert list(gen.estimate()["controls"].values()) == loop.estimate.controls.tolist()


def test_failed_evaluations_are_failures_with_their_reason():
    problem = make_problem("toy-parabola", seed=4)
    gen = MultipointGenerator(vocs_for(problem), problem, small_config(0))
    obs = gen.observable_names[0]
    (p,) = gen.suggest()
    gen.ingest([dict(p, **{obs: 1.0, "xopt_error": True, "xopt_error_str": "beam lost"})])
    (p,) = gen.suggest()
    gen.ingest([dict(p, **{obs: None})])
    (p,) = gen.suggest()
    gen.ingest([{k: v for k, v in p.items()}])  # the observable missing altogether
    assert gen.bax.reasons == ["beam lost", f"not measured: {obs}=None", f"not measured: {obs} missing"]
    assert torch.isnan(gen.bax.Y).all()


def test_ids_and_batch_sizes_are_checked():
    problem = make_problem("toy-parabola", seed=4)
    gen = MultipointGenerator(vocs_for(problem), problem, small_config(0))
    (p,) = gen.suggest()
    assert gen.suggest(1) == [p]  # asked again before it is ingested: the same point, the same _id
    with pytest.raises(ValueError, match="num_points=7: .* at most the 6 initial points left"):
        gen.suggest(7)  # the initial design has 6 points
    with pytest.raises(ValueError, match="num_points=0"):
        gen.suggest(0)
    with pytest.raises(ValueError, match="_id=7 was not suggested"):
        gen.ingest([dict(p, _id=7, size=1.0)])
    with pytest.raises(ValueError, match="variables"):
        gen.ingest([{"_id": p["_id"]}])
    external = {k: v for k, v in p.items() if k != "_id"}  # measured elsewhere: no _id
    gen.ingest([dict(external, **{o: 1.0 for o in gen.observable_names})])
    assert gen.bax.n_observations == 1


def test_its_state_survives_a_restart_and_the_run_goes_on_as_if_uninterrupted(tmp_path, one_thread):
    loop = _loop_run(seed=3)
    problem = make_problem("toy-parabola", seed=4, noise_std=0.02)
    gen = MultipointGenerator(
        vocs_for(problem),
        problem,
        small_config(3),
        record_dir=tmp_path,
        problem_name="toy-parabola",
        problem_options={"seed": 4, "noise_std": 0.02},
        n_measurements=N,
    )
    _drive(gen, problem, 8)
    (pending,) = gen.suggest()  # suggested, not yet measured, when the process stops
    del gen

    again = MultipointGenerator(
        vocs_for(problem), problem, small_config(3), record_dir=tmp_path, problem_name="toy-parabola", n_measurements=N
    )
    assert again.bax.n_observations == 8 and again.suggest() == [pending]
    again.ingest([_evaluate(problem, again, pending)])
    _drive(again, problem, N)
    torch.testing.assert_close(again.bax.X, loop.X, rtol=0, atol=0)
    assert list(again.estimate()["controls"].values()) == loop.estimate.controls.tolist()
    # the record is the project's own: read back by multipoint.record.store
    recorded = read_record(tmp_path)
    torch.testing.assert_close(recorded.X, loop.X, rtol=0, atol=0)
    assert recorded.header.problem_name == "toy-parabola" and recorded.header.config["seed"] == 3
    again.finalize()  # the record ends as a finished run's: its final estimate is the loop's
    final = [r for r in read_jsonl(tmp_path / "estimates.jsonl") if r.get("final")]
    assert [list(r["controls"].values()) for r in final] == [loop.estimate.controls.tolist()]


def test_another_configuration_on_a_record_is_refused(tmp_path):
    problem = make_problem("toy-parabola", seed=4)
    gen = MultipointGenerator(vocs_for(problem), problem, small_config(3), record_dir=tmp_path)
    (p,) = gen.suggest()
    gen.ingest([dict(p, **{o: 1.0 for o in gen.observable_names})])
    with pytest.raises(ValueError, match="another generator's record: config.seed: recorded 3, now 5"):
        MultipointGenerator(vocs_for(problem), problem, small_config(5), record_dir=tmp_path)
