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
- :mod:`multipoint.store`: :class:`RunRecord` (the durable run record, a sink of the run); :mod:`multipoint.resuming`:
  :func:`resume` (continue a recorded run, as ``multipoint resume`` does); the record's format:
  :mod:`multipoint.record_format`
"""

from .domain import DomainError, JointDomain, Variable, control, measurement
from .problem import (
    Capabilities,
    KnownOptimum,
    Measurements,
    MultipointProblem,
    NamedTruth,
    ObjectiveDisplay,
    ObjectiveQuery,
)
from .resuming import resume
from .store import RunRecord
from .virtual import (
    Execution,
    ExecutionShapeError,
    FunctionBatch,
    MinimiserConfig,
    ScanObjective,
    ScanResult,
    VirtualObjective,
    minimise_batched,
)

__all__ = [
    "DomainError",
    "JointDomain",
    "Variable",
    "control",
    "measurement",
    "Capabilities",
    "KnownOptimum",
    "Measurements",
    "MultipointProblem",
    "NamedTruth",
    "ObjectiveDisplay",
    "ObjectiveQuery",
    "Execution",
    "ExecutionShapeError",
    "FunctionBatch",
    "MinimiserConfig",
    "ScanObjective",
    "ScanResult",
    "VirtualObjective",
    "minimise_batched",
    "RunRecord",
    "resume",
]
__version__ = "0.1.0"
