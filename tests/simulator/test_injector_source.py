"""The simulator as a beam-size source: noise, diagnostic range, seeding, configuration errors, optimum."""

from __future__ import annotations

import pytest
import torch
from multipoint_emittance.simulator import LCLS, InjectorConfig, InjectorSimulator, search_optimum, stored_optimum
from multipoint_emittance.source import BeamSizeSource
from pydantic import ValidationError


def _at_optimum(sim: InjectorSimulator, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    c = torch.tensor(sim.optimum.controls, dtype=torch.float64).expand(n, 3)
    return c, torch.linspace(-5.0, -1.0, n, dtype=torch.float64)


def test_is_a_beam_size_source():
    sim = InjectorSimulator("lcls")
    assert isinstance(sim, BeamSizeSource)
    assert sim.control_names == ("SOL1", "CQ1", "SQ1")


@pytest.mark.parametrize("noise", [0.1, 0.3])
def test_relative_gaussian_noise(noise):
    sim = InjectorSimulator("lcls", relative_noise=noise, seed=7)
    c, q = _at_optimum(sim, 4000)
    out = sim.beam_sizes(c, q)
    ratio = out.sigma / sim.true_sizes(c, q)
    ok = torch.isfinite(ratio)
    assert ok.float().mean() > 0.99
    assert ratio[ok].mean().item() == pytest.approx(1.0, abs=0.02)
    assert ratio[ok].std().item() == pytest.approx(noise, rel=0.06)
    torch.testing.assert_close(out.sigma_err[ok], noise * out.sigma[ok])


def test_seeded_and_generator_passed_in():
    c, q = _at_optimum(InjectorSimulator("lcls"), 10)
    a = InjectorSimulator("lcls", seed=3).beam_sizes(c, q).sigma
    b = InjectorSimulator("lcls", seed=3).beam_sizes(c, q).sigma
    torch.testing.assert_close(a, b)
    g1, g2 = torch.Generator().manual_seed(11), torch.Generator().manual_seed(11)
    sim = InjectorSimulator("lcls", seed=0)
    torch.testing.assert_close(sim.beam_sizes(c, q, generator=g1).sigma, sim.beam_sizes(c, q, generator=g2).sigma)
    assert not torch.equal(a, sim.beam_sizes(c, q, generator=torch.Generator().manual_seed(12)).sigma)


def test_noise_free_sizes_match_true_sizes():
    sim = InjectorSimulator("facet2", relative_noise=0.0)
    c, q = _at_optimum(sim, 20)
    torch.testing.assert_close(sim.beam_sizes(c, q).sigma, sim.true_sizes(c, q))


def test_out_of_range_sizes_fail_with_reason():
    diag = LCLS.diagnostic.model_copy(update={"max_sigma_m": 100e-6, "relative_noise": 0.0})
    sim = InjectorSimulator(LCLS.model_copy(update={"diagnostic": diag}))
    c = torch.tensor(stored_optimum("lcls").controls, dtype=torch.float64).expand(3, 3)
    q = torch.tensor([-3.0, -12.0, 8.0], dtype=torch.float64)
    true = sim.true_sizes(c, q)
    out = sim.beam_sizes(c, q)
    for i in range(3):
        big = true[i] > 100e-6
        if big.any():
            assert torch.isnan(out.sigma[i]).all()
            plane = "xy"[int(big.nonzero()[0])]
            assert f"sigma_{plane}=" in out.reasons[i] and "WIRE:IN20:561" in out.reasons[i]
        else:
            assert out.reasons[i] is None and torch.isfinite(out.sigma[i]).all()
    assert any(r is not None for r in out.reasons) and out.reasons[0] is None


def test_bad_input_names_the_field():
    sim = InjectorSimulator("lcls")
    with pytest.raises(ValueError, match=r"controls: shape \(4, 2\)"):
        sim.beam_sizes(torch.zeros(4, 2), torch.zeros(4))
    with pytest.raises(ValueError, match="quad_kg: 3 settings for 4 control rows"):
        sim.beam_sizes(torch.zeros(4, 3), torch.zeros(3))
    with pytest.raises(ValueError, match="machine='sparc'"):
        InjectorSimulator("sparc")
    data = LCLS.model_dump()
    data["bunch"]["n_slices"] = 6
    with pytest.raises(ValidationError, match="n_slices=6"):
        InjectorConfig.model_validate(data)
    data = LCLS.model_dump()
    data["screen_drift"] = 2.0
    with pytest.raises(ValidationError, match="screen_drift"):
        InjectorConfig.model_validate(data)


@pytest.mark.parametrize("machine", ["lcls", "facet2"])
def test_fresh_search_reproduces_stored_optimum(machine):
    sim = InjectorSimulator(machine)
    fresh = search_optimum(sim.optics, points_per_dim=13, n_starts=2)
    stored = sim.optimum
    assert fresh.value == pytest.approx(stored.value, rel=1e-9)
    cfg = sim.config
    widths = [cfg.sol1_bounds.upper - cfg.sol1_bounds.lower] + [
        cfg.corrector_bounds.upper - cfg.corrector_bounds.lower
    ] * 2
    for a, b, w in zip(fresh.controls, stored.controls, widths):
        assert abs(a - b) < 1e-4 * w
    # the stored value is the objective at the stored controls
    assert sim.true_objective(torch.tensor([stored.controls], dtype=torch.float64)).item() == pytest.approx(
        stored.value, rel=1e-12
    )
