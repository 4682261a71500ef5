"""Where measurements succeed: a GP classifier over the joint domain, fitted on the record's outcomes.

A measurement that fails (NaN plus a reason, :class:`multipoint.contract.problem.Measurements`) carries no value for the
observable model, so without a model of failure the information gain there never drops and the acquisition
keeps choosing it. :class:`FeasibilityModel` learns ``P(success | x)`` over the joint (control x measurement)
domain from every measurement so far: successes (every observable finite) are labelled 1, failures 0. The
optimiser (:mod:`multipoint.optimiser.bax`) multiplies the expected information gain by it and prefers controls whose
scans are measurable (:meth:`FeasibilityModel.scan_success`).

The classifier is a GP with a probit likelihood and the Laplace approximation (Rasmussen & Williams,
*Gaussian Processes for Machine Learning*, 2006, algorithms 3.1 and 3.2 and section 5.5.1), in plain torch:
an RBF kernel with one lengthscale per variable (unit cube) and an output scale plus a linear trend, their
log-normal priors, and
a constant prior mean chosen so that far from the data ``P(success)`` is the smoothed share of successes. The
hyperparameters maximise the Laplace evidence plus the priors with Adam from fixed starting values (no random
restarts, no warm start: the fit depends on the data alone, so a resumed run fits exactly as the uninterrupted
one did). Each Adam step finds the mode by Newton's method without gradients, then takes one more Newton
step with them: at the mode a Newton step is a fixed point with zero Jacobian in the latent values, so its
derivative in the hyperparameters is the implicit one and the evidence gradient is exact.

Why Laplace and not gpytorch's variational GP with a Bernoulli likelihood (``bench/feasibility_classifier.py``,
``bench/results/feasibility_classifier.md``; toy-cutoff's 3-d joint domain, 20% failing, 5 seeds, measured
2026-12-21 on two shared, busy cores): the Laplace fit took 1.0-3.1 s for 20-160 labelled points against
13-29 s for the variational one (200 Adam steps, inducing points at the data), about 10x less; its held-out
log loss was as good at 20-40 points (0.26 / 0.19 against 0.30 / 0.18 nats) and 0.02-0.03 nats worse at
80-160 (0.13 / 0.10 against 0.10 / 0.08). The classifier is refitted at every step, so its cost is paid
every step, and what the optimiser needs from it is where failures are likely, not the last few hundredths
of a nat; the Laplace fit is also deterministic (no stochastic optimisation of variational parameters), so a
resumed run refits it exactly.

Before any failure is seen the model is not fitted and :attr:`FeasibilityModel.active` is ``False``: the
optimiser then skips it entirely, so a run on a problem without failures is bit-identical to one without the
feasibility model. A problem may declare a known constraint in closed form
(:attr:`multipoint.contract.problem.Capabilities.feasible`); ``P(success)`` is then the learned probability times
that constraint's 0 or 1, and the model is active from the first step.

Shapes: joint points ``(..., d)`` in physical units at the public boundary, the unit cube inside.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from pydantic import Field
from torch import Tensor

from multipoint.common.config import StrictConfig
from multipoint.contract.domain import JointDomain

_SQRT2 = math.sqrt(2.0)


class FeasibilityConfig(StrictConfig):
    """Settings of the feasibility model and how the optimiser uses it (validated; unknown keys refused)."""

    enabled: bool = Field(
        True,
        description="learn where measurements fail and weigh the information gain by "
        "P(success) (only once a failure has been seen, or a known constraint is declared)",
    )
    min_scan_success: float = Field(
        0.5,
        ge=0.0,
        le=1.0,
        description="controls whose scans are expected to "
        "succeed on less than this share of the measurement range are not "
        "recommended, and posterior samples whose minimiser lies there do not "
        "steer the information gain",
    )
    min_measure_success: float = Field(
        0.85,
        ge=0.0,
        le=1.0,
        description="the information gain is weighed by "
        "P(success), and by a further 1e-3 where P(success) is below this: the "
        "information gain stays high where measurements failed (a failure teaches "
        "the observable model nothing), so the chosen point mostly lies on this "
        "level of P(success) and about 1 - this share of such points fails; 0.85 "
        "because at 0.7 and 0.8 too many failed on the emittance preset and 0.9 kept "
        "the toy-cutoff runs too far from the boundary (bench/results/NOTES.md, "
        "2026-12-22)",
    )
    min_point_success: float = Field(
        0.5,
        ge=0.0,
        le=1.0,
        description="execution-path points where P(success) "
        "is below this are masked in the information gain: the experiment cannot "
        "learn a sample's values there, so they tell nothing about its path; and "
        "(mask_virtual) the virtual objective sees such settings as failed",
    )
    mask_virtual: bool = Field(
        True,
        description="the virtual objective runs on the posterior samples as the "
        "experiment would see them: a setting where P(success) < min_point_success is NaN "
        "(failed) on every sample, so a scan drops it as the real procedure drops a failed "
        "point, instead of reducing values the model only extrapolates into",
    )
    scan_settings: int = Field(
        16,
        ge=2,
        description="measurement settings per measurement variable over which a control's scan success is averaged",
    )
    fit_steps: int = Field(40, ge=0, description="Adam steps of the hyperparameter fit")
    fit_lr: float = Field(0.1, gt=0, description="Adam step size of the hyperparameter fit (log parameters)")
    newton_steps: int = Field(30, ge=1, description="at most this many Newton steps to find the Laplace mode")


def _log_ndtr(z: Tensor) -> Tensor:
    return torch.special.log_ndtr(z)


def _ndtr(z: Tensor) -> Tensor:
    return torch.special.ndtr(z)


def _inverse_ndtr(p: float) -> float:
    return float(torch.special.ndtri(torch.tensor(p, dtype=torch.float64)))


def _kernel(A: Tensor, B: Tensor, lengthscale: Tensor, outputscale: Tensor, trend: Tensor) -> Tensor:
    """``(..., a, d), (..., b, d) -> (..., a, b)``: ``outputscale exp(-|a - b|^2 / 2)`` (scaled by the
    lengthscales) plus ``trend (a - 1/2).(b - 1/2)``, a linear trend across the unit cube."""
    lin = trend * (A - 0.5) @ (B - 0.5).transpose(-1, -2)
    A, B = A / lengthscale, B / lengthscale
    sq = (A * A).sum(-1, keepdim=True) + (B * B).sum(-1).unsqueeze(-2) - 2.0 * A @ B.transpose(-1, -2)
    return outputscale * torch.exp(-0.5 * sq.clamp_min(0.0)) + lin


@dataclass
class FeasibilityFit:
    """How the classifier's fit went (recorded in ``steps.jsonl``).

    Attributes:
        n: labelled measurements; n_failed: failures among them.
        lengthscales: ``(d,)`` in the unit cube, named by variable in :meth:`describe`; outputscale: latent
            variance of the RBF part; trend: variance of the linear trend's slope; prior_mean: the constant latent
            prior mean; log_evidence: the Laplace log evidence.
        newton_converged: the last mode search converged (a change below 1e-8 in the latent values).
    """

    n: int
    n_failed: int
    lengthscales: list[float]
    outputscale: float
    trend: float
    prior_mean: float
    log_evidence: float
    newton_converged: bool

    def describe(self, names: tuple[str, ...]) -> dict:
        """JSON-ready, lengthscales by variable name."""
        return dict(
            n=self.n,
            n_failed=self.n_failed,
            lengthscales=dict(zip(names, self.lengthscales)),
            outputscale=self.outputscale,
            trend=self.trend,
            prior_mean=self.prior_mean,
            log_evidence=self.log_evidence,
            newton_converged=self.newton_converged,
        )


class LaplaceGPClassifier:
    """A probit GP classifier with the Laplace approximation, on inputs in the unit cube ``(n, d)``.

    :meth:`fit` takes labels ``(n,)`` in {0, 1}; :meth:`probability` gives ``P(y = 1)`` ``(...,)`` at
    ``(..., d)``, differentiable in the inputs (the predictive probit ``Phi(mean / sqrt(1 + var))``).
    """

    # log-normal priors (unit cube): lengthscales around 0.3 of the range, latent variance around 4, a linear
    # trend whose slope has variance around 16 (a change of +-4 in the latent, i.e. from P ~ 0 to ~1, across
    # the cube): instruments mostly fail beyond a threshold, and the trend extrapolates a boundary seen at a
    # few points across the region nothing was measured in
    LENGTHSCALE_PRIOR = (math.log(0.3), 0.8)
    OUTPUTSCALE_PRIOR = (math.log(4.0), 0.8)
    TREND_PRIOR = (math.log(16.0), 1.0)

    def __init__(self, config: FeasibilityConfig | None = None):
        self.config = config or FeasibilityConfig()
        self.fitted = False

    def _mode(self, K: Tensor, y: Tensor, m0: Tensor, g: Tensor, steps: int) -> tuple[Tensor, bool]:
        """Newton's method for the latent mode ``g = f - m0`` (R&W algorithm 3.1), from ``g``; and whether the
        change fell below 1e-8."""
        converged = False
        for _ in range(steps):
            g_new = self._newton_step(K, y, m0, g)[0]
            if float((g_new - g).abs().max()) < 1e-8:
                converged = True
                g = g_new
                break
            g = g_new
        return g, converged

    @staticmethod
    def _likelihood_terms(f: Tensor, y: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Per point: ``log Phi(y f)``, its gradient in ``f`` and the negative Hessian ``W`` (labels +-1)."""
        z = y * f
        log_phi = _log_ndtr(z)
        ratio = torch.exp(-0.5 * z * z - 0.5 * math.log(2 * math.pi) - log_phi)  # N(z) / Phi(z), stable
        return log_phi, y * ratio, ratio * (ratio + z)

    def _newton_step(self, K: Tensor, y: Tensor, m0: Tensor, g: Tensor):
        """One Newton step from ``g``: the new ``g``, ``a = K^-1 g_new``, the Cholesky factor of ``B`` and the
        likelihood terms at ``g`` (R&W eq. 3.18 in the stable form of algorithm 3.1)."""
        log_phi, grad, W = self._likelihood_terms(g + m0, y)
        sw = W.clamp_min(0.0).sqrt()
        n = K.shape[-1]
        B = torch.eye(n, dtype=K.dtype) + sw[:, None] * K * sw[None, :]
        L = torch.linalg.cholesky(B)
        b = W * g + grad
        c = torch.cholesky_solve((sw * (K @ b)).unsqueeze(-1), L).squeeze(-1)
        a = b - sw * c
        return K @ a, a, L, sw

    def _evidence(self, K: Tensor, y: Tensor, m0: Tensor, g: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The Laplace log evidence (R&W eq. 3.32) at the mode reached by one differentiable Newton step from
        ``g``; also the new mode, ``a`` and the factor parts for prediction."""
        g_new, a, _, _ = self._newton_step(K, y, m0, g)
        log_phi, _, W = self._likelihood_terms(g_new + m0, y)
        sw = W.clamp_min(0.0).sqrt()
        B = torch.eye(K.shape[-1], dtype=K.dtype) + sw[:, None] * K * sw[None, :]
        L = torch.linalg.cholesky(B)
        log_q = -0.5 * (a * g_new).sum() + log_phi.sum() - torch.log(torch.diagonal(L)).sum()
        return log_q, g_new, L, sw

    def fit(self, U: Tensor, labels: Tensor) -> FeasibilityFit:
        """Fit to inputs ``U (n, d)`` (unit cube) and labels ``(n,)`` (1 success, 0 failure)."""
        cfg = self.config
        U = torch.as_tensor(U, dtype=torch.float64)
        labels = torch.as_tensor(labels, dtype=torch.float64).reshape(-1)
        if U.ndim != 2 or U.shape[0] != labels.shape[0]:
            raise ValueError(
                f"LaplaceGPClassifier.fit: inputs {tuple(U.shape)} and labels {tuple(labels.shape)}, "
                "expected (n, d) and (n,)"
            )
        n, d = U.shape
        y = 2.0 * labels - 1.0
        rate = (float(labels.sum()) + 1.0) / (n + 2.0)  # smoothed share of successes
        probit_rate = _inverse_ndtr(rate)
        log_ls = torch.full((d,), self.LENGTHSCALE_PRIOR[0], dtype=torch.float64, requires_grad=True)
        log_os = torch.tensor(self.OUTPUTSCALE_PRIOR[0], dtype=torch.float64, requires_grad=True)
        log_tr = torch.tensor(self.TREND_PRIOR[0], dtype=torch.float64, requires_grad=True)
        opt = torch.optim.Adam([log_ls, log_os, log_tr], lr=cfg.fit_lr)
        g = torch.zeros(n, dtype=torch.float64)
        jitter = 1e-8 * torch.eye(n, dtype=torch.float64)

        def parts():
            ls, os_ = log_ls.clamp(math.log(0.02), math.log(5.0)).exp(), log_os.clamp(-4.0, 5.0).exp()
            tr = log_tr.clamp(-6.0, 7.0).exp()
            # at the cube's centre, without data, the predictive P is Phi(m0 / sqrt(1 + os)): the smoothed share
            # of successes
            m0 = probit_rate * torch.sqrt(1.0 + os_)
            return ls, os_, tr, m0, _kernel(U, U, ls, os_, tr) + jitter * os_

        def log_prior():
            (ml, sl), (mo, so), (mt, st) = self.LENGTHSCALE_PRIOR, self.OUTPUTSCALE_PRIOR, self.TREND_PRIOR
            return (
                -0.5 * (((log_ls - ml) / sl) ** 2).sum()
                - 0.5 * ((log_os - mo) / so) ** 2
                - 0.5 * ((log_tr - mt) / st) ** 2
            )

        converged = False
        for _ in range(cfg.fit_steps):
            ls, os_, tr, m0, K = parts()
            with torch.no_grad():
                g, converged = self._mode(K.detach(), y, m0.detach(), g, cfg.newton_steps)
            log_q, _, _, _ = self._evidence(K, y, m0, g)
            loss = -(log_q + log_prior())
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            ls, os_, tr, m0, K = parts()
            g, converged = self._mode(K, y, m0, g, cfg.newton_steps)
            log_q, g, L, sw = self._evidence(K, y, m0, g)
            _, grad, _ = self._likelihood_terms(g + m0, y)
        self.U, self.lengthscale, self.outputscale, self.prior_mean = U, ls.detach(), os_.detach(), m0.detach()
        self.trend = tr.detach()
        self.grad, self.L, self.sw = grad, L, sw
        self.fitted = True
        return FeasibilityFit(
            n,
            int((labels < 0.5).sum()),
            self.lengthscale.tolist(),
            float(self.outputscale),
            float(self.trend),
            float(self.prior_mean),
            float(log_q),
            converged,
        )

    def latent(self, U: Tensor) -> tuple[Tensor, Tensor]:
        """Latent predictive mean and variance ``(...,)`` at ``U (..., d)`` (R&W algorithm 3.2)."""
        if not self.fitted:
            raise RuntimeError("LaplaceGPClassifier: fit() first")
        shape = U.shape[:-1]
        Uf = U.reshape(-1, U.shape[-1])
        ks = _kernel(self.U, Uf, self.lengthscale, self.outputscale, self.trend)  # (n, q)
        mean = self.prior_mean + self.grad @ ks
        v = torch.linalg.solve_triangular(self.L, self.sw[:, None] * ks, upper=False)
        prior_var = self.outputscale + self.trend * ((Uf - 0.5) ** 2).sum(-1)
        var = (prior_var - (v * v).sum(0)).clamp_min(1e-12)
        return mean.reshape(shape), var.reshape(shape)

    def latent_mean(self, U: Tensor) -> Tensor:
        """Latent predictive mean ``(...,)`` at ``U (..., d)`` alone (no variance: one kernel product)."""
        if not self.fitted:
            raise RuntimeError("LaplaceGPClassifier: fit() first")
        Uf = U.reshape(-1, U.shape[-1])
        ks = _kernel(self.U, Uf, self.lengthscale, self.outputscale, self.trend)  # (n, q)
        return (self.prior_mean + self.grad @ ks).reshape(U.shape[:-1])

    def latent_mean_grid(
        self, Uc: Tensor, Uz: Tensor, control_index: list[int], measurement_index: list[int]
    ) -> Tensor:
        """Latent predictive mean ``(..., C, M)`` on the product of controls ``Uc (..., C, dc)`` and settings
        ``Uz (M, dm)`` (unit cube; their columns of the joint input are ``control_index`` and
        ``measurement_index``): :meth:`latent_mean` on every (control, setting) pair, computed through the
        kernel's factorisation, ``exp(-|a|^2/2) = exp(-|a_c|^2/2) exp(-|a_z|^2/2)`` and a linear trend that is a
        sum over the two groups, so its cost is ``(C + M) n`` exponentials instead of ``C M n``."""
        if not self.fitted:
            raise RuntimeError("LaplaceGPClassifier: fit() first")
        ci, mi = list(control_index), list(measurement_index)
        ls, U = self.lengthscale, self.U
        g = self.grad  # (n,)
        exact = "donot_use_mm_for_euclid_dist"  # the distances as the joint kernel has them, not via a Gram matrix
        Kc = torch.exp(-0.5 * torch.cdist(Uc / ls[ci], U[:, ci] / ls[ci], compute_mode=exact) ** 2)  # (..., C, n)
        Kz = torch.exp(-0.5 * torch.cdist(Uz / ls[mi], U[:, mi] / ls[mi], compute_mode=exact) ** 2)  # (M, n)
        rbf = (Kc * g) @ Kz.transpose(-1, -2)  # (..., C, M)
        lin_c = (Uc - 0.5) @ ((U[:, ci] - 0.5).transpose(0, 1) @ g)  # (..., C)
        lin_z = (Uz - 0.5) @ ((U[:, mi] - 0.5).transpose(0, 1) @ g)  # (M,)
        return self.prior_mean + self.outputscale * rbf + self.trend * (lin_c.unsqueeze(-1) + lin_z)

    def probability(self, U: Tensor) -> Tensor:
        """``P(y = 1)`` ``(...,)`` at ``U (..., d)``: ``Phi(mean / sqrt(1 + var))``, the exact probit average."""
        mean, var = self.latent(U)
        return _ndtr(mean / torch.sqrt(1.0 + var))


class FeasibilityModel:
    """``P(success)`` of a measurement at joint points, learned from the outcomes so far and a known constraint.

    Args:
        domain: the joint domain.
        config: see :class:`FeasibilityConfig`.
        known: the problem's known constraint, joint points ``(n, d)`` (physical) -> ``(n,)`` bool
            (:attr:`multipoint.contract.problem.Capabilities.feasible`), or ``None``.

    Attributes:
        last_fit: how the latest fit went (:class:`FeasibilityFit`), ``None`` while nothing is learned.
    """

    def __init__(
        self,
        domain: JointDomain,
        config: FeasibilityConfig | None = None,
        known: Callable[[Tensor], Tensor] | None = None,
    ):
        self.domain = domain
        self.config = config or FeasibilityConfig()
        self.known = known
        self.classifier = LaplaceGPClassifier(self.config)
        self.last_fit: FeasibilityFit | None = None
        self._learned = False

    @property
    def active(self) -> bool:
        """Whether ``P(success)`` can differ from 1: enabled, and a failure seen or a known constraint declared."""
        return self.config.enabled and (self._learned or self.known is not None)

    def fit(self, X: Tensor, Y: Tensor) -> FeasibilityFit | None:
        """Fit to the measurements ``X (n, d)`` (physical) and observables ``Y (n, m)`` (a row with a
        non-finite value is a failure). Before the first failure nothing is fitted and ``None`` returned."""
        # fitted on the CPU whatever the optimiser's device: n is small and the fit is a sequential Newton loop
        X, Y = X.cpu(), Y.cpu()
        success = torch.isfinite(Y).all(-1)
        self._learned = bool(self.config.enabled and (~success).any())
        self.last_fit = self.classifier.fit(self.domain.to_unit(X), success.double()) if self._learned else None
        return self.last_fit

    def known_feasible(self, X: Tensor) -> Tensor:
        """The known constraint at ``X (..., d)`` as 0./1. ``(...,)`` (all ones without one)."""
        if self.known is None:
            return torch.ones(X.shape[:-1], dtype=X.dtype, device=X.device)
        flat = X.detach().reshape(-1, X.shape[-1])
        ok = torch.as_tensor(self.known(flat))
        if ok.shape != (flat.shape[0],):
            raise ValueError(
                f"Capabilities.feasible: returned shape {tuple(ok.shape)} for {flat.shape[0]} points, "
                f"expected ({flat.shape[0]},) booleans"
            )
        return ok.to(dtype=X.dtype, device=X.device).reshape(X.shape[:-1])

    def probability(self, X: Tensor) -> Tensor:
        """``P(success)`` ``(...,)`` at joint points ``X (..., d)`` (physical); exactly 1 while inactive;
        differentiable in ``X`` where learned."""
        if not self.active:
            return torch.ones(X.shape[:-1], dtype=X.dtype, device=X.device)
        # the classifier lives on the CPU (see fit); .cpu() and .to() keep the gradient in X
        p = (
            self.classifier.probability(self.domain.to_unit(X.cpu())).to(X.device)
            if self._learned
            else torch.ones(X.shape[:-1], dtype=X.dtype, device=X.device)
        )
        return p * self.known_feasible(X)

    def measurable(self, X: Tensor, threshold: float = 0.5) -> Tensor:
        """Whether a measurement at joint points ``X (..., d)`` (physical) is predicted to succeed: ``(...,)``
        bool, ``P(success) >= threshold`` and the known constraint met; all ``True`` while inactive.

        Not differentiable (a mask). At the default threshold 0.5 only the classifier's latent mean is needed
        (``Phi(mean / sqrt(1 + var)) >= 1/2`` exactly when ``mean >= 0``), which skips the variance's triangular
        solve: the virtual objective asks this of every setting of every scan it runs.
        """
        if not self.active:
            return torch.ones(X.shape[:-1], dtype=torch.bool, device=X.device)
        with torch.no_grad():
            ok = self.known_feasible(X) > 0.5
            if self._learned:
                U = self.domain.to_unit(X.detach().cpu())
                if threshold == 0.5:
                    learned = self.classifier.latent_mean(U) >= 0.0
                else:
                    learned = self.classifier.probability(U) >= threshold
                ok = ok & learned.to(X.device)
        return ok

    def measurable_grid(self, controls: Tensor, settings: Tensor, threshold: float = 0.5) -> Tensor:
        """:meth:`measurable` on the product of controls ``(..., C, dc)`` and settings ``(M, dm)`` (physical):
        ``(..., C, M)`` bool. At the default threshold through the classifier's factorised latent mean
        (:meth:`LaplaceGPClassifier.latent_mean_grid`), the fast path the virtual objective's scan grids take."""
        dom = self.domain
        lead, C, M = controls.shape[:-2], controls.shape[-2], settings.shape[0]
        if not self.active:
            return torch.ones(*lead, C, M, dtype=torch.bool, device=controls.device)
        if threshold != 0.5 or not self._learned:
            pts = dom.join(
                controls.unsqueeze(-2).expand(*lead, C, M, dom.dc), settings.to(controls).expand(*lead, C, M, dom.dm)
            )
            return self.measurable(pts, threshold)
        with torch.no_grad():
            Uc = dom.controls_to_unit(controls.detach().cpu())
            lo, hi = dom.measurement_bounds
            Uz = (settings.detach().cpu().to(torch.float64) - lo) / (hi - lo)
            ok = (
                self.classifier.latent_mean_grid(
                    Uc.to(torch.float64), Uz, list(dom.control_index), list(dom.measurement_index)
                )
                >= 0.0
            )
            if self.known is not None:
                pts = dom.join(
                    controls.detach().cpu().unsqueeze(-2).expand(*lead, C, M, dom.dc),
                    settings.detach().cpu().to(controls.dtype).expand(*lead, C, M, dom.dm),
                )
                ok = ok & (self.known_feasible(pts) > 0.5)
        return ok.to(controls.device)

    def scan_settings(self) -> Tensor:
        """The measurement settings ``(G, dm)`` a scan's success is averaged over: an even grid."""
        lo, hi = self.domain.measurement_bounds
        axes = [
            torch.linspace(float(a), float(b), self.config.scan_settings, dtype=torch.float64) for a, b in zip(lo, hi)
        ]
        return torch.cartesian_prod(*axes).reshape(-1, self.domain.dm)

    def scan_success(self, controls: Tensor) -> Tensor:
        """The expected share of a scan over the measurement range that succeeds at controls ``(..., dc)``:
        ``(...,)``, the mean of ``P(success)`` over :meth:`scan_settings`; exactly 1 while inactive."""
        if not self.active:
            return torch.ones(controls.shape[:-1], dtype=controls.dtype, device=controls.device)
        z = self.scan_settings().to(dtype=controls.dtype, device=controls.device)  # (G, dm)
        G = z.shape[0]
        pts = self.domain.join(
            controls.unsqueeze(-2).expand(*controls.shape[:-1], G, self.domain.dc),
            z.expand(*controls.shape[:-1], G, self.domain.dm),
        )
        return self.probability(pts).mean(-1)

    def describe_fit(self) -> dict | None:
        """The latest fit, JSON-ready (``None`` while nothing is learned)."""
        return None if self.last_fit is None else self.last_fit.describe(self.domain.names)
