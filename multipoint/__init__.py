"""multipoint: Multipoint-BAX for experiments whose objective is computed from a series of measurements.

The package is layered like botorch: each subpackage imports only the ones listed before it.

- :mod:`multipoint.common`: the configuration base, seeds, batched local refinement, process settings
- :mod:`multipoint.record`: the run record's format and the directory that holds it (:class:`RunRecord`)
- :mod:`multipoint.contract`: the plugin contract: :class:`JointDomain`, :class:`Variable`, :func:`control`,
  :func:`measurement`; :class:`MultipointProblem`, :class:`Capabilities`, :class:`Measurements`,
  :class:`KnownOptimum`, :class:`NamedTruth`, :class:`ObjectiveDisplay`; :class:`VirtualObjective`,
  :class:`ScanObjective`, :class:`Execution`; :func:`make_problem`
- :mod:`multipoint.model`: GP models of the direct observables, their samples, the feasibility classifier
- :mod:`multipoint.baselines`: BO and Nelder-Mead on the full multipoint objective
- :mod:`multipoint.optimiser`: the acquisition, :class:`MultipointBAX` and :class:`BAXConfig`, the run loop,
  :func:`resume`
- :mod:`multipoint.interop`: the optimiser as a standard generator (optional extras)
- :mod:`multipoint.views`: :class:`RerunMonitor`, console progress, the report
- :mod:`multipoint.cli`: the ``multipoint`` command

The names a user needs import from here.
"""

from multipoint.contract.domain import DomainError, JointDomain, Variable, control, measurement
from multipoint.contract.problem import (
    Capabilities,
    KnownOptimum,
    Measurements,
    MultipointProblem,
    NamedTruth,
    ObjectiveDisplay,
    ObjectiveQuery,
)
from multipoint.contract.registry import make_problem
from multipoint.contract.virtual import (
    Execution,
    ExecutionShapeError,
    FunctionBatch,
    MinimiserConfig,
    ScanObjective,
    ScanResult,
    VirtualObjective,
    minimise_batched,
)
from multipoint.optimiser.bax import BAXConfig, MultipointBAX
from multipoint.optimiser.resuming import resume
from multipoint.record.store import RunRecord
from multipoint.views.monitor import RerunMonitor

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
    "BAXConfig",
    "MultipointBAX",
    "RerunMonitor",
    "RunRecord",
    "make_problem",
    "resume",
]
__version__ = "0.1.0"
