"""Tools every layer uses, with no knowledge of problems or models.

The configuration base (:mod:`~multipoint.common.config`), replayable seeds (:mod:`~multipoint.common.seeding`),
batched local refinement in the unit cube (:mod:`~multipoint.common.optim`) and process-level settings of long
runs (:mod:`~multipoint.common.runtime`).

Imports: nothing of ``multipoint``.
"""
