"""The bundled surrogate of the LCLS-like simulator and its procedural ground truth."""

from __future__ import annotations

import pytest
import torch
from multipoint_emittance.simulator import LCLS, InjectorOptics, stored_optimum
from multipoint_emittance.simulator.nn_truth import brute_force_minimum, procedural_objective, stored_truth
from multipoint_emittance.simulator.surrogate import Surrogate, bundled_path, lcls_surrogate_source
from multipoint_emittance.simulator.train_surrogate import make_data, train, training_box


def test_bundled_file_is_small_and_accurate():
    assert bundled_path().stat().st_size < 1_000_000
    sur = Surrogate()
    x, logs = make_data(3000, torch.Generator().manual_seed(123))  # fresh points, not the training seed
    with torch.no_grad():
        rel = (sur.sizes(x[:, :3], x[:, 3]) / torch.exp(logs) - 1).abs()
    assert rel.median().item() < 0.01
    assert torch.quantile(rel, 0.95).item() < 0.03
    torch.testing.assert_close(sur.lower, training_box()[0])


def test_training_is_deterministic():
    a = train(seed=5, n_train=500, n_val=200, steps=15, hidden=8, depth=2, batch=64)
    b = train(seed=5, n_train=500, n_val=200, steps=15, hidden=8, depth=2, batch=64)
    for k in a["state_dict"]:
        assert torch.equal(a["state_dict"][k], b["state_dict"][k])
    assert a["validation_relative_error"] == b["validation_relative_error"]


def test_procedure_recovers_the_simulator_truth():
    """On the exact physics sizes the fixed scan and fit give the directly computed emittance."""
    optics = InjectorOptics(LCLS)
    c = torch.tensor([stored_optimum("lcls").controls, [0.465, -0.01, 0.012]], dtype=torch.float64)
    got = procedural_objective(optics.sizes, c)
    torch.testing.assert_close(got, optics.true_objective(c), rtol=1e-7, atol=0)


def test_stored_surrogate_truth_reproduced():
    fresh = brute_force_minimum(Surrogate().sizes)
    stored = stored_truth()
    assert fresh["value"] == pytest.approx(stored["value"], rel=1e-9)
    assert fresh["controls"] == pytest.approx(stored["controls"], abs=1e-12)
    # the surrogate's procedural optimum is near the simulator's true one
    assert fresh["value"] == pytest.approx(stored_optimum("lcls").value, rel=0.05)


def test_surrogate_source_noise():
    src = lcls_surrogate_source(relative_noise=0.1, seed=1)
    c = torch.tensor(stored_optimum("lcls").controls, dtype=torch.float64).expand(2000, 3)
    q = torch.full((2000,), -3.0, dtype=torch.float64)
    ratio = src.beam_sizes(c, q).sigma / src.true_sizes(c, q)
    assert ratio.std().item() == pytest.approx(0.1, rel=0.08)
