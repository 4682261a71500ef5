"""Measurement structures: how an observable's GP treats the measurement variable(s), one class per variant.

A GP over the joint domain with a stationary kernel only assumes smoothness. A structure can give the kernel
a known form in the (single) measurement variable ``z`` instead, with unknown smooth functions of the
controls. Registered (``ModelConfig.measurement_kernel``):

- ``"stationary"``, :class:`StationaryStructure`: one stationary ARD kernel over every variable (the paper);
- ``"polynomial"``, :class:`PolynomialStructure`: ``k_c(c, c') (z z' + o)^p``, every function a polynomial of
  degree ``p`` in ``z`` (sigma^2 of a thin-lens quad scan is quadratic); ``"quadratic"``,
  :class:`QuadraticStructure`: the same with ``p = 2``;
- ``"features"``, :class:`FeatureStructure`: ``sum_i s_i k_c(c, c'; l_i) phi_i(z) phi_i(z')``, every function
  ``sum_i phi_i(z) g_i(c)`` for features ``phi`` supplied by the problem.

A new structure is one :class:`MeasurementStructure` subclass decorated with :func:`register_structure`
(see :mod:`multipoint.model.structures.base` for the contract); nothing else changes.
"""

from multipoint.model.structures.base import (
    STRUCTURES,
    MeasurementStructure,
    ObservablePaths,
    register_structure,
    structure_class,
)

# imported in the order the registry lists them (registration is the import's side effect)
# isort: off
from multipoint.model.structures.stationary import StationaryStructure
from multipoint.model.structures.polynomial import PolynomialStructure, QuadraticStructure
from multipoint.model.structures.features import FeatureStructure
# isort: on

__all__ = [
    "STRUCTURES",
    "FeatureStructure",
    "MeasurementStructure",
    "ObservablePaths",
    "PolynomialStructure",
    "QuadraticStructure",
    "StationaryStructure",
    "register_structure",
    "structure_class",
]
