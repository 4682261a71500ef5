"""The gradient-free trust-region refinement (multipoint.common.optim.quadratic_search) against closed forms."""

import math

import torch

from multipoint.common.optim import quadratic_search, stencil_offsets


def test_stencil_determines_a_quadratic():
    for p in (1, 2, 3, 6):
        E = stencil_offsets(p)
        assert E.shape == (2 * p + p * (p - 1) // 2, p)
        assert torch.unique(E, dim=0).shape[0] == E.shape[0]  # no point twice


def test_exact_quadratic_is_solved_in_one_iteration():
    # f(u) = (u - c)' A (u - c) with A positive definite: the quadratic model is exact, one Newton step lands on c
    gen = torch.Generator().manual_seed(0)
    B, k, p = 5, 3, 3
    c = 0.3 + 0.4 * torch.rand(B, 1, p, generator=gen, dtype=torch.float64)
    L = torch.randn(B, 1, p, p, generator=gen, dtype=torch.float64)
    A = L @ L.transpose(-1, -2) + 0.5 * torch.eye(p, dtype=torch.float64)

    def f(u):  # (B, N, p) -> (B, N)
        d = (u - c).unsqueeze(-1)
        return (d.transpose(-1, -2) @ A @ d)[..., 0, 0]

    u0 = (c + 0.1 * torch.randn(B, k, p, generator=gen, dtype=torch.float64)).clamp(0, 1)
    u, v = quadratic_search(f, u0, f(u0), iterations=1, radius=0.05, max_step=0.5)
    torch.testing.assert_close(u, c.expand(B, k, p), atol=1e-6, rtol=0)
    assert (v < 1e-10).all()


def test_smooth_nonquadratic_minimum_and_never_worse_than_the_start():
    # a Rosenbrock valley scaled into the unit cube, minimum at (0.6, 0.6); and a start that is already best
    def f(u):
        x, y = 5 * u[..., 0] - 2, 5 * u[..., 1] - 2
        return (1 - x) ** 2 + 10 * (y - x * x) ** 2

    u0 = torch.tensor([[[0.45, 0.5], [0.7, 0.7], [0.6, 0.6]]], dtype=torch.float64)
    v0 = f(u0)
    u, v = quadratic_search(f, u0, v0, iterations=25)
    assert (v <= v0).all()
    torch.testing.assert_close(u[0, :2], torch.full((2, 2), 0.6, dtype=torch.float64), atol=2e-3, rtol=0)
    torch.testing.assert_close(u[0, 2], u0[0, 2])  # the exact minimiser stays where it is


def test_bounds_and_failed_points():
    # minimum outside the cube at u = 1.3: the result sits on the face u = 1; a failed half-space (NaN for
    # u_2 > 0.8) is never returned and leaves the model of the other points usable
    def f(u):
        v = ((u - torch.tensor([1.3, 0.5], dtype=u.dtype)) ** 2).sum(-1)
        return torch.where(u[..., 1] > 0.8, torch.full_like(v, math.nan), v)

    u0 = torch.tensor([[0.5, 0.78], [0.2, 0.3]], dtype=torch.float64)
    u, v = quadratic_search(f, u0, f(u0), iterations=10)
    assert ((u >= 0) & (u <= 1)).all()
    assert torch.isfinite(v).all() and (u[:, 1] <= 0.8).all()
    torch.testing.assert_close(u[:, 0], torch.ones(2, dtype=torch.float64), atol=1e-9, rtol=0)
    torch.testing.assert_close(u[:, 1], torch.full((2,), 0.5, dtype=torch.float64), atol=1e-3, rtol=0)


def test_every_start_failed_stays_failed():
    u0 = torch.rand(4, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    u, v = quadratic_search(
        lambda u: torch.full(u.shape[:-1], math.nan, dtype=u.dtype),
        u0,
        torch.full((4,), math.inf, dtype=torch.float64),
        iterations=3,
    )
    assert torch.isinf(v).all()
    torch.testing.assert_close(u, u0)


def test_auto_is_quadratic_in_few_variables_and_adam_beyond():
    from multipoint.common.optim import QUADRATIC_MAX_DIM, resolved_method

    assert resolved_method("auto", QUADRATIC_MAX_DIM) == "quadratic"
    assert resolved_method("auto", QUADRATIC_MAX_DIM + 1) == "adam"
    assert resolved_method("adam", 1) == "adam" and resolved_method("quadratic", 10) == "quadratic"


def test_max_step_bounds_how_far_a_start_travels():
    """On a plane falling towards a corner, each round moves a start by at most ``sqrt(2) max_step`` (its step,
    at most ``max_step``, or a stencil point: the radius never exceeds ``max_step`` and the stencil's cross
    points lie at sqrt(2) radii), so ``iterations sqrt(2) max_step`` bounds the distance travelled; with the
    default 0.25 the same rounds reach the face u_1 = 1. ``refine`` passes the config's field on."""
    from multipoint.common.optim import refine
    from multipoint.contract.virtual import MinimiserConfig

    def f(u):
        return -(u * torch.tensor([1.0, 0.5, 0.25], dtype=u.dtype)).sum(-1)

    u0 = torch.full((1, 2, 3), 0.5, dtype=torch.float64)
    for max_step in (0.02, 0.05):
        u, v = quadratic_search(f, u0, f(u0), iterations=4, radius=0.01, max_step=max_step)
        assert float((u - u0).norm(dim=-1).max()) <= 4 * math.sqrt(2) * max_step + 1e-12
        assert (v < f(u0)).all()  # it still goes downhill
    far, _ = quadratic_search(f, u0, f(u0), iterations=4)
    torch.testing.assert_close(far[0, :, 0], torch.ones(2, dtype=torch.float64))  # the default reaches u_1 = 1
    near = refine(f, u0, f(u0), 3, MinimiserConfig(method="quadratic", max_step=0.05, radius=0.01))
    assert near is not None and float((near[0] - u0).norm(dim=-1).max()) <= 4 * math.sqrt(2) * 0.05 + 1e-12
