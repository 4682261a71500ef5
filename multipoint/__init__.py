"""multipoint: Multipoint-BAX for experiments whose objective is computed from a series of measurements.

The public API, layered like botorch (each layer imports only the ones above it):

- :mod:`multipoint.domain`: :class:`JointDomain`, :class:`Variable`, :func:`control`, :func:`measurement`
- :mod:`multipoint.problem`: :class:`MultipointProblem`, :class:`Capabilities`, :class:`Measurements`,
  :class:`KnownOptimum`, :class:`NamedTruth`, :class:`ObjectiveDisplay`
- :mod:`multipoint.virtual`: :class:`VirtualObjective`, :class:`ScanObjective`, :class:`Execution`
- :mod:`multipoint.model`: :class:`ObservableModel`, :class:`ModelConfig`
- :mod:`multipoint.samples`: :class:`PathwiseSamples`, :class:`PosteriorMean`
- :mod:`multipoint.acquisition`: :class:`PathEIG`, :func:`optimize_acquisition`
- :mod:`multipoint.bax`: :class:`MultipointBAX`, :class:`BAXConfig`
"""

from .domain import DomainError, JointDomain, Variable, control, measurement
from .problem import (Capabilities, KnownOptimum, Measurements, MultipointProblem, NamedTruth, ObjectiveDisplay,
                      ObjectiveQuery)
from .virtual import (Execution, ExecutionShapeError, FunctionBatch, MinimiserConfig, ScanObjective, ScanResult,
                      VirtualObjective, minimise_batched)

__all__ = [
    "DomainError", "JointDomain", "Variable", "control", "measurement",
    "Capabilities", "KnownOptimum", "Measurements", "MultipointProblem", "NamedTruth", "ObjectiveDisplay",
    "ObjectiveQuery",
    "Execution", "ExecutionShapeError", "FunctionBatch", "MinimiserConfig", "ScanObjective", "ScanResult",
    "VirtualObjective", "minimise_batched",
]
__version__ = "0.1.0"
