"""The Xopt generator under the short name an Xopt user looks for: the public names of
:mod:`multipoint.interop.xopt`, where they are defined and documented.

Importing it registers the generator's name (``multipoint_bax``) with Xopt, as importing
:mod:`multipoint.interop.xopt` does.
"""

from multipoint.interop.xopt import (
    GENERATOR_NAME,
    MeasurementFailed,
    MultipointXoptGenerator,
    build_problem,
    evaluate,
    evaluator_function,
    forget_evaluators,
    xopt_vocs,
)

__all__ = [
    "GENERATOR_NAME",
    "MeasurementFailed",
    "MultipointXoptGenerator",
    "build_problem",
    "evaluate",
    "evaluator_function",
    "forget_evaluators",
    "xopt_vocs",
]
