"""End to end: a seeded Multipoint-BAX run on an emittance problem with a known optimum."""

import pytest

bax_mod = pytest.importorskip("multipoint.optimiser.bax")

from multipoint_emittance.analytic import AnalyticBeam  # noqa: E402
from multipoint_emittance.problem import make_emittance_problem  # noqa: E402
from multipoint_emittance.virtual_emittance import VirtualScanConfig  # noqa: E402

from multipoint.contract.domain import control  # noqa: E402
from multipoint.contract.virtual import MinimiserConfig  # noqa: E402
from multipoint.model.observable import ModelConfig  # noqa: E402
from multipoint.optimiser.acquisition import AcquisitionConfig  # noqa: E402


def test_bax_finds_the_emittance_optimum_within_5_percent(ws02, one_thread):
    # analytic beam: the emittance is minimal at u = 0.6 and the waists move with u (3% size noise). One seeded
    # run: with this setup 10 of the noise seeds 0-11 end within 5% after 24 measurements (0: 1.08, 2: 1.53),
    # the noise drawn from each measurement's context since 2026-12-18 (before: 5 of seeds 0-7, from the
    # source's own generator)
    src = AnalyticBeam(
        ws02.optics(),
        control_names=("u",),
        centre=(0.6,),
        width=(1.0,),
        growth=((1.0,), (1.0,)),
        beta_slope=((0.1,), (0.1,)),
        alpha_slope=((0.5,), (0.5,)),
        noise=0.03,
        seed=1,
    )
    problem = make_emittance_problem(
        ws02,
        src,
        controls=[control("u", -2, 2)],
        virtual=VirtualScanConfig(n_initial=8, n_final=8),
        minimiser=MinimiserConfig(n_candidates=32, n_starts=2, steps=5),
    )
    config = bax_mod.BAXConfig(
        n_initial=8,
        n_samples=8,
        n_features=256,
        seed=0,
        model=ModelConfig(fit_maxiter=50),
        acquisition=AcquisitionConfig(n_candidates=128, n_starts=2, steps=5),
    )
    bax = bax_mod.MultipointBAX.for_problem(problem, config)
    bax.run(problem, 24, estimate_every=100)
    est = bax.estimate()
    true = float(problem.true_objective(est.controls.reshape(1, -1)))
    assert true <= 1.05 * problem.optimum.value, (est.controls, true / problem.optimum.value)
    # 24 single beam sizes: fewer than two adaptive scans of a black-box optimiser
    assert bax.n_observations == 24
