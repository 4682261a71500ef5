"""The one base of every configuration model (pydantic v2), core and plugins alike.

:class:`StrictConfig` refuses unknown keys, so a misspelt setting is an error that names it instead of a
silent default; :class:`FrozenConfig` is the same, immutable (for data that describes hardware or a file).
A validation error names the field, the value and what was expected (pydantic's own message).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class StrictConfig(BaseModel):
    """A configuration model that refuses unknown keys (``extra="forbid"``)."""

    model_config = ConfigDict(extra="forbid")


class FrozenConfig(StrictConfig):
    """A :class:`StrictConfig` whose instances cannot be changed after validation (``frozen=True``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
