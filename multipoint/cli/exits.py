"""Exit codes of the ``multipoint`` commands, the same for every problem and plugin command.

=====  =========================================================================================================
code   meaning
=====  =========================================================================================================
0      finished: the run went through and gave an estimate (a dry run: every point checked, nothing written)
1      stopped: the run ended early (the problem gave up, e.g. a machine that became unsafe); every measurement
       made is in the record, ``stops.jsonl`` says why, ``multipoint resume RUN_DIR`` continues
2      refused: bad input, a problem that could not be set up, a damaged record or one whose configuration
       changed; nothing was run (nothing written to a machine)
3      finished with warnings: the run went through but its result needs a look: at least half of its
       measurements failed, there is no estimate, or the estimate's spread over posterior samples is NaN
4      not put back: the problem could not leave its system as it found it (e.g. a magnet not verified back at
       its starting setpoint); the console names each, ``exits.jsonl`` records them. It outranks every other
       code, a stop signal's included
128+N  stopped by a signal: 130 after Ctrl-C (SIGINT), 143 for ``kill`` (SIGTERM), 129 for a closed terminal
       (SIGHUP); cleanly, as for code 1
=====  =========================================================================================================

``exits.jsonl`` in the run directory keeps each run's code with its outcome, warnings and ``restored``.
"""

from __future__ import annotations

import math
from enum import IntEnum
from typing import Sequence


class ExitCode(IntEnum):
    """See the module's table; a signal's stop is ``128 + signal number`` (not a member)."""

    OK = 0
    STOPPED = 1
    REFUSED = 2
    WARNINGS = 3
    NOT_RESTORED = 4


OUTCOMES: dict[int, str] = {
    ExitCode.OK: "finished",
    ExitCode.STOPPED: "stopped",
    ExitCode.REFUSED: "refused",
    ExitCode.WARNINGS: "finished with warnings",
    ExitCode.NOT_RESTORED: "not put back",
}


def outcome(code: int) -> str:
    """The word for an exit code (``"stopped by a signal"`` for 128 + N)."""
    return OUTCOMES.get(code, "stopped by a signal" if code > 128 else f"exit {code}")


def run_warnings(reasons: Sequence[str | None], estimate) -> list[str]:
    """Why a run that went through needs a look (empty: it does not).

    Args:
        reasons: one per measurement, ``None`` for a good one (every measurement of the record).
        estimate: the final :class:`multipoint.optimiser.bax.Estimate`, or ``None`` if there is none.
    """
    out = []
    failed = sum(r is not None for r in reasons)
    if reasons and 2 * failed >= len(reasons):
        out.append(f"{failed} of {len(reasons)} measurements failed")
    if estimate is None:
        out.append("no estimate: too few valid measurements to fit the model")
    elif not (math.isfinite(estimate.objective_mean) and math.isfinite(estimate.objective_std)):
        out.append(
            f"the estimate's objective is {estimate.objective_mean:.6g} ± {estimate.objective_std:.3g} over "
            f"{estimate.n_valid} posterior samples: no usable spread"
        )
    return out
