"""The plugin contract: what a problem written outside this package implements and uses.

Joint control x measurement domains (:mod:`~multipoint.contract.domain`), the problem
(:mod:`~multipoint.contract.problem`), virtual objectives, the multipoint procedure run on function samples
(:mod:`~multipoint.contract.virtual`), the interval of one measured query
(:mod:`~multipoint.contract.query_interval`), typed factory options (:mod:`~multipoint.contract.options`) and
discovery through entry points (:mod:`~multipoint.contract.registry`).

Imports: :mod:`multipoint.common`.
"""
