"""Models of the direct observables over the joint domain, and what is drawn from them.

Kernels and the fit's loss (:mod:`~multipoint.model.kernels`, :mod:`~multipoint.model.fit_objective`), measurement
structures (:mod:`~multipoint.model.structures`), the model's settings, fit and frozen state
(:mod:`~multipoint.model.model_config`, :mod:`~multipoint.model.gp_fit`, :mod:`~multipoint.model.gp_state`), the
observable model (:mod:`~multipoint.model.observable`), posterior function samples
(:mod:`~multipoint.model.samples`) and the classifier of where measurements succeed
(:mod:`~multipoint.model.feasibility`).

Imports: :mod:`multipoint.common`, :mod:`multipoint.contract`.
"""
