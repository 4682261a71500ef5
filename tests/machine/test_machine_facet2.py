"""FACET-II: its own IOC (IN10 PVs, OTR screen PROF:IN10:571) on the injector simulator's physics.

OTR sizes match the simulator's noise-free sizes; dry-run makes no put.
"""

from __future__ import annotations

import pytest
import torch
from ioc_helpers import fast_config, start_ioc, stop_ioc
from multipoint_emittance.machine.adapter import MachineAdapter
from multipoint_emittance.machine.backend import make_backend, true_sizes


@pytest.fixture(scope="module")
def facet_ioc(tmp_path_factory):
    ioc = start_ioc("facet2", tmp_path_factory.mktemp("facet"), "--backend", "simulator")
    yield ioc
    stop_ioc(ioc)


def test_otr_sizes_match_the_beam_and_dry_run_writes_nothing(facet_ioc):
    cfg = fast_config("facet2")
    controls = [0.385, -0.002, 0.003]
    qs = [-3.0, -5.0]
    x = torch.tensor([controls] * 2, dtype=torch.float64), torch.tensor(qs, dtype=torch.float64)
    with MachineAdapter(cfg, allow_unverified_pvs=True) as machine:  # the simulated IOC: checked by construction
        out = machine.beam_sizes(*x)
    assert out.reasons == [None, None]
    truth = make_backend(cfg, "OTR", "simulator")
    assert type(truth).__name__ == "InjectorSimulator"
    for i, q in enumerate(qs):
        for j, s in enumerate(true_sizes(truth, controls, q)):
            assert abs(out.sigma[i, j] - s) < 0.05 * s
    n = len(facet_ioc.puts())
    assert {p["pv"] for p in facet_ioc.puts()} <= {m.setpoint_pv for m in cfg.magnets}
    with MachineAdapter(cfg, dry_run=True) as machine:
        dry = machine.beam_sizes(*x)
    assert len(facet_ioc.puts()) == n and all(r.startswith("dry-run") for r in dry.reasons)
