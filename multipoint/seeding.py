"""Seeds derived from a run seed and a step: every random choice of a run is replayable from its record."""

from __future__ import annotations


def step_seed(seed: int, step: int, salt: int = 0) -> int:
    """A seed for random choice ``salt`` of step ``step`` of a run seeded with ``seed`` (a 62-bit integer).

    Depends on nothing else, so a run resumed at step ``step`` draws what the uninterrupted run drew.
    """
    return (int(seed) * 1_000_003 + int(step) * 7_919 + int(salt)) % (2**62)


MEASUREMENT_NOISE_SALT = 17  # keeps simulated measurement noise apart from the optimiser's own draws


def measurement_noise_seed(seed: int, step: int) -> int:
    """The seed of a simulated problem's noise for measurement ``step`` (see ``prepare_measurement``)."""
    return step_seed(seed, step, MEASUREMENT_NOISE_SALT)
