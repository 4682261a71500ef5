"""Multipoint-BAX itself: the acquisition, the ask/tell optimiser, the run loop and what a run produces.

The InfoBAX expected information gain (:mod:`~multipoint.optimiser.acquisition`), the types a run shares
(:mod:`~multipoint.optimiser.steps`), the run loop (:mod:`~multipoint.optimiser.loop`), the optimiser
(:mod:`~multipoint.optimiser.bax`), per-step diagnostics written into the record
(:mod:`~multipoint.optimiser.diagnostics`) and resuming a recorded run (:mod:`~multipoint.optimiser.resuming`).

Imports: :mod:`multipoint.common`, :mod:`multipoint.record`, :mod:`multipoint.contract`, :mod:`multipoint.model`.
The run loop imports no solver: it drives anything with the solver protocol.
"""
