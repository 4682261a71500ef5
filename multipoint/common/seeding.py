"""Seeds derived from a run seed and a step: every random choice of a run is replayable from its record.

A run has two seeds. The optimiser's (``BAXConfig.seed``, the command line's ``--seed``) fixes its own
choices: the initial design, the model fits' restarts, the posterior samples, the acquisition's starts, each
from :func:`step_seed`. The measurement seed fixes what a simulated problem draws as noise: the problem's
``noise_seed`` (:class:`~multipoint.contract.problem.Capabilities`; the bundled simulated problems' ``seed`` option),
else the optimiser's seed. The run loop hands each measurement a :class:`MeasurementContext` seeded from the
measurement seed and the measurement's index (:func:`measurement_noise_seed`), so a run resumed from its
record at measurement ``k`` draws exactly what the uninterrupted run drew there. ``run.json`` records both
seeds (``seeds``), each measurement the seed its context had if the problem drew from it
(``measurement_seed``).
"""

from __future__ import annotations

import inspect
from enum import IntEnum

import numpy as np
import torch


def step_seed(seed: int, step: int, salt: int = 0) -> int:
    """A seed for random choice ``salt`` of step ``step`` of a run seeded with ``seed`` (a 62-bit integer).

    Depends on nothing else, so a run resumed at step ``step`` draws what the uninterrupted run drew.
    """
    return (int(seed) * 1_000_003 + int(step) * 7_919 + int(salt)) % (2**62)


class SeedStream(IntEnum):
    """The optimiser's random streams: each step's seed for one of them is ``step_seed(seed, step, stream)``.

    The values are part of every recorded run (a run replays only with the same ones): never renumber them.
    """

    MODEL_FIT = 1  # the GP fit's restarts
    POSTERIOR_SAMPLES = 2  # the step's pathwise posterior samples
    INITIAL_DESIGN = 3  # the uniform random points before the model is ready
    VIRTUAL_CANDIDATES = 4  # the virtual objective's shared Sobol candidates (also the estimate's, on those samples)
    ACQUISITION = 5  # the acquisition's candidates
    ESTIMATE_CANDIDATES = 6  # the estimate's candidates when it draws samples of its own
    ESTIMATE_SAMPLES = 7  # the estimate's own posterior samples (BAXConfig.estimate_samples)
    EXPLORATION = 8  # which control an exploration step redraws, and where (BAXConfig.explore_every)


MEASUREMENT_NOISE_SALT = 17  # keeps simulated measurement noise apart from the optimiser's own draws


def measurement_noise_seed(seed: int, step: int) -> int:
    """The seed of measurement ``step``'s context in a run whose measurement seed is ``seed``."""
    return step_seed(seed, step, MEASUREMENT_NOISE_SALT)


class MeasurementContext:
    """The randomness of one measurement, owned by the run: what a simulated problem draws its noise from.

    ``problem.measure(points, context)`` draws from :attr:`generator` (torch) or :attr:`numpy`; each is
    seeded with :attr:`seed` when first used, so a problem that draws nothing (a machine) costs nothing, and
    :attr:`drawn` says whether it drew. In a run, measurement ``step`` gets ``for_measurement(seed, step)``:
    the same generator after a resume as in the uninterrupted run.

    Outside a run (a problem measured by hand, a baseline's full scans) a problem measures with its
    ``own_context`` (:attr:`~multipoint.contract.problem.MultipointProblem.own_context`), one stream seeded with its
    noise seed and continued by every such measurement; or give it one: ``MeasurementContext(None, seed=3)``.

    Args:
        step: the measurement's index in the run (0-based), ``None`` outside a run.
        seed: the seed of both generators (an integer; the numpy one takes it modulo 2^64).
    """

    def __init__(self, step: int | None, seed: int):
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool):
            raise TypeError(f"MeasurementContext seed={seed!r}: expected an integer")
        if step is not None and (not isinstance(step, (int, np.integer)) or step < 0):
            raise ValueError(f"MeasurementContext step={step!r}: expected a measurement index >= 0 or None")
        self.step = None if step is None else int(step)
        self.seed = int(seed)
        self._torch: torch.Generator | None = None
        self._numpy: np.random.Generator | None = None

    @classmethod
    def for_measurement(cls, seed: int, step: int) -> "MeasurementContext":
        """The context of measurement ``step`` of a run whose measurement seed is ``seed``."""
        return cls(step, measurement_noise_seed(seed, step))

    @property
    def generator(self) -> torch.Generator:
        """A CPU torch generator seeded with :attr:`seed` (the same object on every access)."""
        if self._torch is None:
            self._torch = torch.Generator().manual_seed(self.seed)
        return self._torch

    @property
    def numpy(self) -> np.random.Generator:
        """A numpy generator (PCG64) seeded with :attr:`seed` (the same object on every access)."""
        if self._numpy is None:
            self._numpy = np.random.Generator(np.random.PCG64(self.seed % 2**64))
        return self._numpy

    @property
    def drawn(self) -> bool:
        """Whether either generator was handed out: the measurement's randomness came from this context."""
        return self._torch is not None or self._numpy is not None

    def __repr__(self) -> str:
        return f"MeasurementContext(step={self.step}, seed={self.seed})"


def takes_context(problem) -> bool:
    """Whether ``problem.measure`` takes the measurement context (a second parameter), as the contract of
    :class:`~multipoint.contract.problem.MultipointProblem` says; one written before the context existed takes
    ``points`` only."""
    try:
        params = list(inspect.signature(problem.measure).parameters.values())
    except (TypeError, ValueError):  # a callable without a signature: assume the contract
        return True
    positional = [q for q in params if q.kind in (q.POSITIONAL_ONLY, q.POSITIONAL_OR_KEYWORD)]
    return len(positional) >= 2 or any(q.kind is q.VAR_POSITIONAL for q in params)


def measure_with_context(problem, points: torch.Tensor, context: MeasurementContext):
    """``problem.measure(points, context)``, or ``problem.measure(points)`` for a problem that takes no context
    (:func:`takes_context`): how the run loop and :func:`~multipoint.contract.virtual.measured_function` measure."""
    return problem.measure(points, context) if takes_context(problem) else problem.measure(points)
