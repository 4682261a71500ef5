"""Ways to watch a run: the live rerun monitor (:mod:`~multipoint.views.monitor`), console progress
(:mod:`~multipoint.views.progress`), the report from a record alone (:mod:`~multipoint.views.report`), and the
network addresses the monitor serves on (:mod:`~multipoint.views.addresses`).

Imports: every layer below (common, record, contract, model, optimiser); nothing imports a view but the command
line (and a user who wants one).
"""
