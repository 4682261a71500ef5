"""EIG: the batched Schur-complement variances equal explicit conditioning on each path; pinned values."""

import math

import pytest
import torch

from multipoint import JointDomain, control, measurement
from multipoint.model.kernels import kernel_matrix
from multipoint.model.observable import ExactGPState, ObservableModel
from multipoint.optimiser.acquisition import AcquisitionConfig, PathEIG, optimize_acquisition


def hand_model():
    """A two-observable model with fixed, hand-set hyperparameters (no fitting: an exact small case)."""
    dom = JointDomain([control("c", 0.0, 1.0), measurement("z", 0.0, 1.0)])
    gen = torch.Generator().manual_seed(0)
    U = torch.rand(6, 2, generator=gen, dtype=torch.float64)
    model = ObservableModel(dom, 2)
    states = []
    for j, (ls, os, noise) in enumerate([((0.3, 0.5), 1.0, 0.01), ((0.6, 0.2), 2.0, 0.05)]):
        y = torch.sin(3 * U[:, 0] + j) + U[:, 1]
        states.append(ExactGPState.build("rbf", torch.tensor(ls, dtype=torch.float64), os, noise, 0.0, U, y, 0.0, 1.0))
    model.states = states
    paths = torch.rand(3, 4, 2, generator=gen, dtype=torch.float64)  # K = 3 paths of N = 4 points
    X = torch.rand(5, 2, generator=gen, dtype=torch.float64)
    return dom, model, paths, X


def brute_force_eig(model, paths, X, jitter):
    """Condition explicitly on data (noisy) and each path (noise-free + jitter): no Schur complement, no reuse."""
    total = torch.zeros(X.shape[0], dtype=torch.float64)
    for st in model.states:
        k = lambda A, B: kernel_matrix("rbf", A, B, st.lengthscale, st.outputscale)  # noqa: E731
        noise_D = (st.noise + 1e-8 * st.outputscale) * torch.eye(st.n, dtype=torch.float64)
        v = torch.stack(
            [
                k(x[None], x[None])[0, 0]
                - (k(x[None], st.U) @ torch.linalg.solve(k(st.U, st.U) + noise_D, k(st.U, x[None])))[0, 0]
                for x in X
            ]
        )
        entropies_k = []
        for P in paths:
            A = torch.cat([st.U, P])
            noise = torch.block_diag(noise_D, jitter * st.outputscale * torch.eye(P.shape[0], dtype=torch.float64))
            KA = k(A, A) + noise
            vk = torch.stack(
                [k(x[None], x[None])[0, 0] - (k(x[None], A) @ torch.linalg.solve(KA, k(A, x[None])))[0, 0] for x in X]
            )
            entropies_k.append(0.5 * torch.log(vk + st.noise))
        total += 0.5 * torch.log(v + st.noise) - torch.stack(entropies_k).mean(0)
    return total


def test_schur_complement_equals_explicit_conditioning():
    dom, model, paths, X = hand_model()
    eig = PathEIG(model, paths, jitter=1e-6)(X)
    ref = brute_force_eig(model, paths, X, 1e-6)
    torch.testing.assert_close(eig, ref, rtol=1e-6, atol=1e-9)


def test_pinned_values():
    # Regression guard (peers' defect 7: an EIG silently changed by a library update). Computed once from
    # the brute-force formula above on this hand-set case.
    dom, model, paths, X = hand_model()
    eig = PathEIG(model, paths, jitter=1e-6)(X)
    pinned = torch.tensor(PINNED, dtype=torch.float64)
    torch.testing.assert_close(eig, pinned, rtol=1e-6, atol=1e-8)


# printed by `python -m tests.core.test_acquisition` (the brute-force formula), 2026-12-13
PINNED = [1.195346896414, 0.525501013889, 0.551643665895, 0.502309301865, 1.280974697888]


def test_eig_properties():
    dom, model, paths, X = hand_model()
    acq = PathEIG(model, paths)
    # information gain is non-negative, and largest at a path point for a far-from-data path
    assert (acq(dom.sobol(64)) >= -1e-12).all()
    # a path point that is also a data point carries (almost) no information: the data already pins it
    at_data = acq(model.states[0].U[:2])
    assert (at_data < acq(paths[0, :2])).all()


def test_optimizer_finds_the_best_candidate_and_refines():
    dom, model, paths, X = hand_model()
    acq = PathEIG(model, paths)
    res = optimize_acquisition(
        acq, dom, AcquisitionConfig(n_candidates=128, n_starts=4, steps=25), extra_candidates=paths, seed=0
    )
    dense = acq(dom.sobol(4096, seed=1))
    assert res.point.shape == (1, 2) and dom.contains(res.point).all()
    # at least as good as 99.5% of a dense Sobol set, and at least as good as every candidate it started from
    assert res.value >= torch.quantile(dense, 0.995) - 1e-9
    assert res.value >= acq(dom.sobol(128, seed=0)).max() - 1e-12
    assert math.isclose(res.value, float(acq(res.point)[0]), rel_tol=1e-9)


def test_fixed_controls_optimise_the_measurement_setting_alone():
    dom, model, paths, X = hand_model()
    acq = PathEIG(model, paths)
    res = optimize_acquisition(
        acq,
        dom,
        AcquisitionConfig(n_candidates=64, n_starts=4, steps=25),
        extra_candidates=paths,
        seed=0,
        fixed_controls=torch.tensor([0.3], dtype=torch.float64),
    )
    assert res.point[0, 0] == 0.3  # exactly: neither the candidates nor the refinement move the control
    line = dom.join(torch.tensor([0.3], dtype=torch.float64), torch.linspace(0, 1, 2001, dtype=torch.float64)[:, None])
    on_line = acq(line)
    assert res.value >= torch.quantile(on_line, 0.995) - 1e-9
    assert math.isclose(res.value, float(acq(res.point)[0]), rel_tol=1e-9)
    assert res.value < acq(dom.sobol(4096, seed=1)).max()  # the free optimum lies elsewhere: the control held
    with pytest.raises(ValueError, match=r"fixed_controls: \[1.5\]; expected 1 values within \[0.0\] .. \[1.0\] \(c\)"):
        optimize_acquisition(acq, dom, fixed_controls=torch.tensor([1.5]))


def test_bad_paths():
    dom, model, paths, X = hand_model()
    with pytest.raises(ValueError, match=r"path_x: shape \(4, 2\), expected \(K >= 1, N, 2\)"):
        PathEIG(model, paths[0])


if __name__ == "__main__":
    d, m, p, x = hand_model()
    print([round(v, 12) for v in brute_force_eig(m, p, x, 1e-6).tolist()])
