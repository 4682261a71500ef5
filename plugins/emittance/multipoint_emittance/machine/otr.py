"""OTR image processing (pure numpy): background subtraction, averaging, projection fits, bad-beam checks.

Images are 2-D arrays ``(height, width)`` of counts, rows along y and columns along x. Sizes come out in
pixels; multiply by the screen resolution to get metres. Each projection is fitted with a Gaussian on a
linear background, ``A exp(-(u - mu)^2 / (2 s^2)) + c0 + c1 (u - u_mid)``, by Levenberg-Marquardt.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import BadBeam


class BadImage(BadBeam, ValueError):
    """The image or its beam is unusable; the message says why (the measurement may be retried)."""


@dataclass(frozen=True)
class ProjectionFit:
    """Fit of one projection, in pixels (``sigma``, ``center``) and counts (``amplitude``, ``offset``).

    ``sigma_err`` is the one-standard-deviation error of ``sigma`` from the fit covariance; ``noise`` the rms
    residual; ``snr`` = ``amplitude / noise``.
    """

    amplitude: float
    center: float
    sigma: float
    offset: float
    slope: float
    sigma_err: float
    noise: float
    snr: float


def image_from_array(flat: np.ndarray, width: int, height: int, order: str = "C") -> np.ndarray:
    """Reshape a flattened image PV value into ``(height, width)`` float64.

    Raises:
        BadImage: wrong number of pixels or non-finite values (a corrupted frame).
    """
    arr = np.asarray(flat, dtype=np.float64).ravel()
    if width <= 0 or height <= 0:
        raise BadImage(f"corrupted image: size {width}x{height}")
    if arr.size < width * height:
        raise BadImage(f"corrupted image: {arr.size} pixels, expected {width}x{height}={width * height}")
    # areaDetector arrays may be longer than the current frame; only the first width*height are the image.
    arr = arr[: width * height]
    if not np.all(np.isfinite(arr)):
        raise BadImage("corrupted image: non-finite pixel values")
    if order == "C":
        return arr.reshape(height, width)
    return arr.reshape(width, height).T


def border_level(image: np.ndarray, border_px: int) -> float:
    """Median of the ``border_px``-wide frame around the image: a background estimate without a beam-off image."""
    b = border_px
    edge = np.concatenate([image[:b].ravel(), image[-b:].ravel(), image[b:-b, :b].ravel(), image[b:-b, -b:].ravel()])
    return float(np.median(edge))


def average_subtracted(images: list[np.ndarray], background: np.ndarray | None, border_px: int = 4) -> np.ndarray:
    """Mean of ``images`` (each ``(h, w)``) after subtracting ``background`` (``(h, w)``) or each image's border
    level."""
    if not images:
        raise BadImage("no images")
    shape = images[0].shape
    out = np.zeros(shape, dtype=np.float64)
    for img in images:
        if img.shape != shape:
            raise BadImage(f"corrupted image: shape {img.shape} differs from {shape}")
        if background is not None:
            if background.shape != shape:
                raise BadImage(f"background shape {background.shape} differs from image {shape}")
            out += img - background
        else:
            out += img - border_level(img, border_px)
    return out / len(images)


def _model(u: np.ndarray, p: np.ndarray) -> np.ndarray:
    a, mu, s, c0, c1 = p
    return a * np.exp(-0.5 * ((u - mu) / s) ** 2) + c0 + c1 * (u - u.mean())


def _jacobian(u: np.ndarray, p: np.ndarray) -> np.ndarray:
    a, mu, s, _, _ = p
    z = (u - mu) / s
    g = np.exp(-0.5 * z**2)
    return np.stack([g, a * g * z / s, a * g * z**2 / s, np.ones_like(u), u - u.mean()], axis=1)


def _initial_guess(u: np.ndarray, y: np.ndarray) -> np.ndarray:
    n = len(u)
    k = max(2, n // 10)
    left, right = np.median(y[:k]), np.median(y[-k:])
    span = u[-k:].mean() - u[:k].mean()
    c1 = (right - left) / span
    c0 = 0.5 * (left + right)
    base = c0 + c1 * (u - u.mean())
    sig = np.clip(y - base, 0.0, None)
    a = float(sig.max())
    if a <= 0:
        return np.array([0.0, u.mean(), max(1.0, n / 10), c0, c1])
    mu = float(u[np.argmax(sig)])
    # width from the area under the positive signal: area = a * s * sqrt(2 pi)
    s = float(np.clip(sig.sum() / (a * np.sqrt(2 * np.pi)), 0.5, n))
    return np.array([a, mu, s, c0, c1])


def fit_gaussian_linear(profile: np.ndarray, max_iter: int = 200) -> ProjectionFit:
    """Fit ``profile`` (1-D counts per pixel) with a Gaussian on a linear background.

    Returns the fitted parameters in pixels and counts with the error of ``sigma``.

    Raises:
        BadImage: fewer than 8 points or the fit did not converge to a finite positive width.
    """
    y = np.asarray(profile, dtype=np.float64)
    if y.ndim != 1 or y.size < 8:
        raise BadImage(f"projection of {y.size} points: expected at least 8")
    u = np.arange(y.size, dtype=np.float64)
    p = _initial_guess(u, y)
    if p[0] <= 0:
        raise BadImage("no beam: the projection has no peak above its background")
    lam = 1e-3
    r = y - _model(u, p)
    cost = r @ r
    for _ in range(max_iter):
        J = _jacobian(u, p)
        A = J.T @ J
        g = J.T @ r
        step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
        trial = p + step
        trial[2] = abs(trial[2])
        r_trial = y - _model(u, trial)
        cost_trial = r_trial @ r_trial
        if np.isfinite(cost_trial) and cost_trial < cost:
            converged = cost - cost_trial <= 1e-10 * cost
            p, r, cost = trial, r_trial, cost_trial
            lam = max(lam / 10, 1e-12)
            if converged:
                break
        else:
            lam *= 10
            if lam > 1e12:
                break
    a, mu, s, c0, c1 = p
    dof = max(1, y.size - 5)
    noise = float(np.sqrt(cost / dof))
    J = _jacobian(u, p)
    try:
        cov = np.linalg.inv(J.T @ J) * noise**2
        s_err = float(np.sqrt(cov[2, 2])) if cov[2, 2] >= 0 else np.nan
    except np.linalg.LinAlgError:
        s_err = np.nan
    if not (np.isfinite(s) and s > 0 and np.isfinite(a)):
        raise BadImage("projection fit did not converge")
    snr = float(a / noise) if noise > 0 else np.inf
    return ProjectionFit(float(a), float(mu), float(s), float(c0), float(c1), s_err, noise, snr)


def check_fit(
    fit: ProjectionFit, n_pixels: int, plane: str, min_snr: float, min_sigma_px: float, max_sigma_fraction: float
) -> None:
    """Reject bad beam: low signal, a width out of range, or a centre off the screen.

    Raises:
        BadImage: with the plane and the failed criterion.
    """
    if not fit.snr >= min_snr:
        raise BadImage(f"bad beam in {plane}: signal-to-noise {fit.snr:.1f} below {min_snr:g}")
    if fit.sigma < min_sigma_px:
        raise BadImage(f"bad beam in {plane}: sigma {fit.sigma:.2f} px below {min_sigma_px:g} px")
    if fit.sigma > max_sigma_fraction * n_pixels:
        raise BadImage(f"bad beam in {plane}: sigma {fit.sigma:.1f} px above {max_sigma_fraction:g} of {n_pixels} px")
    if not 0 <= fit.center < n_pixels:
        raise BadImage(f"bad beam in {plane}: centre {fit.center:.1f} px off the screen")
    if not np.isfinite(fit.sigma_err):
        raise BadImage(f"bad beam in {plane}: sigma error undefined")


def beam_size_px(
    image: np.ndarray, min_snr: float = 5.0, min_sigma_px: float = 1.0, max_sigma_fraction: float = 0.35
) -> tuple[ProjectionFit, ProjectionFit]:
    """Fit the x (column sums) and y (row sums) projections of a background-subtracted image ``(h, w)``.

    Returns ``(fit_x, fit_y)`` in pixels. Raises :class:`BadImage` for bad beam.
    """
    fx = fit_gaussian_linear(image.sum(axis=0))
    check_fit(fx, image.shape[1], "x", min_snr, min_sigma_px, max_sigma_fraction)
    fy = fit_gaussian_linear(image.sum(axis=1))
    check_fit(fy, image.shape[0], "y", min_snr, min_sigma_px, max_sigma_fraction)
    return fx, fy


def average_of_good_frames(
    images: list[np.ndarray],
    background: np.ndarray | None,
    border_px: int = 4,
    min_snr: float = 5.0,
    min_sigma_px: float = 1.0,
    max_sigma_fraction: float = 0.35,
) -> np.ndarray:
    """Background-subtract each frame, check that each shows a good beam, and return their mean ``(h, w)``.

    Checking frame by frame catches one corrupted frame that the average would dilute.

    Raises:
        BadImage: naming the first bad frame and why.
    """
    out = []
    for i, img in enumerate(images):
        sub = average_subtracted([img], background, border_px)
        try:
            beam_size_px(sub, min_snr, min_sigma_px, max_sigma_fraction)
        except BadImage as err:
            raise BadImage(f"{err} (frame {i + 1} of {len(images)})") from None
        out.append(sub)
    return np.mean(out, axis=0)
