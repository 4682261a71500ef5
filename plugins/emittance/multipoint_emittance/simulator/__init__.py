"""Injector simulators with a known answer: linear optics with longitudinal slices (LCLS-, FACET-II-like).

Public API:

- :class:`InjectorSimulator` (a ``BeamSizeSource``): ``beam_sizes``, ``true_emittance``, ``true_objective``,
  ``optimum``, ``lower_bound``;
- :class:`InjectorOptics`: the noise-free physics (moments, sizes, emittances);
- :class:`InjectorConfig` and the presets ``LCLS`` and ``FACET2`` in :mod:`.machines`;
- :func:`search_optimum` and :func:`stored_optimum`.
"""

from .config import InjectorConfig
from .injector import CONTROL_NAMES, InjectorOptics
from .machines import FACET2, LCLS, PRESETS
from .optimum import InjectorOptimum, search_optimum, stored_optimum
from .simulator import InjectorSimulator

__all__ = [
    "CONTROL_NAMES",
    "FACET2",
    "LCLS",
    "PRESETS",
    "InjectorConfig",
    "InjectorOptics",
    "InjectorOptimum",
    "InjectorSimulator",
    "search_optimum",
    "stored_optimum",
]
