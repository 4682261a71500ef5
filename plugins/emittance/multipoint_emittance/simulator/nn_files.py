"""Loader for the LCLS injector NN surrogate files that SLAC users have (not shipped: no licence).

Directory layout (see ``shared/reference/simulation.md``)::

    model.pt              a pickled torch.nn.Sequential, 16 inputs -> 5 outputs, float64
    input_pv_to_sim.pt    botorch AffineInputTransform: machine (PV) units -> simulation units
    input_sim_to_nn.pt    simulation units -> the network's min-max normalised inputs
    output_sim_to_nn.pt   simulation units -> normalised outputs (applied in reverse here)
    output_pv_to_sim.pt   machine units -> simulation units of the outputs (applied in reverse here)

An AffineInputTransform maps ``x -> (x - offset) / coefficient``. Files are read with
``torch.load(weights_only=True)`` and an allow-list of exactly the classes such files contain, so no
arbitrary code runs. The directory comes from the ``directory`` argument or ``MULTIPOINT_LCLS_NN_DIR``.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import torch
from botorch.models.transforms.input import AffineInputTransform
from torch import Tensor, nn

from .config import DiagnosticConfig
from .nn_source import NNInjectorSource

ENV_VAR = "MULTIPOINT_LCLS_NN_DIR"
FILES = ("model.pt", "input_pv_to_sim.pt", "input_sim_to_nn.pt", "output_sim_to_nn.pt", "output_pv_to_sim.pt")

#: The 16 inputs in the network's order, machine units. SOL1 / CQ1 / SQ1 are named as in the paper (the
#: PVs SOLN:IN20:121, QUAD:IN20:121, QUAD:IN20:122) and QE04 is the scan quad Q525. Two argument orders
#: circulate in public code that calls this network (SOL, SQ, CQ vs SOL, CQ, SQ): always go by name.
INPUT_NAMES = (
    "laser_radius_mm", "pulse_length_ps", "charge_pc", "SOL1", "CQ1", "SQ1",
    "L0A_voltage", "L0A_phase", "L0B_voltage", "L0B_phase",
    "QA01", "QA02", "QE01", "QE02", "QE03", "QE04",
)
OUTPUT_NAMES = ("sigma_x_m", "sigma_y_m", "sigma_z_m", "norm_emit_x_m", "norm_emit_y_m")

#: Simulation-per-machine-unit factors from the reference (sim = factor * machine): quads
#: b1_gradient [T/m] = -BCTRL [kG] * 0.1 / 0.108; SOL1 field scale; CQ01 / SQ01.
REFERENCE_PV_TO_SIM = {"SOL1": 0.51427, "CQ1": -0.4762, "SQ1": -0.4762, "QE04": -0.1 / 0.108}

ALLOWED_CLASSES = [nn.Sequential, nn.Linear, nn.ELU, nn.Dropout, AffineInputTransform]

OTR2 = DiagnosticConfig(kind="screen", name="OTRS:IN20:571", min_sigma_m=10e-6, max_sigma_m=3e-3)


def lcls_nn_architecture() -> nn.Sequential:
    """The published architecture (randomly initialised): 16-100-200-200-300-300-200-100-100-100-5, ELU,
    Dropout(0.05) after hidden layers 2-7, linear output, float64 (313,705 parameters)."""
    widths = (16, 100, 200, 200, 300, 300, 200, 100, 100, 100, 5)
    layers: list[nn.Module] = []
    for i in range(len(widths) - 1):
        layers.append(nn.Linear(widths[i], widths[i + 1]))
        if i < len(widths) - 2:
            layers.append(nn.ELU())
            if 1 <= i <= 6:
                layers.append(nn.Dropout(0.05))
    return nn.Sequential(*layers).double()


def resolve_directory(directory: str | os.PathLike | None) -> Path:
    """The NN directory from the argument or ``MULTIPOINT_LCLS_NN_DIR``; a clear error if missing."""
    raw = directory if directory is not None else os.environ.get(ENV_VAR)
    if not raw:
        raise FileNotFoundError(
            f"LCLS NN directory: none given; pass directory=... or set {ENV_VAR} to a folder holding {FILES}"
        )
    path = Path(raw).expanduser()
    missing = [f for f in FILES if not (path / f).is_file()]
    if missing:
        raise FileNotFoundError(f"LCLS NN directory {str(path)!r}: missing {missing}, expected all of {FILES}")
    return path


def _load(path: Path, expected: type) -> object:
    try:
        with torch.serialization.safe_globals(ALLOWED_CLASSES):
            obj = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:  # the unpickler's message names the class that is not allowed
        raise ValueError(f"{path}: could not be read with weights_only=True and the allow-list: {exc}") from exc
    if not isinstance(obj, expected):
        raise ValueError(f"{path}: holds a {type(obj).__name__}, expected a {expected.__name__}")
    return obj


def _width(t: AffineInputTransform) -> int:
    return int(t.coefficient.shape[-1])


class LCLSInjectorNN:
    """The LCLS injector NN in machine units: 16 named inputs -> 5 named outputs.

    Args:
        directory: folder with the five files; ``None`` reads ``MULTIPOINT_LCLS_NN_DIR``.
        reference: machine-unit values of the inputs that are held fixed (by name); every other fixed
            input sits at the centre of the network's training range.
    """

    def __init__(self, directory: str | os.PathLike | None = None, reference: dict[str, float] | None = None):
        self.directory = resolve_directory(directory)
        d = self.directory
        self.model: nn.Sequential = _load(d / "model.pt", nn.Sequential).double().eval()  # type: ignore[union-attr]
        self.in_pv_to_sim = _load(d / "input_pv_to_sim.pt", AffineInputTransform)
        self.in_sim_to_nn = _load(d / "input_sim_to_nn.pt", AffineInputTransform)
        self.out_sim_to_nn = _load(d / "output_sim_to_nn.pt", AffineInputTransform)
        self.out_pv_to_sim = _load(d / "output_pv_to_sim.pt", AffineInputTransform)
        self._check_shapes()
        self._check_conversions()
        self.reference = self._reference_inputs(reference or {})

    def _check_shapes(self) -> None:
        lin = [m for m in self.model if isinstance(m, nn.Linear)]
        if not lin or lin[0].in_features != len(INPUT_NAMES) or lin[-1].out_features != len(OUTPUT_NAMES):
            got = (lin[0].in_features, lin[-1].out_features) if lin else None
            raise ValueError(f"model.pt: (inputs, outputs)={got}, expected ({len(INPUT_NAMES)}, {len(OUTPUT_NAMES)})")
        for name, t, n in (("input_pv_to_sim", self.in_pv_to_sim, 16), ("input_sim_to_nn", self.in_sim_to_nn, 16),
                           ("output_sim_to_nn", self.out_sim_to_nn, 5), ("output_pv_to_sim", self.out_pv_to_sim, 5)):
            if _width(t) != n:
                raise ValueError(f"{name}.pt: transforms {_width(t)} columns, expected {n}")

    def _check_conversions(self) -> None:
        """Warn if the files' machine-to-simulation factors disagree with the published ones."""
        factor = 1.0 / self.in_pv_to_sim.coefficient.reshape(-1).double()
        for name, ref in REFERENCE_PV_TO_SIM.items():
            got = float(factor[INPUT_NAMES.index(name)])
            if abs(got - ref) > 0.01 * abs(ref):
                warnings.warn(f"input_pv_to_sim.pt: {name} factor {got:.5g}, the reference gives {ref:.5g}")

    def _reference_inputs(self, overrides: dict[str, float]) -> Tensor:
        unknown = sorted(set(overrides) - set(INPUT_NAMES))
        if unknown:
            raise ValueError(f"reference: unknown inputs {unknown}, expected names from {INPUT_NAMES}")
        with torch.no_grad():
            centre_nn = torch.full((1, 16), 0.5, dtype=torch.float64)
            centre = self.in_pv_to_sim.untransform(self.in_sim_to_nn.untransform(centre_nn))[0]
        for name, value in overrides.items():
            centre[INPUT_NAMES.index(name)] = float(value)
        return centre

    def predict(self, inputs: Tensor) -> Tensor:
        """Outputs ``(n, 5)`` (``OUTPUT_NAMES``, machine units) for inputs ``(n, 16)`` (``INPUT_NAMES``)."""
        x = torch.as_tensor(inputs, dtype=torch.float64)
        if x.ndim != 2 or x.shape[1] != 16:
            raise ValueError(f"inputs: shape {tuple(x.shape)}, expected (n, 16) columns {INPUT_NAMES}")
        with torch.no_grad():
            y = self.model(self.in_sim_to_nn.transform(self.in_pv_to_sim.transform(x)))
            return self.out_pv_to_sim.untransform(self.out_sim_to_nn.untransform(y))

    def inputs(self, controls: Tensor, quad_kg: Tensor) -> Tensor:
        """Full input rows ``(n, 16)``: the reference point with SOL1, CQ1, SQ1 and QE04 set by name."""
        x = self.reference.expand(controls.shape[0], 16).clone()
        for j, name in enumerate(("SOL1", "CQ1", "SQ1")):
            x[:, INPUT_NAMES.index(name)] = controls[:, j]
        x[:, INPUT_NAMES.index("QE04")] = quad_kg
        return x

    def sizes(self, controls: Tensor, quad_kg: Tensor) -> Tensor:
        """(sigma_x, sigma_y) ``(n, 2)`` in metres at OTR2."""
        return self.predict(self.inputs(controls, quad_kg))[:, :2]


def lcls_nn_files_source(
    directory: str | os.PathLike | None = None,
    reference: dict[str, float] | None = None,
    relative_noise: float = 0.1,
    seed: int = 0,
) -> NNInjectorSource:
    """A beam-size source over the user's LCLS NN files, with the paper's noise model at OTR2."""
    net = LCLSInjectorNN(directory, reference)
    diag = OTR2.model_copy(update={"relative_noise": DiagnosticConfig(relative_noise=relative_noise).relative_noise})
    return NNInjectorSource(net.sizes, diag, seed)
