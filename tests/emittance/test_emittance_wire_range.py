"""``emittance-lcls-sim-wire``: the simulated LCLS injector with the wire's measurable range set."""

import pytest
import torch

from multipoint.contract.registry import make_problem


def test_a_quarter_of_the_papers_box_is_unmeasurable_and_only_the_range_changed():
    problem = make_problem("emittance-lcls-sim-wire", relative_noise=0.0)
    plain = make_problem("emittance-lcls-sim", relative_noise=0.0)
    assert problem.domain.describe() == plain.domain.describe()  # the paper's box, the same scan
    lo, hi = problem.domain.control_bounds
    assert lo.tolist() == [0.46, -0.02, -0.02] and hi.tolist() == [0.485, 0.02, 0.02]
    X = problem.domain.sobol(4096, seed=0)
    res = problem.measure(X, problem.own_context)
    failed = ~torch.isfinite(res.values).all(-1)
    share = float(failed.double().mean())
    assert 0.20 <= share <= 0.30, share
    # the oracle: the same physics' noise-free sizes against the wire's range
    c, z = problem.domain.split(X)
    sizes = plain.source.true_sizes(c, z[:, 0])
    assert torch.equal(failed, (sizes > 2.8e-4).any(-1) | (sizes < 5e-6).any(-1))
    assert all(("outside the wire" in r) == bool(f) for r, f in zip((r or "" for r in res.reasons), failed))
    # the plain problem measures all of it, and the known optimum's scan stays mostly measurable
    assert bool(torch.isfinite(plain.measure(X, plain.own_context).values).all())
    scan = problem.domain.join(
        problem.optimum.controls.expand(101, 3), torch.linspace(-8, 2, 101, dtype=torch.float64)[:, None]
    )
    assert float(torch.isfinite(problem.measure(scan, problem.own_context).values).all(-1).double().mean()) > 0.8


def test_the_range_is_an_option():
    with pytest.raises(ValueError, match="max_sigma_m"):
        make_problem("emittance-lcls-sim-wire", max_sigma_m=-1.0)
