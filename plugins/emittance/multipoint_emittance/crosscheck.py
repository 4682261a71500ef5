"""Cross-check a quad scan's emittance with PyEmittance's ``EmitCalc`` in the same geometry.

PyEmittance (PyPI ``pyemittance`` 1.1.4, GitHub slaclab/PyEmittance, MIT) is the fit SLAC's emittance tools
use. :func:`pyemittance_fit` hands a scan and a :class:`~multipoint_emittance.optics.ScanOptics` to its
``pyemittance.emittance_calc.EmitCalc`` (beamline given as its ``beamline_info`` dictionary: ``Lquad``,
``energy``, ``rMatx`` / ``rMaty``, ``Twiss0``; see :func:`pyemittance_beamline_info`) and returns its results
in this package's units and names, so the two fits can be compared number for number
(``tests/emittance/test_emittance_crosscheck.py``; where they disagree and why is in docs/emittance.md,
"PyEmittance as a cross-check"). Install it with the ``crosscheck`` extra (``pip install -e '.[crosscheck]'``).

The geometry is the same by construction: PyEmittance's thick quad is ``rMat @ Q(+-kL/Lquad, Lquad)`` with
the y plane seeing ``-kL``, its thin lens the same with ``Lquad = 0`` (this package's ``thin=True``), and its
``kL_from_machine_value`` is the same kL = 0.1 c q / (beta_rel E) as :func:`~multipoint_emittance.optics.
integrated_strength`. The scan quad's ``polarity`` (which PyEmittance does not have) is applied to the
settings before they are handed over.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .fit import _check_args
from .optics import ScanOptics

PLANES = ("x", "y")
MIN_POINTS = 3
"""PyEmittance needs at least this many valid sizes in a plane (with fewer its ``EmitCalc`` fails)."""


class CrosscheckUnavailable(ImportError):
    """PyEmittance is not installed: the message says which extra brings it."""


@dataclass(frozen=True)
class PyEmittancePlane:
    """PyEmittance's fit of one plane, in this package's units (m rad, m).

    ``norm_emittance_err`` is its linearised error; ``bmag`` its best match over the *scanned settings*
    (``None`` unless asked for: :func:`pyemittance_fit`'s ``bmag``). ``ok`` is False where it could not fit
    (a beam matrix with negative determinant; or fewer than :data:`MIN_POINTS` sizes in either plane, which
    fails both: ``EmitCalc`` fits the two planes together); the numbers are then NaN.
    """

    plane: str
    ok: bool
    norm_emittance: float
    norm_emittance_err: float
    emittance: float
    beta: float
    alpha: float
    beam_matrix: np.ndarray
    bmag: float | None = None


@dataclass(frozen=True)
class PyEmittanceFit:
    """Both planes and PyEmittance's geometric mean ``sqrt_norm_emit_4d`` with its error (NaN if a plane failed).

    ``raw`` is ``EmitCalc.get_emit()``'s own dictionary, unchanged.
    """

    x: PyEmittancePlane
    y: PyEmittancePlane
    geometric_mean: float
    geometric_mean_err: float
    raw: dict

    def plane(self, plane: str) -> PyEmittancePlane:
        return {"x": self.x, "y": self.y}[plane]


def _emit_calc():
    try:
        from pyemittance.emittance_calc import EmitCalc
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise CrosscheckUnavailable(
            "pyemittance is not installed: the cross-check needs the 'crosscheck' extra "
            "(pip install -e '.[crosscheck]', which installs pyemittance==1.1.4)"
        ) from exc
    return EmitCalc


def pyemittance_beamline_info(optics: ScanOptics) -> dict:
    """PyEmittance's ``beamline_info`` for ``optics``: the same energy (eV), quad length, transport and design.

    ``Lquad`` is 0 for a thin-lens ``optics`` (PyEmittance's ``quad_mat2`` then returns the thin lens);
    ``rMatx`` / ``rMaty`` are the quad-exit-to-screen matrices flattened row by row; ``Twiss0`` is
    PyEmittance's [eps_x, eps_y, beta_x, beta_y, alpha_x, alpha_y] at the screen (the emittances, unused by
    its fit, set to 1e-6); without design Twiss, beta 1 and alpha 0 (its bmag is then meaningless).
    """
    twiss = optics.design_twiss or {"x": (1.0, 0.0), "y": (1.0, 0.0)}
    return {
        "name": "multipoint",
        "Lquad": 0.0 if optics.thin else float(optics.quad_length),
        "energy": float(optics.energy_ev),
        "rMatx": [float(v) for row in optics.downstream["x"] for v in row],
        "rMaty": [float(v) for row in optics.downstream["y"] for v in row],
        "Twiss0": [1e-6, 1e-6, float(twiss["x"][0]), float(twiss["y"][0]), float(twiss["x"][1]), float(twiss["y"][1])],
    }


def _nan_plane(plane: str, bmag: bool) -> PyEmittancePlane:
    nan = float("nan")
    return PyEmittancePlane(plane, False, nan, nan, nan, nan, nan, np.full((2, 2), nan), nan if bmag else None)


def pyemittance_fit(q_kg, sigma, sigma_err, optics: ScanOptics, bmag: bool = False) -> PyEmittanceFit:
    """Fit a scan with PyEmittance's ``EmitCalc`` in the geometry of ``optics``.

    Args:
        q_kg: ``(n,)`` scan-quad settings (kG), as for :func:`~multipoint_emittance.fit.fit_emittance`.
        sigma: ``(n, 2)`` rms sizes (sigma_x, sigma_y) in metres; NaN for a failed measurement (dropped, as
            PyEmittance drops them).
        sigma_err: ``(n, 2)`` one-sigma errors in metres. Required: ``EmitCalc`` silently puts 1.5 % on
            every size when it is given none (or a plane of zeros).
        optics: the beamline (thick or thin quad).
        bmag: also ask for PyEmittance's bmag (``EmitCalc.calc_bmag``): the minimum over the scanned
            settings against ``optics.design_twiss``.

    Returns:
        :class:`PyEmittanceFit`. A plane PyEmittance cannot fit has ``ok=False`` and NaN numbers.

    Raises:
        CrosscheckUnavailable: pyemittance is not installed (the ``crosscheck`` extra).
        ValueError: shapes that do not match, a missing or non-positive error.
    """
    if sigma_err is None:
        raise ValueError("sigma_err=None: expected (n, 2) errors in metres (EmitCalc would silently assume 1.5 %)")
    q, sig, err, _ = _check_args(q_kg, sigma, sigma_err, None)  # the project's fit checks the same arguments
    if not np.isfinite(err[np.isfinite(sig)]).all():
        raise ValueError("sigma_err: expected a positive finite error in metres wherever sigma is measured")
    EmitCalc = _emit_calc()

    qm = q * float(optics.polarity)  # PyEmittance has no polarity: hand it the setting the optics see
    valid = np.isfinite(sig)
    fit_planes = [p for j, p in enumerate(PLANES) if valid[:, j].sum() >= MIN_POINTS]
    raw: dict = {}
    if len(fit_planes) == 2:  # EmitCalc always fits both planes; with fewer than 3 sizes it fails
        calc = EmitCalc(
            quad_vals={"x": qm, "y": qm},
            beam_vals={"x": sig[:, 0], "y": sig[:, 1]},
            beam_vals_err={"x": err[:, 0], "y": err[:, 1]},
            config_dict={"beamline_info": pyemittance_beamline_info(optics)},
        )
        calc.calc_bmag = bool(bmag)
        logger = logging.getLogger("pyemittance")
        level = logger.level
        logger.setLevel(logging.CRITICAL)  # its failed planes log an error: here they are a result
        try:
            raw = calc.get_emit()
        finally:
            logger.setLevel(level)

    planes = {}
    for p, (i11, i12, i22) in zip(PLANES, (("11", "12", "22"), ("33", "34", "44"))):
        if not raw or raw.get(f"error_{p}", True):
            planes[p] = _nan_plane(p, bmag)
            continue
        s11, s12, s22 = (float(raw[f"sigma_{i}"]) for i in (i11, i12, i22))
        planes[p] = PyEmittancePlane(
            plane=p,
            ok=True,
            norm_emittance=float(raw[f"norm_emit_{p}"]),
            norm_emittance_err=float(raw[f"norm_emit_{p}_err"]),
            emittance=float(raw[f"emit_{p}"]),
            beta=float(raw[f"beta_{p}"]),
            alpha=float(raw[f"alpha_{p}"]),
            beam_matrix=np.array([[s11, s12], [s12, s22]]),
            bmag=float(raw[f"screen_bmag{p}"]) if bmag else None,
        )
    both = planes["x"].ok and planes["y"].ok
    g = float(raw["sqrt_norm_emit_4d"]) if both else float("nan")
    g_err = float(raw["sqrt_norm_emit_4d_err"]) if both else float("nan")
    return PyEmittanceFit(planes["x"], planes["y"], g, g_err, raw)
