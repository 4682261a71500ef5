"""Virtual objectives: shape validation, the scan objective on exact functions, the batched minimiser."""

import pytest
import torch

from multipoint import (
    Execution,
    ExecutionShapeError,
    JointDomain,
    MinimiserConfig,
    ScanObjective,
    control,
    measurement,
    minimise_batched,
)


@pytest.fixture
def domain():
    return JointDomain(
        [control("a", -1.0, 1.0), control("b", -1.0, 1.0), control("c", -1.0, 1.0), measurement("q", -2.0, 2.0)]
    )


def test_execution_shapes_are_validated(domain):
    S, N = 3, 11
    ok = Execution(torch.zeros(S, 3), torch.zeros(S), torch.zeros(S, N, 4), torch.zeros(S, N, 2))
    ok.validate(S, domain, 2)
    # the peers' defect: inputs (3, 11, 3) with outputs (1, 11, 6) went through silently
    bad = Execution(torch.zeros(S, 3), torch.zeros(S), torch.zeros(S, N, 4), torch.zeros(1, N, 6))
    with pytest.raises(ExecutionShapeError, match=r"path_y: shape \(1, 11, 6\), expected \(3, 11, 2\)"):
        bad.validate(S, domain, 2)
    with pytest.raises(ExecutionShapeError, match=r"path_x: shape \(3, 11, 3\)"):
        Execution(torch.zeros(S, 3), torch.zeros(S), torch.zeros(S, N, 3), torch.zeros(S, N, 2)).validate(S, domain, 2)
    with pytest.raises(ExecutionShapeError, match=r"best_controls: shape \(1, 3\)"):
        Execution(torch.zeros(1, 3), torch.zeros(S), torch.zeros(S, N, 4), torch.zeros(S, N, 2)).validate(S, domain, 2)
    with pytest.raises(ExecutionShapeError, match=r"best_values: shape \(3, 1\)"):
        Execution(torch.zeros(S, 3), torch.zeros(S, 1), torch.zeros(S, N, 4), torch.zeros(S, N, 2)).validate(
            S, domain, 2
        )


class ShiftedBowls:
    """S exact functions: observable (q - q0)^2 + |x - x_s|^2, a different control optimum x_s per member."""

    def __init__(self, centres):
        self.centres = centres  # (S, 3)
        self.n_samples = centres.shape[0]

    def __call__(self, X):
        x, q = X[..., :3], X[..., 3]
        q0 = 0.5 * x[..., 0]
        return ((q - q0) ** 2 + ((x - self.centres[:, None, :]) ** 2).sum(-1)).unsqueeze(-1)


def min_over_scan(settings, obs):
    return obs[..., 0].min(-1).values


def test_scan_objective_minimises_each_member_separately(domain):
    centres = torch.tensor([[0.5, -0.2, 0.1], [-0.6, 0.4, 0.0], [0.2, 0.2, -0.7]], dtype=torch.float64)
    f = ShiftedBowls(centres)
    vo = ScanObjective(
        domain,
        min_over_scan,
        points_per_dim=41,
        minimiser=MinimiserConfig(n_candidates=256, n_starts=4, steps=60, lr=0.03),
    )
    ex = vo.execute(f, domain, seed=0)
    # each member's own optimum: no mixing of samples
    torch.testing.assert_close(ex.best_controls, centres, atol=0.03, rtol=0)
    assert ex.path_x.shape == (3, 41, 4) and ex.path_y.shape == (3, 41, 1)
    # the path is the scan at each member's best controls, with that member's values
    torch.testing.assert_close(ex.path_x[:, :, :3], ex.best_controls[:, None, :].expand(3, 41, 3))
    torch.testing.assert_close(ex.path_y, f(ex.path_x))
    # evaluate: the objective of given controls on every member, shared or per member
    vals = vo.evaluate(f, centres)  # (C=3, dc) shared -> (S, C)
    assert vals.shape == (3, 3)
    # at its own optimum a member scores the grid error only: (distance of q0 = 0.5 a to the nearest of 41 points)^2
    assert torch.all(vals.diagonal() <= 0.05**2 + 1e-12)


def test_minimiser_refines_beyond_the_candidates(domain):
    target = torch.tensor([[0.123, -0.456, 0.789], [-0.9, 0.05, 0.3]], dtype=torch.float64)

    def obj(c):  # (S or 1, C, 3) -> (S, C), a smooth bowl per sample
        return ((c - target[:, None, :]) ** 2).sum(-1)

    coarse, _ = minimise_batched(obj, 2, domain, MinimiserConfig(n_candidates=16, iterations=0), seed=0)
    adam, val_adam = minimise_batched(
        obj, 2, domain, MinimiserConfig(n_candidates=16, method="adam", steps=150, lr=0.02), seed=0
    )
    quad, val_quad = minimise_batched(obj, 2, domain, MinimiserConfig(n_candidates=16, iterations=6), seed=0)
    for fine, val in ((adam, val_adam), (quad, val_quad)):
        assert (fine - target).abs().max() < 0.01 < (coarse - target).abs().max()
        assert (val < 1e-4).all()
    assert (quad - target).abs().max() < 1e-6  # a bowl is its own quadratic model: exact after a few steps


def test_minimiser_takes_candidate_values_the_caller_has(domain):
    target = torch.tensor([[0.123, -0.456, 0.789], [-0.9, 0.05, 0.3]], dtype=torch.float64)
    calls = []

    def obj(c):
        calls.append(tuple(c.shape))
        return ((c - target[:, None, :]) ** 2).sum(-1)

    cfg = MinimiserConfig(n_candidates=16, steps=20)
    own = minimise_batched(obj, 2, domain, cfg, seed=3)
    n_own = len(calls)
    given = obj(domain.sobol_controls(16, seed=3)[None])
    calls.clear()
    reused = minimise_batched(obj, 2, domain, cfg, seed=3, candidate_values=given)
    torch.testing.assert_close(reused, own, rtol=0, atol=0)  # the same search
    assert len(calls) == n_own - 1 and (1, 16, 3) not in calls  # without evaluating the candidates again
    with pytest.raises(ExecutionShapeError):
        minimise_batched(obj, 2, domain, cfg, seed=3, candidate_values=given[:, :8])


def test_minimiser_handles_failures(domain):
    def obj(c):  # fails (NaN) in half of the box; the best valid value is at a = 0 boundary of that half
        v = ((c - 0.5) ** 2).sum(-1)
        return torch.where(c[..., 0] < 0, v, torch.full_like(v, float("nan"))).expand(2, -1)

    x, v = minimise_batched(obj, 2, domain, MinimiserConfig(n_candidates=64, steps=30), seed=1)
    assert torch.isfinite(v).all() and (x[:, 0] < 0).all()

    def never(c):
        return torch.full(c.shape[:-1], float("nan"), dtype=torch.float64).expand(2, -1)

    _, v = minimise_batched(never, 2, domain, MinimiserConfig(n_candidates=8, steps=3))
    assert torch.isnan(v).all()


def test_the_estimate_reuses_the_steps_candidate_values_and_gets_what_it_would_compute(one_thread):
    """The step's execute and the estimate after it evaluate the same candidates on the same samples: the
    second evaluation is the first's values (kept by the objective); the oracle is the estimate computed with
    nothing kept."""
    from multipoint.contract.registry import make_problem
    from multipoint.optimiser.bax import BAXConfig, MultipointBAX

    problem = make_problem("toy-parabola", n_controls=2, seed=2)
    bax = MultipointBAX.for_problem(problem, BAXConfig(seed=2, n_initial=4, n_samples=4, n_features=64))
    X = problem.domain.sobol(10, seed=1)
    bax.observe(X, problem.measure(X).values)
    bax.suggest()
    vo = bax.virtual_objective
    kept = vo._shared_memo
    assert kept[0] is bax.samples  # the step's samples and candidates
    shared = bax.estimate()
    vo._shared_memo = None  # nothing kept: the estimate evaluates its candidates itself
    fresh = bax.estimate()
    torch.testing.assert_close(shared.argmin, fresh.argmin, rtol=0, atol=0)
    assert shared.objective_mean == fresh.objective_mean
    # other controls, or other samples, are evaluated anew
    other = problem.domain.sobol_controls(8, seed=9).unsqueeze(0)
    with torch.no_grad():
        torch.testing.assert_close(
            vo.evaluate(bax.samples, other), vo.scan(bax.samples, other).values, equal_nan=True
        )  # NaN: the scan's fit fails there
