"""``toy-peak``: the maximum over a sweep against its closed form, and its known optimum."""

import pytest
import torch

from multipoint.contract.registry import make_problem


class Exact:
    """The problem's noise-free signal as a one-member function batch: (1, n, d) -> (1, n, 1)."""

    n_samples = 1

    def __init__(self, problem):
        self.problem = problem

    def __call__(self, X):
        return self.problem.exact_signal(X.reshape(-1, X.shape[-1])).reshape(*X.shape[:-1], 1)


@pytest.fixture(scope="module")
def problem():
    return make_problem("toy-peak", noise_std=0.0)


def test_the_virtual_objective_on_the_exact_signal_is_the_closed_form(problem):
    controls = problem.domain.sobol_controls(200, seed=1)  # (200, 2)
    got = problem.virtual_objective.evaluate(Exact(problem), controls)[0]
    # independent oracle: the largest of the exact readings at the 25 sweep settings, one by one
    brute = torch.stack(
        [
            problem.exact_signal(torch.cat([controls, torch.full((200, 1), float(z))], -1))[:, 0]
            for z in torch.linspace(-3, 3, 25)
        ]
    ).amax(0)
    assert torch.allclose(got, brute, rtol=0, atol=1e-12)
    assert torch.allclose(problem.true_objective(controls), brute, rtol=0, atol=1e-12)


def test_the_optimum_is_the_closed_form_one(problem):
    assert float(problem.true_objective(problem.x_star.reshape(1, 2))[0]) == pytest.approx(1.2, abs=1e-12)
    assert problem.optimum.value == pytest.approx(1.2) and torch.equal(problem.optimum.controls, problem.x_star)
    # a dense grid of controls (x* on it): nothing is lower, the grid's minimum is x*, low values lie around it
    g = torch.linspace(-1, 1, 201, dtype=torch.float64)
    grid = torch.cartesian_prod(g, g)
    values = problem.true_objective(grid)
    assert float(values.min()) >= 1.2 - 1e-12
    assert torch.allclose(grid[values.argmin()], problem.x_star, atol=1e-12)
    near = grid[values < 1.25]
    assert float((near - problem.x_star).norm(dim=-1).max()) < 0.35
    # the continuous maximum over z (a fine sweep) is never below the sweep's, and equal at x*
    fine = problem.exact_signal(
        torch.cat([problem.x_star.expand(6001, 2), torch.linspace(-3, 3, 6001, dtype=torch.float64)[:, None]], -1)
    )
    assert float(fine.max()) == pytest.approx(1.2, abs=1e-12)


def test_the_line_moves_with_the_controls_and_the_noise_is_the_declared_one():
    clean, noisy = make_problem("toy-peak", noise_std=0.0), make_problem("toy-peak", noise_std=0.05, seed=3)
    _, centre = clean.height_and_centre(torch.tensor([[1.0, -1.0], [-1.0, 1.0]], dtype=torch.float64))
    assert float(centre[0] - centre[1]) == pytest.approx(2 * 0.6 * 1 + 2 * 0.4 * 1)
    X = clean.domain.sobol(4000, seed=2)
    residual = noisy.measure(X).values - clean.measure(X).values
    assert float(residual.std()) == pytest.approx(0.05, rel=0.05)
    assert noisy.capabilities.noise_std.tolist() == [0.05]


def test_bad_options_are_refused_by_name():
    with pytest.raises(ValueError, match="scan_points=20: expected 12 k \\+ 1"):
        make_problem("toy-peak", scan_points=20)
    with pytest.raises(ValueError, match="noise_std"):
        make_problem("toy-peak", noise_std=-1)
