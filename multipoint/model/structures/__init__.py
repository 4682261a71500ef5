"""Measurement structures: how an observable's GP treats the measurement variable(s), one class per variant.

A GP over the joint domain with a stationary kernel only assumes smoothness. A structure can give the kernel
a known form in the (single) measurement variable ``z`` instead, with unknown smooth functions of the
controls. Registered (``ModelConfig.measurement_kernel``):

- ``"stationary"``, :class:`StationaryStructure`: one stationary ARD kernel over every variable (the paper);
- ``"polynomial"``, :class:`PolynomialStructure`: ``k_c(c, c') (z z' + o)^p``, every function a polynomial of
  degree ``p`` in ``z`` (sigma^2 of a thin-lens quad scan is quadratic); ``"quadratic"``,
  :class:`QuadraticStructure`: the same with ``p = 2``;
- ``"features"``, :class:`FeatureStructure`: ``sum_i s_i k_c(c, c'; l_i) phi_i(z) phi_i(z')``, every function
  ``sum_i phi_i(z) g_i(c)`` for features ``phi`` supplied by the problem;
- ``"quadratic_controls"``, :class:`QuadraticControlsStructure`: ``k(x_r, x_r') (a . a' + o)^2``, every function
  a quadratic polynomial in the controls ``ModelConfig.quadratic_controls`` (centred ``a``), smooth in the rest
  (sigma^2 is quadratic in a thin quad's strength).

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
from multipoint.model.structures.quadratic_controls import QuadraticControlsStructure
# isort: on

__all__ = [
    "STRUCTURES",
    "FeatureStructure",
    "MeasurementStructure",
    "ObservablePaths",
    "PolynomialStructure",
    "QuadraticControlsStructure",
    "QuadraticStructure",
    "StationaryStructure",
    "register_structure",
    "structure_class",
]
