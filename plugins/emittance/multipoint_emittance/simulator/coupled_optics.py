"""Linear 4x4 transverse optics with x-y coupling, for the injector simulator.

Coordinates are geometric, ``(x, x', y, y')`` in (m, rad). Every function is batched: parameters of shape
``(...)`` give matrices of shape ``(..., 4, 4)`` in float64, differentiable. The uncoupled 2x2 scan-quad
optics lives in :mod:`multipoint_emittance.optics`; this module adds what the 2x2 world cannot express:
the solenoid's x-y rotation and skew quadrupoles.
"""

from __future__ import annotations

import torch
from torch import Tensor


def _as64(t: Tensor | float) -> Tensor:
    return t if isinstance(t, Tensor) else torch.as_tensor(t, dtype=torch.float64)


def solenoid(k: Tensor, length: float) -> Tensor:
    """Hard-edge solenoid of strength ``k = B / (2 B rho)`` (1/m) and ``length`` (m), shape ``(..., 4, 4)``.

    The map is a rotation of the x-y plane by the Larmor angle ``k L`` times a focusing lens of strength
    ``k`` in the rotating frame. ``k = 0`` gives a drift; gradients stay finite there.
    """
    k = _as64(k)
    theta = k * length
    c, s = torch.cos(theta), torch.sin(theta)
    # s/k -> length as k -> 0; written with sinc to stay finite at k = 0.
    s_over_k = length * torch.sinc(theta / torch.pi)
    rows = [
        [c * c, s_over_k * c, s * c, s_over_k * s],
        [-k * s * c, c * c, -k * s * s, s * c],
        [-s * c, -s_over_k * s, c * c, s_over_k * c],
        [k * s * s, -s * c, -k * s * c, c * c],
    ]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def thin_quad4(kl_normal: Tensor, kl_skew: Tensor) -> Tensor:
    """Thin normal plus skew quadrupole kick, integrated strengths in 1/m, shape ``(..., 4, 4)``.

    A positive normal strength focuses in x; the skew part kicks x' by ``-kl_skew * y`` and y' by
    ``-kl_skew * x`` (a symmetric kick, so the map is symplectic).
    """
    kn, ks = torch.broadcast_tensors(_as64(kl_normal), _as64(kl_skew))
    one, zero = torch.ones_like(kn), torch.zeros_like(kn)
    rows = [
        [one, zero, zero, zero],
        [-kn, one, -ks, zero],
        [zero, zero, one, zero],
        [-ks, zero, kn, one],
    ]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def block_diag2(mx: Tensor, my: Tensor) -> Tensor:
    """Uncoupled 4x4 map from per-plane 2x2 maps ``(..., 2, 2)`` -> ``(..., 4, 4)``."""
    mx, my = torch.broadcast_tensors(mx, my)
    out = mx.new_zeros(mx.shape[:-2] + (4, 4))
    out[..., :2, :2] = mx
    out[..., 2:, 2:] = my
    return out


def drift4(length: Tensor | float) -> Tensor:
    """Drift of ``length`` metres in both planes, shape ``(..., 4, 4)``."""
    L = _as64(length)
    one, zero = torch.ones_like(L), torch.zeros_like(L)
    m = torch.stack([torch.stack([one, L], -1), torch.stack([zero, one], -1)], -2)
    return block_diag2(m, m)


def transport(sigma: Tensor, m: Tensor) -> Tensor:
    """Second-moment matrices after a linear map: ``M Sigma M^T``; any broadcastable batch shapes."""
    return m @ sigma @ m.transpose(-1, -2)


def symplectic_form(dtype: torch.dtype = torch.float64) -> Tensor:
    """The 4x4 symplectic form J with ``M^T J M = J`` for every Hamiltonian map ``M`` at constant energy."""
    j2 = torch.tensor([[0.0, 1.0], [-1.0, 0.0]], dtype=dtype)
    return block_diag2(j2, j2)
