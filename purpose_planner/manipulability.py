"""Velocity and force ellipse radii along a direction (seed eqs. 2-3) and their relative radii.

For a unit direction v and A = J J' (2x2):

    alpha = [v' A^-1 v]^(-1/2)   velocity ellipse radius along v      (eq. 2)
    beta  = [v' A v]^(-1/2)      force ellipse radius along v         (eq. 3)

At a singular pose A is rank 1: alpha -> 0 and beta -> inf along the lost direction. The
optimiser needs both finite and smooth everywhere, so the regularised reciprocals are used
(``shared/docs/planning-measurements.md``):

    1/beta  = sqrt(v' A v + eps_beta)
    1/alpha = sqrt(v' (A + e I)^-1 v) = sqrt((v' adj(A) v + e) / (det A + e tr A + e^2))

(Tikhonov, e = eps_alpha; adj(A) is the adjugate, so no matrix inverse is formed). Away from
singularities, with the default eps values, they differ from the exact radii by less than 1e-3
relative; at a singularity beta saturates at 1/sqrt(eps_beta) along the lost direction, alpha
tends to sqrt(eps_alpha) there and to the exact finite radius along the direction the arm can
still move. Both are finite and smooth everywhere.

Every function takes CasADi symbols or numbers; the ``*_np`` variants are vectorised numpy for
batches of Jacobians (shape (n, 2, 3)).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

# Regularisers of the reciprocal radii. beta saturates at 1/sqrt(EPS_BETA) = 316 (the raw
# near-singular samples reach ~1000 along gravity, which scales the costs badly).
EPS_BETA = 1e-5
EPS_ALPHA = 1e-6
SMOOTH_INV_ALPHA = 1e-3  # 1/alpha is O(1) (s/m): the smoothing shifts it by < 1e-3 s/m

Sym = Any


def _gram(J: Sym) -> tuple[Sym, Sym, Sym]:
    """Entries (a11, a12, a22) of A = J J'."""
    a11 = J[0, 0] ** 2 + J[0, 1] ** 2 + J[0, 2] ** 2
    a12 = J[0, 0] * J[1, 0] + J[0, 1] * J[1, 1] + J[0, 2] * J[1, 2]
    a22 = J[1, 0] ** 2 + J[1, 1] ** 2 + J[1, 2] ** 2
    return a11, a12, a22


def inv_beta(J: Sym, v: Sym, eps: float = EPS_BETA) -> Sym:
    """1 / beta: reciprocal force-ellipse radius along v (regularised, smooth, finite)."""
    a11, a12, a22 = _gram(J)
    quad = a11 * v[0] ** 2 + 2 * a12 * v[0] * v[1] + a22 * v[1] ** 2
    return ca.sqrt(quad + eps)


def inv_alpha(J: Sym, v: Sym, eps: float = EPS_ALPHA) -> Sym:
    """1 / alpha: reciprocal velocity-ellipse radius along v (regularised, smooth, finite)."""
    a11, a12, a22 = _gram(J)
    quad_adj = a22 * v[0] ** 2 - 2 * a12 * v[0] * v[1] + a11 * v[1] ** 2
    det = a11 * a22 - a12**2
    # quad_adj and det are >= 0 in exact arithmetic; their rounding errors (~1e-17) are far
    # below the eps terms, so no (non-smooth) clamp is needed to keep the ratio positive.
    num = quad_adj + eps * (v[0] ** 2 + v[1] ** 2)
    # The motion direction v is itself regularised and shrinks to 0 when the arm is at rest;
    # sqrt(x + d^2) - d keeps 1/alpha smooth there (plain sqrt has a kink at v = 0).
    return ca.sqrt(num / (det + eps * (a11 + a22) + eps**2) + SMOOTH_INV_ALPHA**2) - SMOOTH_INV_ALPHA


def alpha(J: Sym, v: Sym, eps: float = EPS_ALPHA) -> Sym:
    """Velocity-ellipse radius along v (regularised)."""
    return 1 / inv_alpha(J, v, eps)


def beta(J: Sym, v: Sym, eps: float = EPS_BETA) -> Sym:
    """Force-ellipse radius along v (regularised)."""
    return 1 / inv_beta(J, v, eps)


def _gram_np(J: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a11 = np.einsum("...j,...j->...", J[..., 0, :], J[..., 0, :])
    a12 = np.einsum("...j,...j->...", J[..., 0, :], J[..., 1, :])
    a22 = np.einsum("...j,...j->...", J[..., 1, :], J[..., 1, :])
    return a11, a12, a22


def alpha_np(J: np.ndarray, v: np.ndarray, eps: float = EPS_ALPHA) -> np.ndarray:
    """Vectorised alpha for J (..., 2, 3) and v (..., 2) (broadcast)."""
    a11, a12, a22 = _gram_np(J)
    vx, vy = v[..., 0], v[..., 1]
    quad_adj = np.maximum(a22 * vx**2 - 2 * a12 * vx * vy + a11 * vy**2, 0.0) + eps * (vx**2 + vy**2)
    det = np.maximum(a11 * a22 - a12**2, 0.0) + eps * (a11 + a22) + eps**2
    # the same smoothing as inv_alpha (so numpy and CasADi agree); eps = 0 gives the exact radius
    smooth = SMOOTH_INV_ALPHA if eps > 0 else 0.0
    with np.errstate(divide="ignore"):
        return 1.0 / (np.sqrt(quad_adj / det + smooth**2) - smooth)


def beta_np(J: np.ndarray, v: np.ndarray, eps: float = EPS_BETA) -> np.ndarray:
    """Vectorised beta for J (..., 2, 3) and v (..., 2) (broadcast)."""
    a11, a12, a22 = _gram_np(J)
    vx, vy = v[..., 0], v[..., 1]
    return 1.0 / np.sqrt(a11 * vx**2 + 2 * a12 * vx * vy + a22 * vy**2 + eps)


def jacobian_np(q: np.ndarray, lengths_m: np.ndarray) -> np.ndarray:
    """Vectorised EE Jacobian of eq. (1): q (n, 3) -> J (n, 2, 3)."""
    q = np.atleast_2d(q)
    phi = np.cumsum(q, axis=1)
    J = np.zeros((q.shape[0], 2, 3))
    for j in range(3):
        # dp/dq_j sums over links i >= j
        J[:, 0, j] = np.sum(lengths_m[j:] * np.cos(phi[:, j:]), axis=1)
        J[:, 1, j] = np.sum(lengths_m[j:] * np.sin(phi[:, j:]), axis=1)
    return J


def fk_np(q: np.ndarray, lengths_m: np.ndarray) -> np.ndarray:
    """Vectorised forward kinematics of eq. (1): q (n, 3) -> p (n, 2)."""
    q = np.atleast_2d(q)
    phi = np.cumsum(q, axis=1)
    return np.stack(
        [np.sum(lengths_m * np.sin(phi), axis=1), -np.sum(lengths_m * np.cos(phi), axis=1)], axis=1
    )
