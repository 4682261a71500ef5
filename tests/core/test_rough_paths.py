"""Execution paths from a rougher model (``BAXConfig.rough_paths``), against independent oracles.

- the extra paths are the virtual objective's minimisers on samples of the model with its control lengthscales
  scaled, drawn with their own stream: executing the objective on those samples alone gives the same minimisers;
- the model's own samples, paths and the estimate are those of a run without them (same data, same seeds).
"""

import pytest
import torch
from test_estimate_spread import Smooth, fitted

from multipoint.common.seeding import SeedStream, step_seed
from multipoint.model.samples import PathwiseSamples
from multipoint.optimiser.bax import BAXConfig


def _suggested(rough_paths):
    problem = Smooth(1.0, 0.3)
    config = BAXConfig(
        n_initial=5, n_samples=8, n_features=256, seed=2, rough_paths=rough_paths, model={"noise": "fixed"}
    )
    bax = fitted(problem, 20, seed=2, config=config)
    bax.suggest()
    return problem, bax


def test_the_extra_paths_are_the_minimisers_of_the_rougher_models_samples():
    problem, bax = _suggested(4)
    ex = bax.last_step.execution
    assert ex.best_controls.shape[0] == 12 and bax.last_step.n_samples == 12
    rough = PathwiseSamples(
        bax.model.with_scaled_lengthscales(bax.config.rough_paths_factor),
        4,
        256,
        seed=step_seed(2, 20, SeedStream.ROUGH_PATH_SAMPLES),
        grid_precision=bax.config.grid_precision,
    )
    alone = problem.virtual_objective.execute(rough, bax.domain, seed=step_seed(2, 20, SeedStream.VIRTUAL_CANDIDATES))
    torch.testing.assert_close(ex.best_controls[8:], alone.best_controls, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(ex.best_values[8:], alone.best_values, rtol=1e-9, atol=1e-9)


def test_the_models_own_paths_and_the_estimate_are_unchanged():
    _, with_rough = _suggested(4)
    _, without = _suggested(0)
    a, b = with_rough.last_step.execution, without.last_step.execution
    torch.testing.assert_close(a.best_controls[:8], b.best_controls, rtol=1e-9, atol=1e-9)
    ea, eb = with_rough.estimate(), without.estimate()
    assert torch.equal(ea.controls, eb.controls) and ea.objective_mean == eb.objective_mean


@pytest.mark.parametrize("factor", [0.0, 1.0, 1.5])
def test_a_rough_paths_factor_outside_zero_one_is_refused(factor):
    with pytest.raises(ValueError, match="rough_paths_factor"):
        BAXConfig(rough_paths_factor=factor)
