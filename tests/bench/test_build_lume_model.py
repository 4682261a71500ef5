"""``bench/build_lume_model.py``: the simulator network's emittance head is joined to its sizes' network exactly,
and both kinds of network load with the bundled map (which names the emittance outputs)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("lume_torch")

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
import build_lume_model as blm  # noqa: E402


def test_the_block_diagonal_network_computes_both_networks_side_by_side():
    torch.manual_seed(0)
    a, b = blm._mlp(5), blm._mlp(3)
    z = torch.rand(7, 4, dtype=torch.float64)
    both = blm.block_diagonal(a, b)
    torch.testing.assert_close(both(z), torch.cat([a(z), b(z)], -1), rtol=1e-13, atol=1e-15)
    assert [m.out_features for m in both if isinstance(m, torch.nn.Linear)] == [8, 8, 8, 4]


def test_a_simulator_network_has_the_emittance_outputs_the_bundled_map_names(tmp_path):
    from multipoint_emittance.simulator.problems import make_lcls_nn_files

    report = blm.build(tmp_path, seed=0, steps=3, n=200, width=8)  # untrained: the format, not the accuracy
    assert set(report) >= {"median_rel_error", "emittance_median_rel_error"}
    problem = make_lcls_nn_files(directory=tmp_path, relative_noise=0.0)
    assert problem.source.injector.emittance_outputs == ("norm_emit_x", "norm_emit_y")
    units = {v.name: v.unit for v in problem.source.injector.model.output_variables}
    assert units == {
        "OTRS:IN20:571:XRMS": "um",
        "OTRS:IN20:571:YRMS": "um",
        "norm_emit_x": "m.rad",
        "norm_emit_y": "m.rad",
    }
    e = problem.source.injector.network_emittances(torch.tensor([[0.47, 0.0, 0.0]], dtype=torch.float64))
    assert torch.isfinite(e).all() and (e > 0).all()
