"""Black-box baselines on the full multipoint objective: BO (GP-UCB, with a fitted GP or the near-noiseless GP
of the package the paper used) and Nelder-Mead (paper appendix G).

Both are generic over any :class:`~multipoint.contract.problem.MultipointProblem`: each step calls
``problem.query_objective(controls)`` (a whole scan, many observable measurements) and they count their cost
in those measurements, as Multipoint-BAX does. Both return a :class:`BaselineCurve`.

Imports: :mod:`multipoint.common`, :mod:`multipoint.contract` (a baseline sees a problem as a plugin does).
"""

from multipoint.baselines.bo import BOConfig, run_bo
from multipoint.baselines.curve import BaselineCurve, QueryRecord, accept_query
from multipoint.baselines.nelder_mead import NelderMeadConfig, run_nelder_mead

__all__ = ["BOConfig", "BaselineCurve", "NelderMeadConfig", "QueryRecord", "accept_query", "run_bo", "run_nelder_mead"]
