"""The small Multipoint-BAX configuration the core's tests run with: few samples, features and candidates, so a
run of a few dozen measurements takes seconds; the initial design of 6 points unless ``n_initial`` says."""

from __future__ import annotations

from typing import Any

from multipoint.optimiser.acquisition import AcquisitionConfig
from multipoint.optimiser.bax import BAXConfig


def small_config(seed: int, **extra: Any) -> BAXConfig:
    """A :class:`BAXConfig` with ``seed``; ``extra`` fields (e.g. ``n_initial``, ``feasibility``) override."""
    settings: dict[str, Any] = dict(
        seed=seed,
        n_initial=6,
        n_samples=8,
        n_features=256,
        acquisition=AcquisitionConfig(n_candidates=128, n_starts=2, steps=5),
    )
    return BAXConfig(**(settings | extra))
