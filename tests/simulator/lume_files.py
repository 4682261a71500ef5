"""Files in the published LUME format of the LCLS injector surrogate, with our own (random or closed-form) networks.

The format follows GitHub slaclab/lcls_cu_injector_ml_model, lcls_cu_inj_model/resources/model_config.yaml:
the 16 inputs keyed by PV name with ``variable_class: TorchScalarVariable``, ``default_value``, ``read_only``,
``value_range`` and ``unit`` (values below rounded from that file), five outputs with the sizes in ``um`` (and
the published file's ``units:`` spelling on the last output), ``model: model.pt`` and four botorch
``AffineInputTransform`` files: ``input_pv_to_sim`` / ``output_pv_to_sim`` with ``reverse=True`` (float32
inputs), ``input_sim_to_nn`` / ``output_sim_to_nn`` min-max with ``reverse=False``. No published file is copied:
the networks are ours. A module of its own so that tests import it by a unique name.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import yaml
from botorch.models.transforms.input import AffineInputTransform

# the published config's inputs: (PV name, unit, default, value_range, read_only, machine -> simulation factor)
from multipoint_emittance.simulator.trait_network import INPUTS, NAMES
from torch import nn

OUTPUTS = [
    ("OTRS:IN20:571:XRMS", "um"),
    ("OTRS:IN20:571:YRMS", "um"),
    ("sigma_z", "m"),
    ("norm_emit_x", "m.rad"),
    ("norm_emit_y", "m.rad"),
]
PV_TO_SIM = torch.tensor([i[5] for i in INPUTS], dtype=torch.float64)
OUT_PV_TO_SIM = torch.tensor([1e-6, 1e-6, 1.0, 1.0, 1.0], dtype=torch.float64)  # um -> m for the sizes
# output min-max in simulation units (m, m, m, m rad, m rad): sizes ~ 300 um +- 100 um for O(1) network outputs
OUT_OFFSET = torch.tensor([3e-4, 1.2e-4, 1e-3, 5e-7, 5e-7], dtype=torch.float64)
OUT_SCALE = torch.tensor([1e-4, 4e-5, 1e-4, 1e-7, 1e-7], dtype=torch.float64)


def affine(coef, offset, reverse: bool, dtype=torch.float64) -> AffineInputTransform:
    c = torch.as_tensor(coef, dtype=dtype)
    t = AffineInputTransform(d=c.shape[-1], coefficient=c, offset=torch.as_tensor(offset, dtype=dtype), reverse=reverse)
    return t.eval()


def sim_minmax() -> tuple[torch.Tensor, torch.Tensor]:
    """Offset and width of each input's training range in simulation units (width 1 for a fixed input)."""
    lo = torch.tensor([i[3][0] for i in INPUTS], dtype=torch.float64) * PV_TO_SIM
    hi = torch.tensor([i[3][1] for i in INPUTS], dtype=torch.float64) * PV_TO_SIM
    lo, hi = torch.minimum(lo, hi), torch.maximum(lo, hi)
    width = torch.where(hi > lo, hi - lo, torch.ones_like(hi))
    return lo, width


def config_dict(units_typo: bool = True) -> dict:
    inputs = {
        name: dict(
            variable_class="TorchScalarVariable", default_value=default, read_only=ro, value_range=list(rng), unit=unit
        )
        for name, unit, default, rng, ro, _ in INPUTS
    }
    outputs = {name: dict(variable_class="TorchScalarVariable", unit=unit) for name, unit in OUTPUTS}
    if units_typo:
        outputs["norm_emit_y"] = dict(variable_class="TorchScalarVariable", units="m.rad")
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


def published_architecture(seed: int = 0) -> nn.Sequential:
    """A random network of the published shape (16-100-200-200-300-300-200-100-100-100-5, ELU, Dropout)."""
    from multipoint_emittance.simulator.nn_files import lcls_nn_architecture

    torch.manual_seed(seed)
    return lcls_nn_architecture()


def write_published_format(
    directory: Path, network: nn.Module | None = None, seed: int = 0, config: dict | None = None
) -> dict:
    """Write model_config.yaml, model.pt and the four transforms into ``directory``; return the parts."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    lo, width = sim_minmax()
    parts = {
        "model": network if network is not None else published_architecture(seed),
        "input_pv_to_sim": affine(PV_TO_SIM, torch.zeros(16), True, torch.float32),
        "input_sim_to_nn": affine(width, lo, False),
        "output_sim_to_nn": affine(OUT_SCALE, OUT_OFFSET, False),
        "output_pv_to_sim": affine(OUT_PV_TO_SIM, torch.zeros(5), True),
    }
    for name, obj in parts.items():
        torch.save(obj, directory / f"{name}.pt")
    (directory / "model_config.yaml").write_text(yaml.safe_dump(config or config_dict(), sort_keys=False))
    return parts


def hand_sizes_m(parts: dict, row: torch.Tensor) -> torch.Tensor:
    """The sizes (m) of one full input row ``(16,)`` in machine units, through the chain written out by hand:
    machine -> simulation (``x * factor``), min-max to the network's inputs, network, min-max back to metres."""
    lo, width = sim_minmax()
    z = (row * PV_TO_SIM.to(torch.float32).to(torch.float64) - lo) / width
    with torch.no_grad():
        y = parts["model"].eval()(z[None])[0]
    return (OUT_OFFSET + OUT_SCALE * y)[:2]


def defaults() -> torch.Tensor:
    return torch.tensor([i[2] for i in INPUTS], dtype=torch.float64)


class ParabolicBeam(nn.Module):
    """A closed-form "network": the published chain's inputs (min-max in simulation units) -> outputs whose
    sizes follow the thick-quad transport of a beam matrix exactly, with an emittance minimum in SOL1.

    Emittance per plane ``eps0 (1 + ((sol1 - sol1_best) / width)^2)`` at fixed Twiss (beta0, alpha0) at the
    quad entrance; sizes at the screen from :class:`~multipoint_emittance.optics.ScanOptics` of the beamline.
    """

    def __init__(
        self, optics, eps0=(2.0e-9, 1.6e-9), beta0=(5.0, 8.0), alpha0=(5.7, -3.3), sol1_best=0.4725, width=0.02
    ):
        super().__init__()
        self.optics, self.eps0, self.beta0, self.alpha0 = optics, eps0, beta0, alpha0
        self.sol1_best, self.width = sol1_best, width

    def beam(self, sol1: torch.Tensor, plane: int) -> torch.Tensor:
        eps = self.eps0[plane] * (1 + ((sol1 - self.sol1_best) / self.width) ** 2)
        b, a = self.beta0[plane], self.alpha0[plane]
        return torch.stack([b * eps, -a * eps, (1 + a * a) / b * eps], -1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        lo, width = sim_minmax()
        x = (z * width + lo) / PV_TO_SIM  # back to machine units
        sol1, q = x[..., NAMES.index("SOLN:IN20:121:BCTRL")], x[..., NAMES.index("QUAD:IN20:525:BCTRL")]
        out = []
        for p, plane in enumerate(("x", "y")):
            R = self.optics.matrices(q, plane)
            s = self.beam(sol1, p)
            r11, r12 = R[..., 0, 0], R[..., 0, 1]
            sig2 = r11 * r11 * s[..., 0] + 2 * r11 * r12 * s[..., 1] + r12 * r12 * s[..., 2]
            out.append(torch.sqrt(sig2))
        sizes = torch.stack(out, -1)
        rest = torch.zeros(*sizes.shape[:-1], 3, dtype=sizes.dtype)
        sim = torch.cat([sizes, OUT_OFFSET[2:] + rest], -1)
        return (sim - OUT_OFFSET) / OUT_SCALE

    def true_emittance(self, sol1: float) -> float:
        """Geometric-mean normalised emittance (m rad) at ``sol1``: the oracle."""
        e = [self.eps0[p] * (1 + ((sol1 - self.sol1_best) / self.width) ** 2) for p in (0, 1)]
        return math.sqrt(e[0] * e[1]) * self.optics.beta_gamma
