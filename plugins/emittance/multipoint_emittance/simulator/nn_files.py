"""The user's LCLS injector NN files as a beam-size source (the published network has no licence: not shipped).

The files are the LUME model of GitHub ``slaclab/lcls_cu_injector_ml_model`` (``lcls_cu_inj_model/resources/``:
``model_config.yaml``, ``model.pt`` and four botorch ``AffineInputTransform`` files), or any LUME injector model
with a map (:mod:`.lume_model`). They are read through ``lume-torch`` (the ``lume`` extra) from the folder or
the config's path given as ``directory``, else from ``$MULTIPOINT_LCLS_NN_DIR``. The network predicts the rms
sizes at OTR2 (``OTRS:IN20:571``); :data:`OTR2` gives the screen's measurable range.
"""

from __future__ import annotations

import os

import numpy as np
import torch
from torch import Tensor, nn

from ..source import BeamSizes
from .config import DiagnosticConfig
from .diagnostic import observe
from .lume_model import ENV_VAR, LumeInjector, load_lume_map, load_torch_model
from .nn_source import NNInjectorSource

__all__ = ["ENV_VAR", "OTR2", "LumeSource", "lcls_nn_architecture", "lcls_nn_files_source"]

#: the OTR2 screen's measurable range; unverified: the project's assumption, no public source gives it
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


class LumeSource(NNInjectorSource):
    """:class:`NNInjectorSource` over a :class:`~.lume_model.LumeInjector` (controls in the beamline's order).

    ``true_beam_matrices`` and ``optimum`` (set by :func:`.nn_truth.attach_truth`) follow the documented
    ground-truth procedure of :mod:`.nn_truth`.
    """

    def __init__(self, injector: LumeInjector, diagnostic: DiagnosticConfig, seed: int = 0):
        super().__init__(injector.sizes, diagnostic, seed)
        self.injector = injector
        self.control_names = injector.control_names

    def true_sizes(self, controls: Tensor, quad_kg: Tensor) -> Tensor:
        """The network's noise-free sizes ``(n, 2)`` (m) at controls ``(n, dc)`` and settings ``(n,)`` (kG)."""
        return self.injector.sizes(controls, quad_kg)

    def noise_free_scan(self, controls: Tensor):
        """``measure(q (k,)) -> BeamSizes`` at fixed controls ``(dc,)``: the network's sizes, NaN outside the
        screen's range, no errors (for the ground-truth procedure's adaptive scan)."""
        c = torch.as_tensor(controls, dtype=torch.float64).reshape(1, -1)
        exact = self.diagnostic.model_copy(update={"relative_noise": 0.0})

        def measure(q: np.ndarray) -> BeamSizes:
            qs = torch.as_tensor(q, dtype=torch.float64).reshape(-1)
            out = observe(self.true_sizes(c.expand(qs.shape[0], -1), qs), exact, None)
            return BeamSizes(sigma=out.sigma, reasons=out.reasons, sigma_err=None)

        return measure


def lcls_nn_files_source(
    directory: str | os.PathLike | None = None,
    fixed: dict[str, float] | None = None,
    mapping: str | os.PathLike | None = None,
    relative_noise: float = 0.1,
    seed: int = 0,
    control_bounds: dict[str, tuple[float, float]] | None = None,
    trust_pickles: bool = False,
    scan_range_kg: tuple[float, float] | None = None,
    allow_outside_value_range: bool = False,
) -> LumeSource:
    """A beam-size source over the user's LUME model files, with the paper's noise model at the map's screen.

    Args:
        directory: the model's folder or its ``model_config.yaml``; ``None``: ``$MULTIPOINT_LCLS_NN_DIR``.
        fixed: model inputs held off their ``default_value``, by PV name (model units).
        mapping: a map name or YAML path (:func:`.lume_model.load_lume_map`; default ``lcls-cu-injector``).
        relative_noise: relative rms error of one beam size; seed: of the noise.
        control_bounds: the problem's control bounds by name (checked against the model's ranges).
        trust_pickles: let lume-torch unpickle the files itself (runs any code they hold).
        scan_range_kg, allow_outside_value_range: the scan quad's range and whether it may leave the input's
            ``value_range`` (:class:`~.lume_model.LumeInjector`).
    """
    model = load_torch_model(directory, trust_pickles=trust_pickles)
    injector = LumeInjector(
        model, load_lume_map(mapping), fixed, control_bounds, scan_range_kg, allow_outside_value_range
    )
    diag = OTR2.model_copy(update={"relative_noise": DiagnosticConfig(relative_noise=relative_noise).relative_noise})
    return LumeSource(injector, diag, seed)
