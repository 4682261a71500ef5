"""The gest-api generator run by libEnsemble (local comms, the measurements in two worker processes).

Oracles: the project's own run loop (``MultipointBAX.run``) on the same problem and seed, measuring with the same
measurement contexts; the problem's ``measure`` called here, in the test's process, at the points libEnsemble
recorded; the process ids of the workers (which libEnsemble records per evaluation in ``sim_worker``).
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from extras_helpers import require_extra
from small_bax import small_config

from multipoint.common.seeding import MeasurementContext, measure_with_context
from multipoint.contract.registry import make_problem
from multipoint.optimiser.bax import MultipointBAX
from multipoint.optimiser.loop import measurement_seed

require_extra("gest_api", "gest")
require_extra("libensemble", "libensemble")
from libensemble import Ensemble  # noqa: E402

from multipoint.interop.generator import MultipointGenerator, vocs_for  # noqa: E402
from multipoint.interop.libensemble import PID_KEY, ensemble_specs  # noqa: E402

N = 12  # 6 initial points (measured in parallel), then 6 model-based steps
PARABOLA = dict(seed=4, noise_std=0.02, scan_points=7)


def _run(name: str, options: dict, seed: int, n: int) -> tuple[MultipointGenerator, np.ndarray]:
    """Run the generator under libEnsemble (the caller chdirs: libEnsemble writes ensemble.log and
    libE_stats.txt to the working directory); the history array in sim_id order."""
    problem = make_problem(name, **options)
    gen = MultipointGenerator(vocs_for(problem), problem, small_config(seed))
    H, _, flag = Ensemble(**ensemble_specs(gen, name, options, n, nworkers=2)).run()
    assert flag == 0
    return gen, np.sort(H, order="sim_id")


def test_libensemble_runs_the_generator_as_the_run_loop_does(tmp_path, monkeypatch, one_thread):
    monkeypatch.chdir(tmp_path)
    gen, H = _run("toy-parabola", PARABOLA, seed=3, n=N)
    assert len(H) == N and H["sim_ended"].all() and (H["_id"] == H["sim_id"]).all()
    # measured in worker processes, not here, and in more than one (the initial design at once)
    assert len(set(H["sim_worker"].tolist())) == 2 and os.getpid() not in set(H[PID_KEY].tolist())
    assert len(set(H[PID_KEY][:6].tolist())) == 2
    # every point libEnsemble measured is one the generator suggested, and it took each back in
    X = torch.tensor(np.stack([H[name] for name in gen.names], axis=-1), dtype=torch.float64)
    torch.testing.assert_close(gen.bax.X, X, rtol=0, atol=0)
    # the values are the problem's measure() at those points with the run loop's measurement contexts
    problem = make_problem("toy-parabola", **PARABOLA)
    seed = measurement_seed(gen.bax, problem)
    for k in range(N):
        expected = measure_with_context(problem, X[k : k + 1], MeasurementContext.for_measurement(seed, k)).values
        assert H["size"][k] == float(expected[0, 0]) and not H["xopt_error"][k]
    # the project's own loop at the same seed: the same points, values and final recommendation
    loop = MultipointBAX.for_problem(problem, small_config(3)).run(problem, N)
    torch.testing.assert_close(X, loop.X, rtol=0, atol=0)
    torch.testing.assert_close(gen.bax.Y, loop.Y, rtol=0, atol=0)
    est = gen.estimate()
    assert est["n_measurements"] == N
    assert list(est["controls"].values()) == loop.estimate.controls.tolist()
    assert est["objective"] == loop.estimate.objective_mean


def test_a_failed_measurement_reaches_the_generator_with_its_reason(tmp_path, monkeypatch, one_thread):
    monkeypatch.chdir(tmp_path)
    options = dict(seed=1, scan_points=7)
    gen, H = _run("toy-cutoff", options, seed=0, n=8)
    failed = H["xopt_error"]
    assert failed.any() and not failed.all()  # toy-cutoff fails above z's cutoff (a fifth of the domain)
    reasons = gen.bax.reasons
    assert [r is not None for r in reasons] == failed.tolist()
    assert {reasons[k] for k in np.flatnonzero(failed)} == {"no signal: z above the cutoff"}
    assert set(H["xopt_error_str"][failed].tolist()) == {"no signal: z above the cutoff"}
    assert torch.isnan(gen.bax.Y[torch.as_tensor(failed)]).all()
    # the oracle: toy-cutoff's own measure() at those points says the same
    problem = make_problem("toy-cutoff", **options)
    X = torch.tensor(np.stack([H[name] for name in gen.names], axis=-1), dtype=torch.float64)
    assert problem.measure(X).reasons == reasons


@pytest.mark.parametrize(("field", "value"), [("n_measurements", 0), ("nworkers", 0)])
def test_bad_settings_are_refused_naming_the_field(field, value):
    problem = make_problem("toy-parabola", **PARABOLA)
    gen = MultipointGenerator(vocs_for(problem), problem, small_config(0))
    kwargs = dict(n_measurements=4, nworkers=2) | {field: value}
    with pytest.raises(ValueError, match=f"{field}={value}"):
        ensemble_specs(gen, "toy-parabola", PARABOLA, **kwargs)


def test_a_problem_other_than_the_generators_is_refused():
    problem = make_problem("toy-parabola", **PARABOLA)
    gen = MultipointGenerator(vocs_for(problem), problem, small_config(0))
    with pytest.raises(ValueError, match="noise seed 5, the generator's problem 4"):
        ensemble_specs(gen, "toy-parabola", dict(PARABOLA, seed=5), 4)
    with pytest.raises(ValueError, match="problem_name='toy-cutoff'.* description"):
        ensemble_specs(gen, "toy-cutoff", {}, 4)
