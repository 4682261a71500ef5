"""A Badger environment as a problem's machine, and Multipoint-BAX run as a Badger routine (badger-opt 1.6).

Skipped where badger-opt is not installed (its PyQt5 makes it about 225 MB: not in CI's extras). The
environment is a user's: a small Badger ``Environment`` plugin written by the test into a Badger plugin root,
a beamline whose beam size is toy-parabola's noise-free observable. Oracles: toy-parabola's closed-form size;
the project's own loop on the same problem and seed (Badger's loop must measure the same points).
"""

from __future__ import annotations

import math
import sys
import textwrap

import pytest
import torch

pytest.importorskip("badger", reason="badger-opt not installed (pip install -e '.[badger]')")
pytest.importorskip("xopt", reason="xopt not installed (pip install -e '.[xopt]')")

from multipoint.contract.registry import make_problem  # noqa: E402
from multipoint.optimiser.acquisition import AcquisitionConfig  # noqa: E402
from multipoint.optimiser.bax import BAXConfig, MultipointBAX  # noqa: E402

PLUGIN = "parabola_line"
PLUGIN_SOURCE = '''
"""A beamline whose beam size on a screen at z is toy-parabola's noise-free size; q9 is an unrelated magnet."""

import math

import torch
from badger import environment

from multipoint.contract.registry import make_problem

TOY = make_problem("toy-parabola", noise_std=0.0)


class Environment(environment.Environment):
    name = "parabola_line"
    variables = {"x1": [-1.0, 1.0], "x2": [-1.0, 1.0], "z": [-3.0, 3.0], "q9": [0.0, 5.0]}
    observables = ["size", "charge"]
    lost_above: float = 10.0  # the screen loses the beam for z above this (no size)

    def model_post_init(self, context):
        self._state = {"x1": 0.0, "x2": 0.0, "z": 0.0, "q9": 1.0}

    def get_variables(self, variable_names):
        return {n: self._state[n] for n in variable_names}

    def set_variables(self, variable_inputs):
        self._state.update(variable_inputs)

    def get_observables(self, observable_names):
        p = torch.tensor([[self._state[n] for n in ("x1", "x2", "z")]], dtype=torch.float64)
        size = float(TOY.exact_size(p)[0, 0]) if self._state["z"] <= self.lost_above else math.nan
        out = {"size": size, "charge": 1.0}
        return {n: out[n] for n in observable_names}
'''
REDUCER = "multipoint_toys.parabola:parabola_invariant"
CONFIG = dict(n_initial=6, n_samples=8, n_features=256, acquisition=dict(n_candidates=128, n_starts=2, steps=5))


@pytest.fixture(scope="module")
def badger_root(tmp_path_factory):
    """A Badger plugin root with the test's environment plugin; Badger reads it from its config file at import."""
    home = tmp_path_factory.mktemp("badger_home")
    root = home / "plugins"
    (root / "environments" / PLUGIN).mkdir(parents=True)
    (root / "environments" / PLUGIN / "__init__.py").write_text(textwrap.dedent(PLUGIN_SOURCE))
    (root / "environments" / PLUGIN / "configs.yaml").write_text(f"name: {PLUGIN}\nversion: '0.1'\n")
    (home / ".config").mkdir()
    (home / ".config" / "config.yaml").write_text(f"BADGER_PLUGIN_ROOT: {root}\n")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HOME", str(home))
        mp.setenv("QT_QPA_PLATFORM", "offscreen")
        if "badger.factory" in sys.modules:
            pytest.skip("badger.factory was imported before this module set its plugin root")
        import badger.factory  # noqa: F401  (reads the plugin root now)
        import badger.routine  # noqa: F401
    return root


@pytest.fixture
def env_class(badger_root):
    from badger.factory import get_env

    cls, _ = get_env(PLUGIN)
    return cls


def _problem(env):
    from multipoint.interop.badger import EnvironmentProblem

    return EnvironmentProblem(env, ["x1", "x2"], ["z"], ["size"], REDUCER, points_per_dim=13)


def test_the_environment_is_the_problems_machine(env_class):
    problem = _problem(env_class())
    toy = make_problem("toy-parabola", noise_std=0.0)
    assert problem.domain.describe() == toy.domain.describe()  # the environment's bounds, controls then z
    X = toy.domain.sobol(5, seed=1)
    torch.testing.assert_close(problem.measure(X).values, toy.exact_size(X), rtol=0, atol=0)
    lossy = _problem(env_class(lost_above=0.0))
    res = lossy.measure(torch.tensor([[0.1, 0.2, -1.0], [0.1, 0.2, 1.0]], dtype=torch.float64))
    assert res.reasons == [None, "not measured: size=nan"] and math.isnan(res.values[1, 0])


def test_names_and_bounds_the_environment_does_not_have_are_refused(env_class):
    from multipoint.interop.badger import EnvironmentProblem

    env = env_class()
    with pytest.raises(ValueError, match=r"unknown: \['q7'\]"):
        EnvironmentProblem(env, ["x1", "q7"], ["z"], ["size"], REDUCER)
    with pytest.raises(ValueError, match=r"observables=\['emittance'\].*\['size', 'charge'\]"):
        EnvironmentProblem(env, ["x1"], ["z"], ["emittance"], REDUCER)
    with pytest.raises(ValueError, match=r"bounds\['z'\]=\[-4.0, 3.0\].*\[-3.0, 3.0\]"):
        EnvironmentProblem(env, ["x1"], ["z"], ["size"], REDUCER, bounds={"z": [-4.0, 3.0]})


def test_a_routine_run_through_badgers_loop_is_the_project_loop(env_class, one_thread):
    from multipoint.interop.badger import make_routine, run_routine
    from multipoint.interop.xopt import MultipointXoptGenerator, xopt_vocs

    options = dict(
        environment=PLUGIN,
        controls=["x1", "x2"],
        measurements=["z"],
        observables=["size"],
        reducer=REDUCER,
        points_per_dim=13,
    )
    problem = _problem(env_class())
    config = BAXConfig(seed=3, **{**CONFIG, "acquisition": AcquisitionConfig(**CONFIG["acquisition"])})
    loop = MultipointBAX.for_problem(problem, config).run(problem, 8)
    gen = MultipointXoptGenerator(
        vocs=xopt_vocs(problem),
        problem="multipoint.interop.badger:make_problem",
        problem_options=options,
        seed=3,
        config=CONFIG,
    )
    routine = run_routine(make_routine(env_class(), gen), 8)
    assert routine.n_data == 8
    torch.testing.assert_close(routine.generator.multipoint.bax.X, loop.X, rtol=0, atol=0)
    assert list(routine.generator.estimate()["controls"].values()) == loop.estimate.controls.tolist()


def test_a_routine_yaml_names_the_generator_and_the_environment_plugin(badger_root, one_thread):
    from badger.routine import Routine

    from multipoint.interop.badger import run_routine

    text = f"""
name: multipoint-scan
environment:
  name: {PLUGIN}
generator:
  name: multipoint_bax
  problem: "multipoint.interop.badger:make_problem"
  problem_options:
    environment: {PLUGIN}
    controls: [x1, x2]
    measurements: [z]
    observables: [size]
    reducer: "{REDUCER}"
    points_per_dim: 13
  seed: 3
  config: {{n_initial: 4, n_samples: 8, n_features: 256, acquisition: {{n_candidates: 64, n_starts: 2, steps: 3}}}}
vocs:
  variables: {{x1: [-1.0, 1.0], x2: [-1.0, 1.0], z: [-3.0, 3.0]}}
  observables: [size]
initial_points: {{}}
"""
    import pandas as pd

    import multipoint.interop.xopt  # noqa: F401  (registers multipoint_bax where Badger looks generators up)

    routine = Routine.from_yaml(text)
    routine.initial_points = pd.DataFrame()
    run_routine(routine, 5)
    assert routine.n_data == 5 and routine.generator.estimate()["n_measurements"] == 5
    again = Routine.from_yaml(routine.yaml())  # Badger's own dump, read back: the same measurements
    torch.testing.assert_close(again.generator.multipoint.bax.X, routine.generator.multipoint.bax.X, rtol=0, atol=0)
