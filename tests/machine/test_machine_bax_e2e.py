"""End to end: a short Multipoint-BAX emittance run whose every beam size comes through the adapter and the IOC."""

from __future__ import annotations

import pytest
import torch
from ioc_helpers import caget, fast_config

bax_mod = pytest.importorskip("multipoint.optimiser.bax")
problem_mod = pytest.importorskip("multipoint_emittance.problem")

from multipoint_emittance.machine.adapter import MachineAdapter  # noqa: E402
from multipoint_emittance.machine.events import MemoryEventLog  # noqa: E402

from multipoint.contract.virtual import MinimiserConfig  # noqa: E402
from multipoint.model.observable import ModelConfig  # noqa: E402
from multipoint.optimiser.acquisition import AcquisitionConfig  # noqa: E402


def test_short_bax_run_measures_through_the_machine_and_restores_it(lcls_ioc, one_thread):
    cfg = fast_config("lcls")
    events = MemoryEventLog()
    n_before = len(lcls_ioc.puts())
    with MachineAdapter(cfg, event_log=events) as machine:
        # Small settings: the subject here is the machine path, not the optimiser's quality.
        problem = problem_mod.make_emittance_problem(
            "lcls-ws02", machine, minimiser=MinimiserConfig(n_candidates=64, n_starts=2, steps=5)
        )
        config = bax_mod.BAXConfig(
            n_initial=6,
            n_samples=4,
            n_features=128,
            seed=3,
            model=ModelConfig(fit_maxiter=20),
            acquisition=AcquisitionConfig(n_candidates=128, n_starts=2, steps=5),
        )
        bax = bax_mod.MultipointBAX.for_problem(problem, config)
        result = bax.run(problem, n_measurements=8)
    assert result.X.shape == (8, 4) and result.reasons == [None] * 8
    assert torch.isfinite(result.Y).all() and (result.Y > 0).all()
    # Every suggested point was set on the machine: the IOC received each Q5 value, in order.
    q5 = [p["value"] for p in lcls_ioc.puts()[n_before:] if p["pv"] == cfg.scan_quad.setpoint_pv]
    assert q5[:-1] == pytest.approx(result.X[:, 3].tolist())  # the last put is the restore
    assert q5[-1] == cfg.simulation.initial["Q5"]
    wire = cfg.selected_diagnostic
    triggers = [p for p in lcls_ioc.puts()[n_before:] if p["pv"] == wire.scan_pv and p["value"] == wire.request_value]
    assert len(triggers) == 8
    for m in cfg.magnets:
        assert caget(m.setpoint_pv) == cfg.simulation.initial[m.name]
