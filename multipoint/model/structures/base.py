"""The measurement-structure contract, its registry and what the structures share.

A :class:`MeasurementStructure` says how an observable's GP treats the measurement variable(s) ``z`` of the
joint domain. One class per variant, holding everything that depends on that choice:

- :meth:`~MeasurementStructure.for_observable`: the unfitted structure of one observable (checks the domain,
  takes what the problem knows);
- :meth:`~MeasurementStructure.covar_module`: the gpytorch kernel botorch fits the hyperparameters of, and
  :attr:`~MeasurementStructure.fast_map_loss`: whether the fit's plain-torch loss
  (:mod:`multipoint.model.fit_objective`) covers that kernel;
- :meth:`~MeasurementStructure.freeze`: a fitted copy holding the hyperparameters as plain tensors;
- the kernel algebra of the frozen GP, :meth:`~MeasurementStructure.k` and
  :meth:`~MeasurementStructure.prior_variance`, which :class:`multipoint.model.gp_state.ExactGPState` uses for
  every posterior;
- :meth:`~MeasurementStructure.pathwise`: the pathwise posterior functions of one observable (a prior
  function from random or exact features plus Matheron's data update) that
  :class:`multipoint.model.samples.PathwiseSamples` evaluates pointwise and on control x setting grids.

Structures are registered by name with :func:`register_structure`; ``ModelConfig.measurement_kernel`` names
one. The registry is a dict, not botorch's ``Dispatcher`` (``botorch.utils.dispatcher``, used by
``botorch.sampling.pathwise``): a ``Dispatcher`` is one operation with an implementation per combination of
argument *types*, so a variant's code would be spread over one dispatcher per operation, and a structure
chosen by a name in a config has no type to dispatch on. Here the name picks the class once, and the
class's own methods do every operation.

All inputs are in the unit cube of the joint domain, in standardised output units.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Callable, ClassVar, Sequence, TypeVar

import torch
from torch import Tensor

if TYPE_CHECKING:  # pragma: no cover
    from multipoint.contract.domain import JointDomain
    from multipoint.model.gp_state import ExactGPState
    from multipoint.model.model_config import ModelConfig

# bound on doubles materialised at once by one feature block (S x chunk x F): ~128 MB
MAX_BLOCK = 1 << 24

_T = TypeVar("_T")
_S = TypeVar("_S", bound="MeasurementStructure")

STRUCTURES: dict[str, type["MeasurementStructure"]] = {}
"""Registered measurement structures by name (what ``ModelConfig.measurement_kernel`` accepts)."""


def register_structure(cls: type["MeasurementStructure"]) -> type["MeasurementStructure"]:
    """Class decorator: make ``cls`` available as ``ModelConfig(measurement_kernel=cls.name)``."""
    if not (isinstance(cls, type) and issubclass(cls, MeasurementStructure)):
        raise TypeError(f"register_structure({cls!r}): expected a MeasurementStructure subclass")
    name = cls.name  # a ClassVar of the base: "" unless the subclass sets it
    if not isinstance(name, str) or not name:
        raise ValueError(f"{cls.__name__}.name={name!r}: expected a non-empty string")
    if name in STRUCTURES and STRUCTURES[name] is not cls:
        raise ValueError(f"measurement structure {name!r} is already registered ({STRUCTURES[name].__name__})")
    STRUCTURES[name] = cls
    return cls


def structure_class(name: str) -> type["MeasurementStructure"]:
    """The registered structure called ``name``; a ``ValueError`` naming the registered ones otherwise."""
    try:
        return STRUCTURES[name]
    except KeyError:
        raise ValueError(
            f"measurement_kernel={name!r}: expected one of the registered measurement structures "
            f"({', '.join(STRUCTURES)})"
        ) from None


class MeasurementStructure:
    """How one observable's GP treats the measurement variable(s); subclass, set :attr:`name`, register.

    Subclasses are dataclasses: the fields set by :meth:`for_observable` describe the structure, the ones
    :meth:`freeze` fills are the fitted hyperparameters (``None`` before). Every fitted structure has
    ``lengthscale`` (unit cube; ``(d,)``, or the structure's own shape) and ``outputscale`` (a float, the prior
    variance scale in standardised units, which jitters and variance floors are relative to).
    """

    name: ClassVar[str] = ""
    fast_map_loss: ClassVar[bool] = False
    """Whether :func:`multipoint.model.fit_objective.map_loss` covers :meth:`covar_module` (else gpytorch's own)."""

    kernel: str  # "rbf", "matern52" or "matern32": the stationary kernel over (some of) the variables
    if TYPE_CHECKING:  # pragma: no cover
        # read-only in the contract: a subclass's dataclass field (None before freeze) or a property of its own

        @property
        def lengthscale(self) -> Tensor | None: ...

        @property
        def outputscale(self) -> float | None: ...

    @classmethod
    def for_observable(
        cls,
        domain: "JointDomain",
        config: "ModelConfig",
        observable: int,
        measurement_features: Callable[[Tensor], Tensor] | None,
    ) -> "MeasurementStructure":
        """The unfitted structure of observable ``observable`` (``measurement_features``: physical settings
        ``(..., dm)`` -> ``(..., m, F)``, the problem's, or ``None``). Raises ``ValueError`` for a domain or
        problem the structure cannot serve."""
        raise NotImplementedError

    @property
    def lengthscale_dims(self) -> list[int] | None:
        """Joint columns the stationary kernel's ARD lengthscales cover (``None``: every column)."""
        return None

    def covar_module(self, lengthscale_kwargs: dict):
        """The gpytorch covariance module to fit; ``lengthscale_kwargs`` (ARD size, prior, constraint,
        ``active_dims``) go to each stationary kernel in it."""
        raise NotImplementedError

    def freeze(self, covar) -> "MeasurementStructure":
        """A fitted copy with the hyperparameters of the fitted ``covar`` (built by :meth:`covar_module`)."""
        raise NotImplementedError

    def fitted(self: _S, **hyperparameters) -> _S:
        """A copy with the given fields replaced (what :meth:`freeze` returns)."""
        # the subclasses are dataclasses (see the class docstring); the base is not one, so mypy cannot tell
        return dataclasses.replace(self, **hyperparameters)  # type: ignore[type-var]

    def with_scaled_lengthscales(
        self: _S, control_factor: float, measurement_factor: float, control_dims: Sequence[int]
    ) -> _S:
        """A fitted copy whose lengthscales over the controls (joint columns ``control_dims``) are
        ``control_factor`` times this one's and those over the measurement variables ``measurement_factor``
        times (a structure without lengthscales there ignores it): a rougher prior for factors below 1."""
        lengthscale = require_fitted(self.lengthscale, "lengthscale")
        if self.lengthscale_dims is None:  # one lengthscale per joint column
            scale = torch.full_like(lengthscale, measurement_factor)
            scale[list(control_dims)] = control_factor
            return self.fitted(lengthscale=lengthscale * scale)
        return self.fitted(lengthscale=lengthscale * control_factor)  # every lengthscale is over the controls

    # -- the frozen GP's kernel algebra ------------------------------------------------------------------
    def k(self, A: Tensor, B: Tensor) -> Tensor:
        """Prior covariance ``(..., a, b)`` between unit-cube points ``A (..., a, d)`` and ``B (..., b, d)``."""
        raise NotImplementedError

    def prior_variance(self, A: Tensor) -> Tensor:
        """Prior variance ``(..., a)`` at unit-cube points ``A (..., a, d)`` (the kernel's diagonal)."""
        raise NotImplementedError

    def hyperparameters(self) -> dict:
        """JSON-ready hyperparameters of this structure beyond ``lengthscale`` and ``outputscale``."""
        return {}

    # -- pathwise samples --------------------------------------------------------------------------------
    def pathwise(
        self,
        state: "ExactGPState",
        n_samples: int,
        n_features: int,
        generator: torch.Generator,
        grid_dtype: torch.dtype = torch.float64,
    ) -> "ObservablePaths":
        """``n_samples`` posterior functions of the observable of ``state`` (drawn from ``generator``);
        ``grid_dtype``: precision of the feature sums on scan grids, where the structure uses it."""
        raise NotImplementedError

    def update_on_grid(
        self, state: "ExactGPState", Uc: Tensor, Uz: Tensor, ci: list[int], mi: list[int], v: Tensor
    ) -> Tensor:
        """Matheron's data update ``sum_n k((c, z), U_n) v[s, n]`` on a grid: ``(S, C, M)`` for unit-cube
        controls ``Uc (S or 1, C, dc)``, settings ``Uz (M, dm)``, joint columns ``ci``/``mi`` of each group
        and weights ``v (S, n)``. Structures with a separable kernel override this with the factorised sum."""
        C, M = Uc.shape[1], Uz.shape[0]
        K = self.k(joint_grid(Uc, Uz, ci, mi, state.U.shape[1]), state.U)  # (S', C M, n)
        if Uc.shape[0] == v.shape[0]:
            out = (K @ v.unsqueeze(-1)).squeeze(-1)  # (S, C M)
        else:
            out = (K[0] @ v.T).T  # shared points: (S, C M)
        return out.reshape(-1, C, M)


class ObservablePaths:
    """Pathwise posterior samples of one observable, in physical units (made by
    :meth:`MeasurementStructure.pathwise`).

    Subclasses set ``state`` and the update weights ``v (S, n)`` (:func:`update_weights`, from the prior at the
    training inputs) and define :meth:`prior` (and, for speed, :meth:`prior_on_grid`); evaluation adds
    Matheron's data update to the prior functions.
    """

    state: "ExactGPState"
    v: Tensor

    def prior(self, U: Tensor) -> Tensor:
        """The prior functions ``(S, n)`` at unit-cube points ``U (S or 1, n, d)``."""
        raise NotImplementedError

    def prior_on_grid(self, Uc: Tensor, Uz: Tensor, ci: list[int], mi: list[int]) -> Tensor:
        """The prior functions ``(S, C, M)`` on unit-cube controls ``Uc (S or 1, C, dc)`` x settings ``Uz (M, dm)``
        (here: :meth:`prior` on every joint point; structures with product structure do better)."""
        return self.prior(joint_grid(Uc, Uz, ci, mi, self.state.U.shape[1])).reshape(-1, Uc.shape[1], Uz.shape[0])

    def __call__(self, U: Tensor) -> Tensor:
        """Physical values ``(S, n)`` at unit-cube points ``U (S or 1, n, d)``."""
        st = self.state
        K = st.k(U, st.U)  # (S or 1, n, n_data)
        update = (K[0] @ self.v.T).T if U.shape[0] == 1 else torch.einsum("snk,sk->sn", K, self.v)
        return st.y_mean + st.y_std * (st.mean + self.prior(U) + update)

    def scan_grid(self, Uc: Tensor, Uz: Tensor, ci: list[int], mi: list[int]) -> Tensor:
        """Physical values ``(S, C, M)`` on unit-cube controls ``Uc (S or 1, C, dc)`` x settings ``Uz (M, dm)``."""
        st = self.state
        prior = self.prior_on_grid(Uc, Uz, ci, mi)
        update = st.structure.update_on_grid(st, Uc, Uz, ci, mi, self.v)
        return st.y_mean + st.y_std * (st.mean + prior + update)


def require_fitted(value: _T | None, field: str) -> _T:
    """``value``, a fitted hyperparameter of a structure; a ``RuntimeError`` naming ``field`` while it is ``None``
    (an unfitted structure: :meth:`MeasurementStructure.freeze` sets it)."""
    if value is None:
        raise RuntimeError(f"measurement structure {field}=None: the structure is not fitted (freeze sets it)")
    return value


def update_weights(state: "ExactGPState", prior_at_data: Tensor, gen: torch.Generator) -> Tensor:
    """Matheron's data-update weights ``(S, n) = (K + Sigma)^-1 (y - mean - prior(U) - eps)``, one solve for all S.

    ``prior_at_data (S, n)`` is each prior sample at the training inputs; ``eps ~ N(0, Sigma)`` is drawn here.
    """
    S = prior_at_data.shape[0]
    eps = state.train_noise.sqrt() * torch.randn(S, state.n, generator=gen, dtype=torch.float64, device=gen.device)
    resid = (state.y - state.mean).unsqueeze(0) - prior_at_data - eps
    return torch.cholesky_solve(resid.T, state.chol).T


def joint_grid(Uc: Tensor, Uz: Tensor, ci: list[int], mi: list[int], d: int) -> Tensor:
    """Every (control, setting) pair as joint unit-cube points ``(S', C M, d)``, for controls ``Uc (S', C, dc)``,
    settings ``Uz (M, dm)`` and the joint columns ``ci``/``mi`` of each group (settings vary fastest)."""
    S1, C, _ = Uc.shape
    M = Uz.shape[0]
    U = torch.empty(S1, C, M, d, dtype=Uc.dtype, device=Uc.device)
    U[..., ci] = Uc.unsqueeze(2).expand(S1, C, M, len(ci))
    U[..., mi] = Uz.expand(S1, C, M, len(mi))
    return U.reshape(S1, C * M, d)


def split_phase_features(a: Tensor, w: Tensor, cos_z: Tensor, sin_z: Tensor) -> Tensor:
    """``sum_f w_f cos(a_f + b_f)`` for every control and setting, by ``cos(a + b) = cos a cos b - sin a sin b``:
    ``(S, C, M)`` from the controls' phases ``a (S', C, F)``, the weights ``w`` (broadcast against ``a``:
    ``(S, 1, F)`` or ``(S, C, F)``) and the settings' ``cos b``, ``sin b`` ``(M, F)``, all in one dtype. A grid of
    ``C x M`` points costs two ``(C, F) x (F, M)`` products per sample instead of ``C M F`` cosines."""
    return (torch.cos(a) * w) @ cos_z.T - (torch.sin(a) * w) @ sin_z.T


def random_phases(n_features: int, gen: torch.Generator, *batch: int) -> Tensor:
    """Uniform phases ``(*batch, n_features)`` in ``[0, 2 pi)`` of random Fourier features."""
    return 2 * math.pi * torch.rand(*batch, n_features, generator=gen, dtype=torch.float64, device=gen.device)


def control_and_measurement_dims(name: str, domain: "JointDomain") -> tuple[list[int], list[int]]:
    """The joint columns of the controls and of the single measurement variable a structure ``name`` needs."""
    if domain.dm != 1:
        raise ValueError(
            f"measurement_kernel={name!r}: needs exactly one measurement variable, the domain "
            f"has {domain.dm} ({', '.join(domain.measurement_names)})"
        )
    return list(domain.control_index), list(domain.measurement_index)
