"""Quad-scan emittance plugin for multipoint.

Modules (one job each):

- ``optics``: kG -> kL, thick/thin quads, drifts, :class:`~multipoint_emittance.optics.ScanOptics`.
- ``twiss``: emittance, Twiss, bmag of a beam matrix and their closed-form gradients.
- ``fit``: the one-scan weighted fit with errors (:func:`~multipoint_emittance.fit.fit_emittance`).
- ``batched_fit``: the batched differentiable torch fit (:func:`~multipoint_emittance.batched_fit.fit_batched`).
- ``adaptive_scan``: the machine-side adaptive scan (:func:`~multipoint_emittance.adaptive_scan.adaptive_scan`).
- ``virtual_emittance``: :class:`~multipoint_emittance.virtual_emittance.VirtualEmittance`.
- ``beamline``: YAML beamline configurations (:func:`~multipoint_emittance.beamline.load_beamline`).
- ``problem``: :func:`~multipoint_emittance.problem.make_emittance_problem`.
- ``analytic``: :class:`~multipoint_emittance.analytic.AnalyticBeam`, a source with a known optimum.
- ``source``: the :class:`~multipoint_emittance.source.BeamSizeSource` protocol; ``cli``: ``multipoint emittance``.
"""
