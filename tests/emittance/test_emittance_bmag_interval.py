"""bmag's unified interval: the coverage of the construction on its own model, by Monte Carlo (the oracle is
the definition: P(lo <= D <= hi) = 0.683 for every true D >= 0, the bound included), its limits and bad input."""

import numpy as np
import pytest
from multipoint_emittance.bmag_interval import bmag_interval, distance_interval


@pytest.mark.parametrize("nu", [0.0, 0.01, 0.3, 1.0, 2.5, 6.5, 7.5, 20.0])
def test_coverage_of_the_folded_normal_is_68_percent_everywhere(nu):
    rng = np.random.default_rng(int(nu * 100))
    sd = 0.37  # any scale: the construction depends on D / sigma_D only
    d = np.abs(nu * sd + sd * rng.standard_normal(200_000))
    lo, hi = distance_interval(d, sd)
    cover = ((lo <= nu * sd) & (nu * sd <= hi)).mean()
    assert abs(cover - 0.6827) < 0.005, cover  # 0.001 is the Monte Carlo's standard error
    assert (lo >= 0).all() and (lo <= hi).all()


def test_far_from_the_bound_it_is_plus_minus_one_sigma():
    lo, hi = distance_interval(np.array([5.0, 30.0]), np.array([1.0, 2.0]))
    assert lo == pytest.approx([4.0, 28.0], abs=0.02) and hi == pytest.approx([6.0, 32.0], abs=0.02)


def test_near_the_bound_the_interval_starts_at_1_and_maps_through_cosh():
    # an observation half a sigma from the match: the interval is [0, 1.26 sigma] in D, [1, cosh] in bmag
    sd = 0.2
    b = np.cosh(0.5 * sd)
    err = sd * np.sinh(0.5 * sd)  # the linearised error of bmag = cosh(D) when D has error sd
    lo, hi = bmag_interval(b, err)
    assert lo == pytest.approx(1.0) and hi == pytest.approx(np.cosh(1.265 * sd), rel=1e-3)


def test_nan_in_nan_out_and_no_error_gives_a_point():
    lo, hi = bmag_interval(np.array([np.nan, 1.3, 1.3]), np.array([0.1, np.nan, 0.0]))
    assert np.isnan(lo[:2]).all() and np.isnan(hi[:2]).all()
    assert lo[2] == pytest.approx(1.3) and hi[2] == pytest.approx(1.3)
