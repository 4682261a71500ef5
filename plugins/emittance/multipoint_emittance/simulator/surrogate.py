"""The bundled NN surrogate of the LCLS-like simulator: (SOL1, CQ1, SQ1, Q5) -> (sigma_x, sigma_y) at WS02.

It plays the role of the paper's LCLS injector NN (a network whose beam sizes are only approximately
quadratic in Q5), but it is ours to ship: trained on :mod:`.injector` by :mod:`.train_surrogate`, which
regenerates ``multipoint_emittance/data/lcls_sim_surrogate.pt`` deterministically. The network predicts
``log(sigma / 1 m)`` from inputs scaled to [-1, 1] over the training box.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import torch
from torch import Tensor, nn

from .machines import LCLS
from .nn_source import NNInjectorSource

SURROGATE_FILE = "lcls_sim_surrogate.pt"
INPUT_NAMES = ("SOL1", "CQ1", "SQ1", "Q5")


def surrogate_network(hidden: int, depth: int) -> nn.Sequential:
    """MLP 4 -> hidden x depth (ELU) -> 2, float64."""
    layers: list[nn.Module] = [nn.Linear(4, hidden), nn.ELU()]
    for _ in range(depth - 1):
        layers += [nn.Linear(hidden, hidden), nn.ELU()]
    layers.append(nn.Linear(hidden, 2))
    return nn.Sequential(*layers).double()


def bundled_path() -> Path:
    """Where the shipped weights live."""
    return Path(str(resources.files("multipoint_emittance").joinpath("data", SURROGATE_FILE)))


class Surrogate:
    """The trained network with its input box and output scaling.

    Args:
        path: a file written by :func:`.train_surrogate.train` (default: the bundled one).
    """

    def __init__(self, path: str | Path | None = None):
        blob = torch.load(path or bundled_path(), weights_only=True, map_location="cpu")
        self.meta = {k: v for k, v in blob.items() if k != "state_dict"}
        self.net = surrogate_network(int(blob["hidden"]), int(blob["depth"]))
        self.net.load_state_dict(blob["state_dict"])
        self.net.eval()
        self.lower, self.upper = blob["input_lower"], blob["input_upper"]  # (4,) in machine units
        self.out_mean, self.out_std = blob["output_mean"], blob["output_std"]  # (2,) of log(sigma / m)

    def scale_inputs(self, controls: Tensor, quad_kg: Tensor) -> Tensor:
        """Inputs ``(n, 4)`` scaled to [-1, 1] over the training box."""
        x = torch.cat([controls, quad_kg[:, None]], -1)
        return 2.0 * (x - self.lower) / (self.upper - self.lower) - 1.0

    def sizes(self, controls: Tensor, quad_kg: Tensor) -> Tensor:
        """(sigma_x, sigma_y) ``(n, 2)`` in metres at the wire, for controls ``(n, 3)`` and Q5 ``(n,)`` kG."""
        y = self.net(self.scale_inputs(controls, quad_kg))
        return torch.exp(y * self.out_std + self.out_mean)


def lcls_surrogate_source(
    relative_noise: float = 0.1, seed: int = 0, path: str | Path | None = None
) -> NNInjectorSource:
    """A beam-size source over the bundled surrogate, with the LCLS wire's noise model and range."""
    diag = LCLS.diagnostic.model_validate({**LCLS.diagnostic.model_dump(), "relative_noise": relative_noise})
    return NNInjectorSource(Surrogate(path).sizes, diag, seed)
