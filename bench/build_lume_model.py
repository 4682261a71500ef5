"""Build a LUME-format injector model of our own, to run ``emittance-lcls-nn-files`` without the published files.

    python bench/build_lume_model.py OUT_DIR [--kind simulator] [--seed 0] [--steps 2500]
    python bench/build_lume_model.py OUT_DIR --kind traits [--seed 0]
    MULTIPOINT_LCLS_NN_DIR=OUT_DIR python bench/paper.py --problems emittance-lcls-nn-files ...

``--kind simulator`` (the default): a network trained on the LCLS-like linear-optics simulator
(:mod:`multipoint_emittance.simulator`, its screen moved to OTR2's 2.26 m) in the published model's
conventions: inputs named by PV (SOL1, CQ1, SQ1, QE04 in kG*m / kG, with ``default_value`` and
``value_range``), an ``input_pv_to_sim`` transform with ``reverse=True``, min-max transforms to and from the
network, outputs ``OTRS:IN20:571:XRMS`` / ``YRMS`` in ``um`` and ``norm_emit_x`` / ``norm_emit_y`` in ``m.rad``
(the simulator's own normalised emittances at the quad entrance) through an ``output_pv_to_sim`` with
``reverse=True``; written by lume-torch's own ``TorchModel.dump``. The emittance outputs come from a second
network of the same shape trained after the sizes' and joined to it block-diagonally, so the sizes are those
of the sizes-only network this script built before (to rounding) and its own emittance is close to the
simulator's. Like the published network its sizes are only approximately a parabola in Q525 (a fitted
emittance depends on the window), so its ground truth is the procedure of ``nn_truth.adaptive_truth_minimum``;
``nn_truth.network_truth`` is its own emittance. A few minutes on one thread.

``--kind traits``: the network of :mod:`multipoint_emittance.simulator.trait_network`, in the published
format (all 16 inputs, five outputs) with the published network's traits: the x waist beyond QE04's
``value_range`` at most controls, sizes 4-9% off a parabola, its own emittance about half the fitted one.
Constructed, not trained: seconds. Its benchmark needs the paper's scan range (bench/paper.py's docstring).

Deterministic for a seed and thread count.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from botorch.models.transforms.input import AffineInputTransform
from torch import nn

# (PV name, unit, default, value range, machine -> simulation factor); the quads' factor is the published
# b1_gradient [T/m] = -BCTRL [kG] x 0.1 / 0.108, SOL1's the published field scale 0.51427, CQ1/SQ1's -0.47619
INPUTS = [
    ("SOLN:IN20:121:BCTRL", "kG*m", 0.4725, (0.45, 0.4984), 0.51427),
    ("QUAD:IN20:121:BCTRL", "kG", 0.0, (-0.021, 0.021), -0.47619),
    ("QUAD:IN20:122:BCTRL", "kG", 0.0, (-0.021, 0.021), -0.47619),
    ("QUAD:IN20:525:BCTRL", "kG", -3.2184, (-7.558, -1.080), -0.1 / 0.108),
]
OUTPUTS = ["OTRS:IN20:571:XRMS", "OTRS:IN20:571:YRMS"]
EMITTANCE_OUTPUTS = ["norm_emit_x", "norm_emit_y"]  # the published config's names; unit m.rad
OTR2_DRIFT_M = 2.26


def training_data(n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Inputs ``(n, 4)`` uniform over the value ranges (machine units) and the simulator's sizes ``(n, 2)`` (m)."""
    lo = torch.tensor([i[3][0] for i in INPUTS], dtype=torch.float64)
    hi = torch.tensor([i[3][1] for i in INPUTS], dtype=torch.float64)
    x = lo + (hi - lo) * torch.rand(n, 4, generator=generator, dtype=torch.float64)
    return x, _optics().sizes(x[:, :3], x[:, 3])


def _optics():
    from multipoint_emittance.simulator import LCLS, InjectorOptics

    return InjectorOptics(LCLS.model_copy(update={"screen_drift_m": OTR2_DRIFT_M}))


def _mlp(width: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(4, width),
        nn.ELU(),
        nn.Linear(width, width),
        nn.ELU(),
        nn.Linear(width, width),
        nn.ELU(),
        nn.Linear(width, 2),
    ).double()


def _fit(net: nn.Module, z: torch.Tensor, target: torch.Tensor, untransform, steps: int) -> float:
    """Adam on the mean squared relative error of ``untransform(net(z))`` against ``target``; the last loss."""
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    weight = 1.0 / target  # relative error: the waist matters as much as the edges
    loss = torch.tensor(float("nan"))
    for _ in range(steps):
        opt.zero_grad()
        loss = (((untransform(net(z)) - target) * weight) ** 2).mean()
        loss.backward()
        opt.step()
        sched.step()
    return loss.item()


def block_diagonal(a: nn.Sequential, b: nn.Sequential) -> nn.Sequential:
    """One network computing ``a`` and ``b`` side by side from the same inputs: outputs ``(a's, b's)``.

    Both are ``Linear``/activation stacks of the same depth; the first layers are stacked, the later ones
    joined block-diagonally (zero weights between the two), so each output is its own network's.
    """
    layers = []
    for i, (la, lb) in enumerate(zip(a, b)):
        if not isinstance(la, nn.Linear):
            layers.append(type(la)())
            continue
        first = i == 0
        lin = nn.Linear(
            la.in_features if first else la.in_features + lb.in_features, la.out_features + lb.out_features
        ).double()
        with torch.no_grad():
            lin.weight.zero_()
            lin.weight[: la.out_features, : la.in_features] = la.weight
            lin.weight[la.out_features :, (0 if first else la.in_features) :] = lb.weight
            lin.bias.copy_(torch.cat([la.bias, lb.bias]))
        layers.append(lin)
    return nn.Sequential(*layers).double()


def build_traits(out: Path, seed: int = 0) -> dict:
    """The trait network (:func:`multipoint_emittance.simulator.trait_network.build_trait_network`), at the
    benchmark's size: 2 x 128 units along the waists, 384 along the controls, 40,000 points."""
    from multipoint_emittance.simulator.trait_network import build_trait_network

    return build_trait_network(out, seed=seed, n_u=128, n_c=384, n_train=40_000, n_check=4000)


def build(out: Path, seed: int = 0, steps: int = 2500, n: int = 8000, width: int = 48) -> dict:
    from lume_torch.models import TorchModel
    from lume_torch.variables import TorchScalarVariable

    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    x, sizes = training_data(n, g)
    factor = torch.tensor([i[4] for i in INPUTS], dtype=torch.float64)
    pv_to_sim = AffineInputTransform(d=4, coefficient=factor, offset=torch.zeros(4), reverse=True)
    xs = pv_to_sim.transform(x)
    sim_to_nn = AffineInputTransform(d=4, coefficient=xs.max(0).values - xs.min(0).values, offset=xs.min(0).values)
    out_lo, out_hi = sizes.min(0).values, sizes.max(0).values
    out_sim_to_nn = AffineInputTransform(d=2, coefficient=out_hi - out_lo, offset=out_lo)
    out_pv_to_sim = AffineInputTransform(d=2, coefficient=torch.full((2,), 1e-6), offset=torch.zeros(2), reverse=True)
    net = _mlp(width)
    z = sim_to_nn.transform(xs)
    t0 = time.perf_counter()
    loss = _fit(net, z, sizes, out_sim_to_nn.untransform, steps)
    net.eval()
    xv, sv = training_data(4000, g)
    # the emittance head: created after the sizes' network (whose initialisation is as before), trained on the
    # same inputs (no further draws) for the simulator's own normalised emittances, which depend on the controls
    emit = _optics().true_emittance(x[:, :3])
    e_lo, e_hi = emit.min(0).values, emit.max(0).values
    emit_sim_to_nn = AffineInputTransform(d=2, coefficient=e_hi - e_lo, offset=e_lo)
    head = _mlp(width)
    emit_loss = _fit(head, z, emit, emit_sim_to_nn.untransform, steps)
    head.eval()
    both = block_diagonal(net, head).eval()
    out_sim_to_nn = AffineInputTransform(
        d=4, coefficient=torch.cat([out_hi - out_lo, e_hi - e_lo]), offset=torch.cat([out_lo, e_lo])
    )
    out_pv_to_sim = AffineInputTransform(
        d=4, coefficient=torch.tensor([1e-6, 1e-6, 1.0, 1.0], dtype=torch.float64), offset=torch.zeros(4), reverse=True
    )
    with torch.no_grad():
        pv = out_sim_to_nn.untransform(both(sim_to_nn.transform(pv_to_sim.transform(xv))))
    rel = ((pv[:, :2] - sv) / sv).abs()
    ev = _optics().true_emittance(xv[:, :3])
    rel_e = ((pv[:, 2:] - ev) / ev).abs()
    inputs = [TorchScalarVariable(name=nm, unit=u, default_value=d, value_range=r) for nm, u, d, r, _ in INPUTS]
    outputs = [TorchScalarVariable(name=nm, unit="um") for nm in OUTPUTS] + [
        TorchScalarVariable(name=nm, unit="m.rad") for nm in EMITTANCE_OUTPUTS
    ]
    model = TorchModel(
        model=both,
        input_variables=inputs,
        output_variables=outputs,
        input_transformers=[pv_to_sim, sim_to_nn],
        output_transformers=[out_sim_to_nn, out_pv_to_sim],
    )
    out.mkdir(parents=True, exist_ok=True)
    model.dump(str(out / "model_config.yaml"))
    return dict(
        train_s=round(time.perf_counter() - t0, 1),
        loss=loss,
        emittance_loss=emit_loss,
        median_rel_error=rel.median(0).values.tolist(),
        p95_rel_error=rel.quantile(0.95, dim=0).tolist(),
        emittance_median_rel_error=rel_e.median(0).values.tolist(),
        emittance_p95_rel_error=rel_e.quantile(0.95, dim=0).tolist(),
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path)
    p.add_argument(
        "--kind",
        choices=("simulator", "traits"),
        default="simulator",
        help="trained on the linear-optics simulator, or constructed with the published network's traits",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=2500, help="training steps (--kind simulator)")
    args = p.parse_args()
    print(build(args.out, args.seed, args.steps) if args.kind == "simulator" else build_traits(args.out, args.seed))


if __name__ == "__main__":
    main()
