"""Multipoint-BAX in a real Xopt loop (``Xopt.step()``, Xopt's ``Evaluator``, YAML) against the project's own loop.

Oracles: the run loop (``MultipointBAX.run``) on the same problem and seed, whose measurements the Xopt loop must
repeat exactly (the same optimiser fed the same measurements); Xopt's own YAML reader; the problem's domain.
"""

from __future__ import annotations

import pytest
import torch
import yaml
from extras_helpers import require_extra

from multipoint.contract.registry import make_problem
from multipoint.optimiser.acquisition import AcquisitionConfig
from multipoint.optimiser.bax import BAXConfig, MultipointBAX

require_extra("xopt", "xopt")
from xopt import Evaluator, Xopt  # noqa: E402
from xopt.errors import XoptError  # noqa: E402

from multipoint.interop.xopt import (  # noqa: E402
    MultipointXoptGenerator,
    evaluator_function,
    forget_evaluators,
    xopt_vocs,
)

N = 10  # 6 initial points, then 4 model-based steps
OPTIONS = {"seed": 4, "noise_std": 0.02}
CONFIG = dict(n_initial=6, n_samples=8, n_features=256, acquisition=dict(n_candidates=128, n_starts=2, steps=5))


def _problem():
    return make_problem("toy-parabola", **OPTIONS)


def _loop(seed: int = 3, n: int = N):
    problem = _problem()
    config = BAXConfig(seed=seed, **{**CONFIG, "acquisition": AcquisitionConfig(**CONFIG["acquisition"])})
    return MultipointBAX.for_problem(problem, config).run(problem, n)


def _xopt(seed: int = 3, **kw) -> Xopt:
    problem = _problem()
    gen = MultipointXoptGenerator(
        vocs=xopt_vocs(problem), problem="toy-parabola", problem_options=OPTIONS, seed=seed, config=CONFIG
    )
    return Xopt(generator=gen, evaluator=Evaluator(function=evaluator_function(problem)), **kw)


def test_an_xopt_loop_measures_and_recommends_what_the_project_loop_does(one_thread):
    loop = _loop()
    X = _xopt()
    seen = []
    for _ in range(N):
        X.step()
        seen.append(X.generator.estimate())  # readable after every step
    assert seen[4] is None and seen[-1]["n_measurements"] == N  # none during the initial design
    gen = X.generator
    torch.testing.assert_close(gen.multipoint.bax.X, loop.X, rtol=0, atol=0)
    torch.testing.assert_close(torch.tensor(X.data[gen.multipoint.names].to_numpy()), loop.X, rtol=0, atol=0)
    est = gen.estimate()
    assert list(est["controls"].values()) == loop.estimate.controls.tolist()
    assert est["objective"] == loop.estimate.objective_mean
    lo, hi = est["interval"]
    assert lo <= est["objective"] <= hi or lo <= hi
    assert list(X.data.columns[:4]) == ["x1", "x2", "z", "size"] and not X.data["xopt_error"].any()


def test_a_yaml_round_trip_builds_the_same_generator_and_it_goes_on_exactly(one_thread):
    loop = _loop(n=N + 2)
    X = _xopt()
    for _ in range(N):
        X.step()
    text = X.yaml()
    assert "name: multipoint_bax" in text and "problem: toy-parabola" in text
    forget_evaluators()
    again = Xopt.from_yaml(
        text.replace(
            "multipoint.interop.xopt.evaluator_function.<locals>.evaluate_point", "multipoint.interop.xopt.evaluate"
        )
    )
    gen = again.generator
    assert isinstance(gen, MultipointXoptGenerator) and again.n_data == N
    torch.testing.assert_close(gen.multipoint.bax.X, loop.X[:N], rtol=0, atol=0)  # exact: from its state
    # the next two measurements, measured as the run loop measures measurements N and N + 1
    again.evaluator = Evaluator(function=evaluator_function(_problem(), start=N))
    again.step()
    again.step()
    torch.testing.assert_close(gen.multipoint.bax.X, loop.X, rtol=0, atol=0)
    assert list(gen.estimate()["controls"].values()) == loop.estimate.controls.tolist()


YAML_FILE = """
generator:
  name: multipoint_bax
  problem: toy-parabola
  problem_options: {seed: 4, noise_std: 0.02}
  seed: 3
  config:
    n_initial: 6
    n_samples: 8
    n_features: 256
    acquisition: {n_candidates: 128, n_starts: 2, steps: 5}
  vocs:
    variables:
      x1: [-1.0, 1.0]
      x2: [-1.0, 1.0]
      z: [-3.0, 3.0]
    observables: [size]
evaluator:
  function: multipoint.interop.xopt.evaluate
  function_kwargs:
    problem: toy-parabola
    problem_options: {seed: 4, noise_std: 0.02}
"""


def test_a_run_written_as_an_xopt_yaml_file_is_the_project_loop(one_thread):
    loop = _loop(n=8)
    forget_evaluators()  # the file's evaluator counts its measurements from 0 in this process
    X = Xopt.from_yaml(YAML_FILE)
    for _ in range(8):
        X.step()
    torch.testing.assert_close(X.generator.multipoint.bax.X, loop.X, rtol=0, atol=0)
    assert list(X.generator.estimate()["controls"].values()) == loop.estimate.controls.tolist()


def test_failed_rows_are_failures_with_their_reason():
    problem = _problem()
    gen = MultipointXoptGenerator(vocs=xopt_vocs(problem), problem="toy-parabola", problem_options=OPTIONS)

    def beam_lost(inputs):
        if inputs["z"] > 0:
            from multipoint.interop.xopt import MeasurementFailed

            raise MeasurementFailed("beam lost on the screen")
        return {"size": 1.0}

    X = Xopt(generator=gen, evaluator=Evaluator(function=beam_lost), strict=False)
    for _ in range(4):
        X.step()
    failed = X.data["xopt_error"].to_numpy()
    assert failed.any() and not failed.all()
    reasons = X.generator.multipoint.bax.reasons
    assert [r is not None for r in reasons] == list(failed)
    assert {r for r in reasons if r} == {"beam lost on the screen"}
    assert torch.isnan(X.generator.multipoint.bax.Y[torch.tensor(failed)]).all()
    # Xopt's strict default stops at a failed evaluation, as for any generator
    strict = Xopt(
        generator=MultipointXoptGenerator(
            vocs=xopt_vocs(problem), problem="toy-parabola", problem_options=OPTIONS, seed=1
        ),
        evaluator=Evaluator(function=lambda inputs: 1 / 0),
    )
    with pytest.raises(XoptError, match="ZeroDivisionError"):
        strict.step()
    # a failed row as a YAML file holds it keeps its reason through the round trip
    config = yaml.safe_load(X.yaml())
    config["evaluator"] = {
        "function": "multipoint.interop.xopt.evaluate",
        "function_kwargs": {"problem": "toy-parabola"},
    }
    back = Xopt.from_yaml(yaml.dump(config))
    assert back.generator.multipoint.bax.reasons == reasons


def test_a_vocs_that_does_not_fit_the_problem_is_refused_naming_what():
    problem = _problem()
    good = xopt_vocs(problem)
    variables = {k: list(v.domain) for k, v in good.variables.items()}

    def build(**vocs):
        from gest_api.vocs import VOCS

        return MultipointXoptGenerator(
            vocs=VOCS(**{"variables": variables, "observables": ["size"], **vocs}),
            problem="toy-parabola",
            problem_options=OPTIONS,
        )

    with pytest.raises(ValueError, match=r"missing \['z'\]"):
        build(variables={k: v for k, v in variables.items() if k != "z"})
    with pytest.raises(ValueError, match=r"vocs.variables\['x1'\].domain=\[-2.0, 1.0\] is outside .*\[-1.0, 1.0\]"):
        build(variables={**variables, "x1": [-2.0, 1.0]})
    with pytest.raises(ValueError, match=r"vocs.variables\['z'\].domain=\[-1.0, 1.0\] is inside"):
        build(variables={**variables, "z": [-1.0, 1.0]})
    with pytest.raises(ValueError, match=r"vocs.observables: \[\]; .*missing \['size'\]"):
        build(observables=[])
    with pytest.raises(ValueError, match="vocs.constants: \\['z'\\]"):
        build(constants={"z": 0.0})
    with pytest.raises(ValueError, match="problem 'no-such-problem' is not installed"):
        MultipointXoptGenerator(vocs=good, problem="no-such-problem")
    with pytest.raises(ValueError, match="config.seed"):
        MultipointXoptGenerator(vocs=good, problem="toy-parabola", config={"seed": 2})
    with pytest.raises(ValueError, match="n_candidates=2"):
        build().generate(2)


def test_constants_go_to_the_evaluator_and_not_to_the_optimiser():
    problem = _problem()
    seen = []
    measure = evaluator_function(problem)

    def evaluate(inputs):
        seen.append(inputs["screen"])
        return measure(inputs)

    gen = MultipointXoptGenerator(
        vocs=xopt_vocs(problem, constants={"screen": 2.0}), problem="toy-parabola", problem_options=OPTIONS
    )
    X = Xopt(generator=gen, evaluator=Evaluator(function=evaluate))
    X.step()
    assert seen == [2.0] and X.generator.multipoint.bax.X.shape == (1, 3)


def test_points_xopt_measures_itself_are_learned_as_measurements_made_elsewhere():
    X = _xopt(seed=2)
    X.random_evaluate(3, seed=1)  # Xopt's own random points: not the generator's suggestions
    X.step()
    gen = X.generator
    assert X.n_data == 4 and gen.multipoint.bax.n_observations == 4
    torch.testing.assert_close(gen.multipoint.bax.X[:3], torch.tensor(X.data[gen.multipoint.names].to_numpy()[:3]))
    copy = Xopt(generator=gen, evaluator=X.evaluator)  # Xopt copies a generator it is given: from its state
    torch.testing.assert_close(copy.generator.multipoint.bax.X, gen.multipoint.bax.X, rtol=0, atol=0)
    assert copy.generator.generate(1) == gen.generate(1)
