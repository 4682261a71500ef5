"""Regenerate the bundled surrogate: data from the LCLS-like simulator, training, validation error.

    python -m multipoint_emittance.simulator.train_surrogate            # train, print errors, no write
    python -m multipoint_emittance.simulator.train_surrogate --write    # also overwrite the bundled file

Deterministic for a given seed and thread count (the bundled file was written with OMP_NUM_THREADS=1, in
about 30 s; torch's CPU kernels may differ in the last bits across thread counts). Inputs are drawn uniformly over the
control box widened by 10 % and Q5 over the scan range
widened by 1 kG, so that a scan's edges are not extrapolation; targets are the noise-free sizes.
"""

from __future__ import annotations

import argparse
import time

import torch

from .injector import InjectorOptics
from .machines import LCLS
from .surrogate import INPUT_NAMES, bundled_path, surrogate_network


def training_box(widen: float = 0.1, quad_margin_kg: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower and upper input bounds ``(4,)`` (SOL1, CQ1, SQ1, Q5) in machine units."""
    lo = torch.tensor(
        [
            LCLS.sol1_bounds.lower,
            LCLS.corrector_bounds.lower,
            LCLS.corrector_bounds.lower,
            LCLS.scan_bounds.lower - quad_margin_kg,
        ],
        dtype=torch.float64,
    )
    hi = torch.tensor(
        [
            LCLS.sol1_bounds.upper,
            LCLS.corrector_bounds.upper,
            LCLS.corrector_bounds.upper,
            LCLS.scan_bounds.upper + quad_margin_kg,
        ],
        dtype=torch.float64,
    )
    pad = widen * (hi - lo) / 2
    pad[3] = 0.0
    return lo - pad, hi + pad


def make_data(n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` inputs ``(n, 4)`` uniform over the training box and log sizes ``(n, 2)`` from the simulator."""
    lo, hi = training_box()
    x = lo + (hi - lo) * torch.rand(n, 4, generator=generator, dtype=torch.float64)
    sizes = InjectorOptics(LCLS).sizes(x[:, :3], x[:, 3])
    return x, torch.log(sizes)


def train(
    seed: int = 0,
    n_train: int = 40_000,
    n_val: int = 10_000,
    steps: int = 6000,
    hidden: int = 64,
    depth: int = 3,
    batch: int = 1024,
    lr: float = 3e-3,
) -> dict:
    """Train the surrogate; returns the file contents (state dict, scalings, validation errors)."""
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    x_tr, y_tr = make_data(n_train, g)
    x_va, y_va = make_data(n_val, g)
    lo, hi = training_box()
    mean, std = y_tr.mean(0), y_tr.std(0)
    scale = lambda x: 2.0 * (x - lo) / (hi - lo) - 1.0  # noqa: E731
    u_tr, t_tr = scale(x_tr), (y_tr - mean) / std
    net = surrogate_network(hidden, depth)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for step in range(steps):
        idx = torch.randint(0, n_train, (batch,), generator=g)
        loss = ((net(u_tr[idx]) - t_tr[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        pred = net(scale(x_va)) * std + mean
    rel = (torch.exp(pred - y_va) - 1).abs()  # relative error of sigma
    errors = {
        "median": rel.median(0).values.tolist(),
        "p95": rel.quantile(0.95, dim=0).tolist(),
        "max": rel.max(0).values.tolist(),
    }
    return dict(
        state_dict=net.state_dict(),
        hidden=hidden,
        depth=depth,
        input_lower=lo,
        input_upper=hi,
        output_mean=mean,
        output_std=std,
        input_names=list(INPUT_NAMES),
        seed=seed,
        steps=steps,
        validation_relative_error=errors,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description="Train the bundled LCLS simulator surrogate.")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=6000)
    parser.add_argument("--write", action="store_true", help="overwrite the bundled weights file")
    args = parser.parse_args()
    t0 = time.perf_counter()
    blob = train(seed=args.seed, steps=args.steps)
    err = blob["validation_relative_error"]
    print(f"trained in {time.perf_counter() - t0:.1f} s")
    for k, (ex, ey) in err.items():
        print(f"validation relative error of sigma, {k:>6}: x {100 * ex:.3f} %  y {100 * ey:.3f} %")
    if args.write:
        torch.save(blob, bundled_path())
        print("wrote", bundled_path())


if __name__ == "__main__":
    main()
