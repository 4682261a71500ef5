"""Measurement structures are one registered class each: a new one plugs in without touching the core.

The structure written here (an additive kernel, ``k_c(c, c') + k_z(z, z')``, which no built-in structure is)
uses only the documented contract (:mod:`multipoint.model.structures.base`). Oracles: botorch's own posterior of
the fitted gpytorch model, the additive form itself (a sample's change along ``z`` is the same at every
control), pathwise samples on a grid against pointwise evaluation.
"""

from dataclasses import dataclass

import pytest
import torch
from pydantic import ValidationError

from multipoint import JointDomain, control, measurement
from multipoint.model.kernels import gpytorch_kernel, kernel_matrix, spectral_frequencies
from multipoint.model.observable import ModelConfig, ObservableModel
from multipoint.model.samples import PathwiseSamples
from multipoint.model.structures import STRUCTURES, MeasurementStructure, ObservablePaths, register_structure
from multipoint.model.structures.base import control_and_measurement_dims, random_phases, update_weights
from multipoint.optimiser.acquisition import PathEIG

DOM = JointDomain([control("a", -1.0, 1.0), control("c", 0.0, 1.0), measurement("z", -2.0, 2.0)])


@dataclass
class AdditiveStructure(MeasurementStructure):
    """``s_c k(c, c'; l_c) + s_z k(z, z'; l_z)``: a control part and a measurement part that do not interact."""

    name = "additive-test"

    kernel: str
    control_dims: list[int]
    measurement_dims: list[int]
    lengthscale: torch.Tensor | None = None  # (d,): the control lengthscales, then the measurement one
    scales: torch.Tensor | None = None  # (2,): s_c, s_z

    @classmethod
    def for_observable(cls, domain, config, observable, measurement_features):
        return cls(config.kernel, *control_and_measurement_dims(cls.name, domain))

    @property
    def lengthscale_dims(self):
        return self.control_dims

    @property
    def outputscale(self) -> float:
        return float(self.scales.sum())

    def covar_module(self, lengthscale_kwargs):
        from gpytorch.kernels import ScaleKernel

        controls = ScaleKernel(gpytorch_kernel(self.kernel, **lengthscale_kwargs))
        scan = ScaleKernel(gpytorch_kernel(self.kernel, active_dims=self.measurement_dims))
        return controls + scan

    def freeze(self, covar):
        kc, kz = covar.kernels
        ls = torch.cat(
            [kc.base_kernel.lengthscale.detach().reshape(-1), kz.base_kernel.lengthscale.detach().reshape(-1)]
        )
        return self.fitted(
            lengthscale=ls.to(torch.float64),
            scales=torch.stack([kc.outputscale.detach(), kz.outputscale.detach()]).to(torch.float64),
        )

    def _parts(self, A):
        return A[..., self.control_dims], A[..., self.measurement_dims]

    def k(self, A, B):
        (Ac, Az), (Bc, Bz) = self._parts(A), self._parts(B)
        dc = len(self.control_dims)
        return kernel_matrix(self.kernel, Ac, Bc, self.lengthscale[:dc], self.scales[0]) + kernel_matrix(
            self.kernel, Az, Bz, self.lengthscale[dc:], self.scales[1]
        )

    def prior_variance(self, A):
        return torch.full(A.shape[:-1], self.outputscale, dtype=A.dtype)

    def pathwise(self, state, n_samples, n_features, generator, grid_dtype=torch.float64):
        return AdditivePaths(state, n_samples, n_features, generator)


class AdditivePaths(ObservablePaths):
    """Two random-Fourier prior functions, one of the controls and one of the setting, summed."""

    def __init__(self, state, S, F, gen):
        self.state = st = state
        q = st.structure
        dc = len(q.control_dims)
        self.W = [
            spectral_frequencies(st.kernel, F, dc, q.lengthscale[:dc], gen),
            spectral_frequencies(st.kernel, F, len(q.measurement_dims), q.lengthscale[dc:], gen),
        ]
        self.b = [random_phases(F, gen), random_phases(F, gen)]
        self.w = torch.randn(2, S, F, generator=gen, dtype=torch.float64)
        self.amp = (2.0 * q.scales / F).sqrt()
        self.v = update_weights(st, self.prior(st.U.unsqueeze(0)), gen)

    def prior(self, U):
        out = 0.0
        for i, part in enumerate(self.state.structure._parts(U)):
            phi = self.amp[i] * torch.cos(part @ self.W[i].T + self.b[i])  # (S', n, F)
            out = out + (phi * self.w[i].unsqueeze(1)).sum(-1)
        return out


@pytest.fixture
def additive():
    register_structure(AdditiveStructure)
    yield
    STRUCTURES.pop(AdditiveStructure.name)


def test_a_new_structure_is_one_registered_class(additive, one_thread):
    X = DOM.sobol(30, seed=0)
    Y = (torch.sin(2 * X[:, 0]) + X[:, 1] + 0.3 * X[:, 2] ** 2).unsqueeze(-1)  # additive in (c, z)
    model = ObservableModel(DOM, 1, ModelConfig(measurement_kernel="additive-test")).fit(X, Y)
    assert model.fit_report[0].status == "converged"
    assert model.hyperparameters()[0]["measurement_kernel"] == "additive-test"
    # the frozen posterior is botorch's for the fitted gpytorch model
    Xt = DOM.sobol(20, seed=3)
    mu, var = model.posterior(Xt)
    st = model.states[0]
    with torch.no_grad():
        post = model.gpytorch_models[0].posterior(DOM.to_unit(Xt))
    torch.testing.assert_close(mu[:, 0], st.y_mean + st.y_std * post.mean[:, 0], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(var[:, 0], post.variance[:, 0] * st.y_std**2, rtol=1e-2, atol=1e-6)
    # pathwise samples: the default grid evaluation equals pointwise evaluation, and every sample is additive
    f = PathwiseSamples(model, n_samples=3, n_features=128, seed=1)
    controls = DOM.sobol_controls(4, seed=2).unsqueeze(0)
    settings = torch.linspace(-2, 2, 5, dtype=torch.float64).unsqueeze(-1)
    grid = f.scan_grid(controls, settings)[..., 0]  # (3, 4, 5)
    direct = f(DOM.join(controls.unsqueeze(2), settings).reshape(1, 20, 3)).reshape(3, 4, 5)
    torch.testing.assert_close(grid, direct, rtol=1e-10, atol=1e-10)
    along_z = grid - grid[:, :, :1]  # f(c, z) - f(c, z0) depends on z only
    torch.testing.assert_close(along_z, along_z[:, :1].expand_as(along_z), rtol=1e-9, atol=1e-9)
    # and the acquisition runs on it
    eig = PathEIG(model, DOM.sobol(6, seed=4).reshape(2, 3, 3))(DOM.sobol(5, seed=5))
    assert eig.shape == (5,) and bool(torch.isfinite(eig).all()) and bool((eig >= -1e-9).all())


def test_structure_names_are_checked():
    with pytest.raises(
        ValidationError,
        match=r"measurement_kernel='cubic': expected one of the registered "
        r"measurement structures \(stationary, polynomial, quadratic, features",
    ):
        ModelConfig(measurement_kernel="cubic")

    @dataclass
    class Impostor(AdditiveStructure):
        name = "polynomial"

    with pytest.raises(ValueError, match="measurement structure 'polynomial' is already registered"):
        register_structure(Impostor)
    assert STRUCTURES["polynomial"].__name__ == "PolynomialStructure"
    with pytest.raises(ValueError, match="needs exactly one measurement variable, the domain has 2"):
        dom2 = JointDomain([control("a", 0, 1), measurement("z1", 0, 1), measurement("z2", 0, 1)])
        ObservableModel(dom2, 1, ModelConfig(measurement_kernel="polynomial"))
    # "quadratic" is the polynomial structure of degree 2, whatever measurement_degree says
    degree = {
        k: ObservableModel(DOM, 1, ModelConfig(measurement_kernel=k, measurement_degree=5)).structures[0].power
        for k in ("quadratic", "polynomial")
    }
    assert degree == {"quadratic": 2, "polynomial": 5}
