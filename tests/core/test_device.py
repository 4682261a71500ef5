"""``BAXConfig.device``: a bad device is refused by name; on a GPU one step runs there and agrees with the CPU.

Oracle for the CUDA test: the same step on the CPU (same data, same seeds) — the model's hyperparameters and
posterior mean at the data; the random draws differ by device, so the suggestion is only checked to be a
valid point of the domain. Skipped where torch sees no CUDA device.
"""

import pytest
import torch

from multipoint.contract.registry import make_problem
from multipoint.optimiser.bax import BAXConfig, MultipointBAX


def test_a_device_torch_does_not_know_is_refused_by_name():
    with pytest.raises(ValueError, match="device='nosuch'.*not a torch device"):
        BAXConfig(device="nosuch")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")
def test_cuda_without_a_gpu_is_refused_saying_so():
    with pytest.raises(ValueError, match="device='cuda'.*no CUDA device"):
        BAXConfig(device="cuda")


def _one_step(device: str):
    problem = make_problem("toy-parabola", n_controls=2, seed=3)
    bax = MultipointBAX.for_problem(problem, BAXConfig(seed=3, n_initial=4, n_samples=4, n_features=64, device=device))
    X = problem.domain.sobol(12, seed=5)
    bax.observe(X, problem.measure(X).values)
    point = bax.suggest()
    return problem, bax, point, X


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_one_step_on_cuda_matches_the_cpu_model(one_thread):
    problem, gpu, point, X = _one_step("cuda")
    _, cpu, _, _ = _one_step("cpu")
    assert point.device.type == "cpu" and bool(problem.domain.contains(point).all())
    st_gpu, st_cpu = gpu.model.states[0], cpu.model.states[0]
    assert st_gpu.U.device.type == "cuda" and gpu.samples.device.type == "cuda"
    torch.testing.assert_close(st_gpu.lengthscale.cpu(), st_cpu.lengthscale, rtol=1e-3, atol=1e-6)
    mu_gpu, _ = gpu.model.posterior(X.cuda())
    mu_cpu, _ = cpu.model.posterior(X)
    torch.testing.assert_close(mu_gpu.cpu(), mu_cpu, rtol=1e-4, atol=1e-6)
    est = gpu.estimate()
    assert est.controls.device.type == "cpu" and bool(torch.isfinite(est.controls).all())
