"""A test network in the published LCLS injector surrogate's LUME format, with the published network's traits.

The published network (GitHub ``slaclab/lcls_cu_injector_ml_model``, ``lcls_cu_inj_model/resources/``) has no
licence, so neither it nor anything taken from its weights is shipped or used here. What is taken from it is
its *format*, from its ``model_config.yaml`` and its four transformer files:

- 16 inputs keyed by PV name, each ``variable_class: TorchScalarVariable`` with ``default_value`` (the
  operating point), ``value_range``, ``unit`` and ``read_only`` (:data:`INPUTS`, values rounded from that
  file); five outputs ``OTRS:IN20:571:XRMS`` / ``YRMS`` (``um``), ``sigma_z`` (``m``), ``norm_emit_x`` /
  ``norm_emit_y`` (``m.rad``) (:data:`OUTPUTS`);
- ``model: model.pt`` (a pickled ``torch.nn.Sequential``, float64), ``input_transformers: [input_pv_to_sim.pt,
  input_sim_to_nn.pt]``, ``output_transformers: [output_sim_to_nn.pt, output_pv_to_sim.pt]``: botorch
  ``AffineInputTransform`` s, the ``pv_to_sim`` ones with ``reverse=True``, float32, offset 0 (machine ->
  simulation units: the inputs' factors in :data:`INPUTS`, the outputs' ``1e-6`` for the sizes and ``1`` for the
  rest), the ``sim_to_nn`` ones min-max with ``reverse=False``, float64; ``output_format: tensor``,
  ``device: cpu``, ``fixed_model: true``.

And its *traits*, as measured through lume-torch on the paper's box (SOL1 0.46-0.485 kG m, CQ1 and SQ1 within
+-0.02 kG, the other inputs at their defaults). These are the project's own measurements of the published
files, not statements of its authors (unverified beyond those files):

(a) inside QE04's ``value_range`` [-7.558, -1.080] kG the x waist lies beyond the upper end at most controls
    (an x scan over that range sees one side of the parabola); over the paper's -6 ... 0 kG it is inside;
(b) sigma^2 of its sizes is a few percent off a parabola in Q5 (rms residual of a least-squares parabola over
    a 15-setting scan of -6 ... 0 kG, over the mean sigma^2: medians 3% in x and 5% in y, 90th percentiles
    8-9%; elsewhere quoted as "4-9% rms"), so a fitted emittance depends on the scan window;
(c) its own emittance outputs are about half of what a thick-quad fit of its sizes gives (median ratio 0.66
    over the 6 of 40 noise-free 15-setting scans of -6 ... 0 kG whose fit is valid, 0.55 over the 8 of 40
    41-setting ones; fits by other windows give 1.3-9x its own emittance), its own minimum sqrt(eps_nx eps_ny)
    near 0.56 um. Most of its fits over that range fail (a non-physical beam matrix).

:class:`TraitBeam` is a closed-form beam with those traits (every parameter a field, in stated units), and
:func:`build_trait_network` writes a network in the published format that reproduces it: constructed, not
trained. Its hidden layer is ``tanh`` of features it can represent exactly (the scan quad's distance to each
plane's waist, ``u = Q5 - q_waist(controls)``, which is affine in the inputs, and random directions in the
controls), its output layer is the least-squares fit of the logs of the sizes and emittances, and an ``ELU``
on negative arguments (``exp(h) - 1``) turns the logs back into values: ``nn.Sequential(Linear(16, H), Tanh(),
Linear(H, 4), ELU(), Linear(4, 5))``, classes the loader's allow-list reads with ``weights_only=True``. A few
seconds for a test network and for the benchmark's (2 s, 0.7 GB); deterministic for a seed and thread count.

The benchmark's network (``bench/build_lume_model.py --kind traits``), by the same measures on 60 random
controls of the box: (a) the x size still falls at QE04's upper end at 98% of them and an x fit over the
value_range fails at all, while over -6 ... 0 kG the x waist is inside at 98%; (b) medians 3.1% in x and
5.0% in y (90th percentiles 4.0%, 5.1%); (c) median ratio 0.47 (10-90%: 0.46-0.52; 0.48 and 0.42-0.57 as
first built, its own emittance smallest elsewhere in the box), with the fit valid at 59 of 60 (unlike the
published network's, so that the procedure's truth is defined); sizes at the defaults 264 um and 94 um (the
published network's: about 305 um and 124 um); its own minimum 0.548 um. Its
distortion is kept that small on purpose: at twice the amplitude the noise-free fit of the problem's
adaptive scan is more than 10% uncertain at most controls, and the procedure's truth
(``nn_truth.adaptive_truth_minimum``) is undefined there (on the published files it is defined at 5 of
125 grid points over -6 ... 0 kG, 2 inside the value_range: the project's measurement).

Unlike the published network, this one is built over Q5 in -8 ... 0.5 kG (:data:`Q_SAMPLE_KG`), so beyond
QE04's declared ``value_range`` its sizes are the closed form's, not an extrapolation; the declared range is the
published one, so the problem still refuses to scan there unless asked (``allow_outside_value_range``).

    python bench/build_lume_model.py OUT_DIR --kind traits      # the benchmark's network (seconds)
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import yaml
from botorch.models.transforms.input import AffineInputTransform
from torch import Tensor, nn

from ..optics import integrated_strength
from .injector import CONTROL_NAMES

#: (PV name, unit, default_value, value_range, read_only, machine -> simulation factor), in the published
#: config's order; values rounded from its model_config.yaml and input_pv_to_sim.pt (coefficients)
INPUTS = [
    ("CAMR:IN20:186:R_DIST", "um", 423.8678, (210.2125, 499.9996), True, 1e-3),
    ("Pulse_length", "ps", 1.85505, (1.81818, 7.27186), True, 1.65),
    ("FBCK:BCI0:1:CHRG_S", "pC", 0.25, (0.25, 0.25), True, 1000.0),
    ("SOLN:IN20:121:BCTRL", "kG*m", 0.47797, (0.37741, 0.49838), False, 0.51427),
    ("QUAD:IN20:121:BCTRL", "kG", -0.0014992, (-0.020984, 0.020999), False, -0.47619),
    ("QUAD:IN20:122:BCTRL", "kG", -0.0006873, (-0.020999, 0.020999), False, -0.47619),
    ("ACCL:IN20:300:L0A_ADES", "MV", 58.0, (58.0, 58.0), True, 1e6),
    ("ACCL:IN20:300:L0A_PDES", "deg", -9.53597, (-24.9987, 9.99175), False, 1.0),
    ("ACCL:IN20:400:L0B_ADES", "MV", 70.0, (70.0, 70.0), True, 1e6),
    ("ACCL:IN20:400:L0B_PDES", "deg", 9.85566, (-24.9997, 9.99890), False, 1.0),
    ("QUAD:IN20:361:BCTRL", "kG", -2.00059, (-4.31805, -1.08004), False, -0.1 / 0.108),
    ("QUAD:IN20:371:BCTRL", "kG", 2.00059, (1.09135, 4.30968), False, -0.1 / 0.108),
    ("QUAD:IN20:425:BCTRL", "kG", -1.08076, (-7.55976, -1.08076), False, -0.1 / 0.108),
    ("QUAD:IN20:441:BCTRL", "kG", -0.179388, (-1.07822, 7.55988), False, -0.1 / 0.108),
    ("QUAD:IN20:511:BCTRL", "kG", 2.85217, (-1.07925, 7.55829), False, -0.1 / 0.108),
    ("QUAD:IN20:525:BCTRL", "kG", -3.2184, (-7.55793, -1.08003), False, -0.1 / 0.108),
]
NAMES = [i[0] for i in INPUTS]
#: the published outputs in order: (name, unit, machine -> simulation factor of output_pv_to_sim)
OUTPUTS = [
    ("OTRS:IN20:571:XRMS", "um", 1e-6),
    ("OTRS:IN20:571:YRMS", "um", 1e-6),
    ("sigma_z", "m", 1.0),
    ("norm_emit_x", "m.rad", 1.0),
    ("norm_emit_y", "m.rad", 1.0),
]
#: the inputs the network depends on (the controls, then the scan quad); the others have zero weights
CONTROL_PVS = ("SOLN:IN20:121:BCTRL", "QUAD:IN20:121:BCTRL", "QUAD:IN20:122:BCTRL")
SCAN_PV = "QUAD:IN20:525:BCTRL"
#: the region the network is built over (machine units): a margin around the paper's box, and Q5 past both
#: ends of QE04's value_range and of the paper's -6 ... 0 kG
CONTROL_SAMPLE = ((0.45, 0.4984), (-0.021, 0.021), (-0.021, 0.021))
Q_SAMPLE_KG = (-8.0, 0.5)
#: sigma_z is not modelled: a constant (m)
SIGMA_Z_M = 6.0e-4
#: OTR2 drift (m) and Q525 length (m), as in the project's lcls-otr2 beamline (slaclab/PyEmittance's
#: LCLS_OTR2 beamline_info.json), and the beam energy (eV) there; the closed form's thin lens sits at the
#: quad's centre
DRIFT_M, QUAD_LENGTH_M, ENERGY_EV = 2.26, 0.108, 135e6


@dataclass(frozen=True)
class TraitBeam:
    """A closed-form beam at OTR2 with the published network's traits (a)-(c) (module docstring).

    Controls enter as ``t = ((SOL1 - sol1_centre) / sol1_half, CQ1 / corrector_half, SQ1 / corrector_half)``,
    ``t`` in [-1, 1]^3 over the paper's box. Per plane ``p`` (x, y), with ``u = Q5 - q_waist_p(t)`` (kG):

        sigma_p^2 = amp_p(t) (u^2 + w_p^2) (1 + distortion_p sin(pi u / distortion_half_period_kg + phase_p))
        q_waist_p(t) = waist_kg_p + waist_slope_kg_p . t
        eps_fit_p(t) = fit_emittance_um_p 1e-6 (1 + G(t - fit_centre)),  G(d) = sum_i growth_i d_i^2
                       + growth_cq d_1 d_2

    ``amp_p`` is the amplitude at which a thin lens at the quad's centre, ``D = DRIFT_M + QUAD_LENGTH_M / 2``
    before the screen, gives an undistorted beam the normalised emittance ``eps_fit_p`` (m rad):
    ``amp_p = eps_fit_p / (beta gamma) D^2 kappa / w_p`` with ``kappa`` the integrated strength per kG; a
    thick-quad fit of the undistorted sizes gives it to about 3%. The network's own emittance outputs are
    ``own_ratio eps_fit_p(t)`` with ``fit_centre`` moved to ``own_centre``. By default the two centres are one:
    the own emittance is about half the fitted one at every control (trait (c)), so the two truths share their
    optimum up to the distortion's pull on the fit. Whether the published network's two optima coincide cannot
    be measured: over -6 ... 0 kG its noise-free adaptive scan is valid at 15 of 343 grid points of the paper's
    box (7 per axis), where its own emittance ranks as the fitted one does (Spearman 0.77) at 0.16-0.58 of it
    (the project's measurement; unverified beyond those files). A different ``own_centre`` builds a network
    whose truths disagree, where no optimiser of the measured objective reaches the own minimum.

    Attributes:
        fit_emittance_um: (x, y) normalised emittance at the fitted-emittance minimum (um, i.e. mm mrad).
        fit_centre, own_centre: where in ``t`` the fitted and the own emittance are smallest.
        growth: (SOL1, CQ1, SQ1) weights of the quadratic growth; growth_cq: the CQ1 x SQ1 term.
        own_ratio: own emittance over the undistorted fitted one at equal growth.
        waist_kg, waist_slope_kg: the waists' Q5 (kG) at ``t = 0`` and their change per unit ``t`` (x, y).
        waist_width_kg: ``w_p`` (kG): sigma^2 doubles ``w_p`` from the waist.
        distortion, distortion_half_period_kg, distortion_phase: the multiplicative departure from a parabola.
    """

    fit_emittance_um: tuple[float, float] = (1.2, 1.0)
    fit_centre: tuple[float, float, float] = (0.1, 0.3, -0.4)
    own_centre: tuple[float, float, float] = (0.1, 0.3, -0.4)
    growth: tuple[float, float, float] = (0.5, 0.4, 0.4)
    growth_cq: float = 0.1
    own_ratio: float = 0.5
    waist_kg: tuple[float, float] = (-0.7, -4.2)
    waist_slope_kg: tuple[tuple[float, float, float], tuple[float, float, float]] = (
        (0.45, 0.15, 0.0),
        (0.5, 0.0, -0.15),
    )
    waist_width_kg: tuple[float, float] = (0.67, 0.555)
    distortion: tuple[float, float] = (0.1, 0.1)
    distortion_half_period_kg: tuple[float, float] = (3.0, 3.0)
    distortion_phase: tuple[float, float] = (0.0, 0.0)
    sol1_centre: float = 0.4725
    sol1_half: float = 0.0125
    corrector_half: float = 0.02

    # -- coordinates -------------------------------------------------------------------------------------
    def t_affine(self) -> tuple[Tensor, Tensor]:
        """``(M (3, 3), c (3,))`` with ``t = controls @ M.T + c`` (controls SOL1, CQ1, SQ1 in machine units)."""
        M = torch.diag(
            torch.tensor([1 / self.sol1_half, 1 / self.corrector_half, 1 / self.corrector_half], dtype=torch.float64)
        )
        c = torch.tensor([-self.sol1_centre / self.sol1_half, 0.0, 0.0], dtype=torch.float64)
        return M, c

    def t(self, controls: Tensor) -> Tensor:
        """Normalised controls ``(n, 3)`` from ``(n, 3)`` (SOL1 kG m, CQ1 kG, SQ1 kG)."""
        M, c = self.t_affine()
        return torch.as_tensor(controls, dtype=torch.float64) @ M.T + c

    def waist_kg_at(self, controls: Tensor) -> Tensor:
        """``q_waist`` per plane ``(n, 2)`` (kG): where ``u = 0``, the closed form's waist before distortion."""
        t = self.t(controls)
        slope = torch.tensor(self.waist_slope_kg, dtype=torch.float64)  # (2, 3)
        return torch.tensor(self.waist_kg, dtype=torch.float64) + t @ slope.T

    def _growth(self, t: Tensor, centre) -> Tensor:
        d = t - torch.tensor(centre, dtype=torch.float64)
        g = torch.tensor(self.growth, dtype=torch.float64)
        return (g * d**2).sum(-1) + self.growth_cq * d[..., 1] * d[..., 2]

    # -- the beam ----------------------------------------------------------------------------------------
    def fit_emittance(self, controls: Tensor) -> Tensor:
        """The undistorted beam's normalised emittances ``(n, 2)`` (m rad): what a fit would give without the
        distortion (and up to the thin-lens approximation)."""
        grow = 1 + self._growth(self.t(controls), self.fit_centre)
        return torch.tensor(self.fit_emittance_um, dtype=torch.float64) * 1e-6 * grow[:, None]

    def own_emittance(self, controls: Tensor) -> Tensor:
        """The network's own emittance outputs ``(n, 2)`` (m rad)."""
        grow = 1 + self._growth(self.t(controls), self.own_centre)
        return self.own_ratio * torch.tensor(self.fit_emittance_um, dtype=torch.float64) * 1e-6 * grow[:, None]

    def own_minimum(self) -> tuple[Tensor, float]:
        """The own emittance's minimum over all ``t`` (both planes share the growth): controls ``(3,)`` and
        ``sqrt(eps_nx eps_ny)`` (m rad). Inside the paper's box for the defaults."""
        M, c = self.t_affine()
        t = torch.tensor(self.own_centre, dtype=torch.float64)
        controls = torch.linalg.solve(M, t - c)
        e = self.own_emittance(controls[None])[0]
        return controls, float(torch.sqrt(e[0] * e[1]))

    def log_sizes(self, controls: Tensor, q_kg: Tensor) -> Tensor:
        """``log(sigma / 1 m)`` ``(n, 2)`` at controls ``(n, 3)`` and Q5 settings ``(n,)`` (kG)."""
        q = torch.as_tensor(q_kg, dtype=torch.float64).reshape(-1)
        u = q[:, None] - self.waist_kg_at(controls)
        w = torch.tensor(self.waist_width_kg, dtype=torch.float64)
        a = torch.tensor(self.distortion, dtype=torch.float64)
        half = torch.tensor(self.distortion_half_period_kg, dtype=torch.float64)
        phase = torch.tensor(self.distortion_phase, dtype=torch.float64)
        log_amp = torch.log(self.fit_emittance(controls) / _beta_gamma() * _D**2 * _KAPPA / w)
        s2 = log_amp + torch.log(u**2 + w**2) + torch.log1p(a * torch.sin(math.pi * u / half + phase))
        return 0.5 * s2

    def sizes(self, controls: Tensor, q_kg: Tensor) -> Tensor:
        """rms sizes ``(n, 2)`` (m) at OTR2."""
        return torch.exp(self.log_sizes(controls, q_kg))


def _beta_gamma() -> float:
    from ..optics import relativistic_beta_gamma

    beta, gamma = relativistic_beta_gamma(ENERGY_EV)
    return beta * gamma


_D = DRIFT_M + QUAD_LENGTH_M / 2
_KAPPA = float(integrated_strength(1.0, ENERGY_EV))


# -- the network ------------------------------------------------------------------------------------------


def _affine(coef: Tensor, offset: Tensor, reverse: bool, dtype: torch.dtype) -> AffineInputTransform:
    t = AffineInputTransform(d=coef.shape[-1], coefficient=coef.to(dtype), offset=offset.to(dtype), reverse=reverse)
    return t.eval()


def input_transforms() -> tuple[AffineInputTransform, AffineInputTransform]:
    """``input_pv_to_sim`` (``reverse=True``, float32, the factors of :data:`INPUTS`) and ``input_sim_to_nn``
    (min-max over each input's ``value_range`` in simulation units; width 1 for a fixed input; float64)."""
    factor = torch.tensor([i[5] for i in INPUTS], dtype=torch.float64)
    pv_to_sim = _affine(factor, torch.zeros(16), True, torch.float32)
    f = pv_to_sim.coefficient.to(torch.float64)  # the float32 factors the chain really multiplies by
    lo = torch.tensor([i[3][0] for i in INPUTS], dtype=torch.float64) * f
    hi = torch.tensor([i[3][1] for i in INPUTS], dtype=torch.float64) * f
    lo, hi = torch.minimum(lo, hi), torch.maximum(lo, hi)
    width = torch.where(hi > lo, hi - lo, torch.ones_like(hi))
    return pv_to_sim, _affine(width, lo, False, torch.float64)


def _machine_to_z(pv_to_sim: AffineInputTransform, sim_to_nn: AffineInputTransform) -> tuple[Tensor, Tensor]:
    """``(a (16,), b (16,))`` with ``z = a * x + b``: machine units to the network's inputs, as the chain does."""
    f = pv_to_sim.coefficient.reshape(-1).to(torch.float64)
    width = sim_to_nn.coefficient.reshape(-1).to(torch.float64)
    lo = sim_to_nn.offset.reshape(-1).to(torch.float64)
    return f / width, -lo / width


def config_dict() -> dict:
    """``model_config.yaml`` in the published layout (variables keyed by name)."""
    inputs = {
        name: dict(
            variable_class="TorchScalarVariable", default_value=default, read_only=ro, value_range=list(rng), unit=unit
        )
        for name, unit, default, rng, ro, _ in INPUTS
    }
    outputs = {name: dict(variable_class="TorchScalarVariable", unit=unit) for name, unit, _ in OUTPUTS}
    return dict(
        model_class="TorchModel",
        input_variables=inputs,
        output_variables=outputs,
        model="model.pt",
        input_transformers=["input_pv_to_sim.pt", "input_sim_to_nn.pt"],
        output_transformers=["output_sim_to_nn.pt", "output_pv_to_sim.pt"],
        output_format="tensor",
        device="cpu",
        fixed_model=True,
    )


def sample_inputs(n: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """Controls ``(n, 3)`` uniform over :data:`CONTROL_SAMPLE` and Q5 ``(n,)`` uniform over :data:`Q_SAMPLE_KG`."""
    lo = torch.tensor([r[0] for r in CONTROL_SAMPLE] + [Q_SAMPLE_KG[0]], dtype=torch.float64)
    hi = torch.tensor([r[1] for r in CONTROL_SAMPLE] + [Q_SAMPLE_KG[1]], dtype=torch.float64)
    x = lo + (hi - lo) * torch.rand(n, 4, generator=generator, dtype=torch.float64)
    return x[:, :3], x[:, 3]


def _features(beam: TraitBeam, n_u: int, n_c: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """First-layer pre-activations as affine maps of (SOL1, CQ1, SQ1, Q5) in machine units: ``(W (H, 4), b (H,))``.

    Per plane ``n_u`` features ``(u - centre) / scale`` (centres evenly over the sampled ``u``, scales cycling
    through 0.25, 0.5, 1, 2 kG) and ``n_c`` random directions ``v . t + c`` in the normalised controls.
    """
    M, c = beam.t_affine()
    slope = torch.tensor(beam.waist_slope_kg, dtype=torch.float64)
    rows, bias = [], []
    for p in range(2):  # u_p = Q5 - waist_kg_p - slope_p . (M x + c)
        du = torch.cat([-(slope[p] @ M), torch.ones(1, dtype=torch.float64)])
        u0 = -beam.waist_kg[p] - float(slope[p] @ c)
        centres = torch.linspace(
            Q_SAMPLE_KG[0] - beam.waist_kg[p] - 2.0, Q_SAMPLE_KG[1] - beam.waist_kg[p] + 2.0, n_u, dtype=torch.float64
        )
        scales = torch.tensor([0.25, 0.5, 1.0, 2.0], dtype=torch.float64).repeat(n_u // 4 + 1)[:n_u]
        for centre, scale in zip(centres, scales):
            rows.append(du / scale)
            bias.append((u0 - centre) / scale)
    v = torch.randn(n_c, 3, generator=generator, dtype=torch.float64)
    cb = 2.0 * (2 * torch.rand(n_c, generator=generator, dtype=torch.float64) - 1)
    for i in range(n_c):
        rows.append(torch.cat([v[i] @ M, torch.zeros(1, dtype=torch.float64)]))
        bias.append(v[i] @ c + cb[i])
    return torch.stack(rows), torch.stack([torch.as_tensor(b, dtype=torch.float64) for b in bias])


def build_network(
    beam: TraitBeam | None = None,
    seed: int = 0,
    n_u: int = 64,
    n_c: int = 96,
    n_train: int = 8000,
    ridge: float = 1e-10,
) -> tuple[nn.Sequential, dict]:
    """The network and its four transforms (``parts``): see the module docstring.

    Args:
        beam: the closed form to reproduce (default :class:`TraitBeam`).
        seed: of the training sample and the random control directions.
        n_u: hidden units per plane along ``u``; n_c: hidden units along random control directions
            (hidden width ``H = 2 n_u + n_c``).
        n_train: points of the least-squares fit (uniform over :data:`CONTROL_SAMPLE` x :data:`Q_SAMPLE_KG`).
        ridge: the fit's ridge, relative to the mean diagonal of the normal equations.

    Returns:
        ``(network, parts)``: ``parts`` holds ``model`` and the transforms ``input_pv_to_sim``,
        ``input_sim_to_nn``, ``output_sim_to_nn``, ``output_pv_to_sim`` (what :func:`write` saves).
    """
    beam = beam or TraitBeam()
    g = torch.Generator().manual_seed(seed)
    pv_to_sim, sim_to_nn = input_transforms()
    a, b = _machine_to_z(pv_to_sim, sim_to_nn)
    cols = [NAMES.index(n) for n in (*CONTROL_PVS, SCAN_PV)]
    W4, b4 = _features(beam, n_u, n_c, g)  # affine in the 4 machine inputs
    controls, q = sample_inputs(n_train, g)
    x4 = torch.cat([controls, q[:, None]], -1)
    F = torch.tanh(x4 @ W4.T + b4)
    F = torch.cat([F, torch.ones(n_train, 1, dtype=torch.float64)], -1)
    own = beam.own_emittance(controls)
    logs = torch.cat([beam.log_sizes(controls, q), torch.log(own)], -1)  # (n, 4): log sigma_x, sigma_y, eps_x, eps_y
    ref = logs.max(0).values + 0.5  # h = log(value) - ref < 0 on the sample: the ELU's exponential side
    target = logs - ref
    A = F.T @ F
    A = A + ridge * A.diagonal().mean() * torch.eye(A.shape[0], dtype=torch.float64)
    coef = torch.linalg.solve(A, F.T @ target)  # (H + 1, 4)
    h = F @ coef
    if not bool((h < 0).all()):
        raise RuntimeError(
            f"trait network: a fitted log-output reached {float(h.max()):.3g} >= 0 on its own sample; "
            "the ELU would leave its exponential side (raise the margin in build_network)"
        )
    H = W4.shape[0]
    first = nn.Linear(16, H).double()
    second = nn.Linear(H, 4).double()
    last = nn.Linear(4, 5).double()
    with torch.no_grad():
        # x_j = (z_j - b_j) / a_j for the four inputs used; zero weight on the others
        Wz = torch.zeros(H, 16, dtype=torch.float64)
        Wz[:, cols] = W4 / a[cols]
        first.weight.copy_(Wz)
        first.bias.copy_(b4 - (W4 * (b[cols] / a[cols])).sum(-1))
        second.weight.copy_(coef[:-1].T)
        second.bias.copy_(coef[-1] + 0.0)
        # values in simulation units (m, m, m, m rad, m rad) and their min-max
        values = torch.stack(
            [
                torch.exp(logs[:, 0]),
                torch.exp(logs[:, 1]),
                torch.full((n_train,), SIGMA_Z_M, dtype=torch.float64),
                own[:, 0],
                own[:, 1],
            ],
            -1,
        )
        off = values.min(0).values
        width = values.max(0).values - off
        width = torch.where(width > 0, width, torch.full_like(width, SIGMA_Z_M))
        scale = torch.exp(ref)  # value_k = scale_k (ELU(h_k) + 1)
        lw = torch.zeros(5, 4, dtype=torch.float64)
        lb = torch.zeros(5, dtype=torch.float64)
        for k, out in ((0, 0), (1, 1), (2, 3), (3, 4)):
            lw[out, k] = scale[k] / width[out]
            lb[out] = (scale[k] - off[out]) / width[out]
        lb[2] = (SIGMA_Z_M - off[2]) / width[2]
        last.weight.copy_(lw)
        last.bias.copy_(lb)
    net = nn.Sequential(first, nn.Tanh(), second, nn.ELU(), last).double().eval()
    out_factor = torch.tensor([o[2] for o in OUTPUTS], dtype=torch.float64)
    parts = dict(
        model=net,
        input_pv_to_sim=pv_to_sim,
        input_sim_to_nn=sim_to_nn,
        output_sim_to_nn=_affine(width, off, False, torch.float64),
        output_pv_to_sim=_affine(out_factor, torch.zeros(5), True, torch.float32),
    )
    return net, parts


def write(directory: str | Path, parts: dict) -> Path:
    """Write ``model_config.yaml``, ``model.pt`` and the four transforms into ``directory``; the config's path."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    for name, obj in parts.items():
        torch.save(obj, d / f"{name}.pt")
    path = d / "model_config.yaml"
    path.write_text(yaml.safe_dump(config_dict(), sort_keys=False))
    return path


def build_trait_network(
    directory: str | Path,
    beam: TraitBeam | None = None,
    seed: int = 0,
    n_u: int = 64,
    n_c: int = 96,
    n_train: int = 8000,
    n_check: int = 2000,
) -> dict:
    """Build (:func:`build_network`), write (:func:`write`) and check the network through the LUME loader.

    The check reads the files back with :func:`.lume_model.load_torch_model` (``weights_only=True``) and
    compares the loader's sizes (m) and own emittances (m rad) with :class:`TraitBeam` at ``n_check`` fresh
    points of the build region. Returns a JSON-ready report: the build's settings, seconds, and the relative
    errors (median, 99th percentile, max) of sizes and emittances.
    """
    from .lume_model import LumeInjector, load_lume_map, load_torch_model

    beam = beam or TraitBeam()
    t0 = time.perf_counter()
    _, parts = build_network(beam, seed, n_u, n_c, n_train)
    config = write(directory, parts)
    seconds = time.perf_counter() - t0
    injector = LumeInjector(load_torch_model(config), load_lume_map("lcls-cu-injector"))
    g = torch.Generator().manual_seed(seed + 1_000_003)
    controls, q = sample_inputs(n_check, g)
    rel_s = (injector.sizes(controls, q) / beam.sizes(controls, q) - 1).abs()
    rel_e = (injector.network_emittances(controls) / beam.own_emittance(controls) - 1).abs()

    def stats(r: Tensor) -> dict:
        return dict(
            median=r.median(0).values.tolist(), p99=r.quantile(0.99, dim=0).tolist(), max=r.max(0).values.tolist()
        )

    return dict(
        config=str(config),
        seed=seed,
        n_u=n_u,
        n_c=n_c,
        n_train=n_train,
        build_s=round(seconds, 2),
        size_rel_error=stats(rel_s),
        emittance_rel_error=stats(rel_e),
        beam=asdict(beam),
        controls=list(CONTROL_NAMES),
    )
