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
batches of Jacobians (shape (m, 2, n)).

**In 3-D** (issue 15 item 3), eqs. 2-3 hold unchanged with a 3 x n position Jacobian and a unit
v in R^3: the functions dispatch on the number of rows of J (2: the planar forms above, exactly
as before; 3: the spatial forms). The regularisation is the same Tikhonov form,

    1/alpha = sqrt(v' adj(B) v / det B),   B = A + e I (3 x 3),

with the adjugate and determinant of B written out (polynomials in J, no inverse), plus the
same SMOOTH_INV_ALPHA shift; 1/beta = sqrt(v' A v + eps_beta) as in 2-D. For eps = 0 the numpy
forms are the exact radii.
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


def _sum(terms: list[Sym]) -> Sym:
    out = terms[0]
    for t in terms[1:]:
        out = out + t
    return out


def _dot_rows(J: Sym, i: int, k: int) -> Sym:
    """(J J')_ik, summed over the columns in order (for 3 columns the same operations as before)."""
    return _sum([J[i, j] * J[k, j] if i != k else J[i, j] ** 2 for j in range(J.shape[1])])


def _gram(J: Sym) -> tuple[Sym, Sym, Sym]:
    """Entries (a11, a12, a22) of A = J J' (J: 2 x n)."""
    return _dot_rows(J, 0, 0), _dot_rows(J, 0, 1), _dot_rows(J, 1, 1)


def _rows(J: Sym) -> int:
    return int(J.shape[0])


def _gram3(J: Sym) -> list[list[Sym]]:
    """A = J J' (J: 3 x n) as nested lists, symmetric."""
    a = [[_dot_rows(J, i, k) if k >= i else None for k in range(3)] for i in range(3)]
    return [[a[min(i, k)][max(i, k)] for k in range(3)] for i in range(3)]


def _adj_det3(B: list[list[Sym]]) -> tuple[list[list[Sym]], Sym]:
    """Adjugate and determinant of a symmetric 3 x 3 B (cofactors written out)."""
    c00 = B[1][1] * B[2][2] - B[1][2] * B[2][1]
    c01 = B[1][2] * B[2][0] - B[1][0] * B[2][2]
    c02 = B[1][0] * B[2][1] - B[1][1] * B[2][0]
    c11 = B[0][0] * B[2][2] - B[0][2] * B[2][0]
    c12 = B[0][1] * B[2][0] - B[0][0] * B[2][1]
    c22 = B[0][0] * B[1][1] - B[0][1] * B[1][0]
    det = B[0][0] * c00 + B[0][1] * c01 + B[0][2] * c02
    return [[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]], det


def _quad3(M: list[list[Sym]], v: Sym) -> Sym:
    return _sum([M[i][i] * v[i] ** 2 for i in range(3)]
                + [2 * M[i][k] * v[i] * v[k] for i in range(3) for k in range(i + 1, 3)])


def _inv_alpha_3d(J: Sym, v: Sym, eps: float) -> Sym:
    A = _gram3(J)
    B = [[A[i][k] + (eps if i == k else 0.0) for k in range(3)] for i in range(3)]
    adj, det = _adj_det3(B)
    return ca.sqrt(_quad3(adj, v) / det + SMOOTH_INV_ALPHA**2) - SMOOTH_INV_ALPHA


def inv_beta(J: Sym, v: Sym, eps: float = EPS_BETA) -> Sym:
    """1 / beta: reciprocal force-ellipse radius along v (regularised, smooth, finite)."""
    if _rows(J) == 3:
        return ca.sqrt(_quad3(_gram3(J), v) + eps)
    a11, a12, a22 = _gram(J)
    quad = a11 * v[0] ** 2 + 2 * a12 * v[0] * v[1] + a22 * v[1] ** 2
    return ca.sqrt(quad + eps)


def inv_alpha(J: Sym, v: Sym, eps: float = EPS_ALPHA) -> Sym:
    """1 / alpha: reciprocal velocity-ellipse radius along v (regularised, smooth, finite)."""
    if _rows(J) == 3:
        return _inv_alpha_3d(J, v, eps)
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


def _gram3_np(J: np.ndarray) -> np.ndarray:
    return J @ np.swapaxes(J, -1, -2)


def _quad3_np(v: np.ndarray, M: np.ndarray) -> np.ndarray:
    """v' M v for symmetric M (..., 3, 3) and v (..., 3) (broadcast), without einsum's slow path."""
    return _quad3([[M[..., i, k] for k in range(3)] for i in range(3)], [v[..., i] for i in range(3)])


def _adj_det3_np(B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rows = [[B[..., i, k] for k in range(3)] for i in range(3)]
    adj, det = _adj_det3(rows)
    return np.stack([np.stack(r, axis=-1) for r in adj], axis=-2), det


def alpha_np(J: np.ndarray, v: np.ndarray, eps: float = EPS_ALPHA) -> np.ndarray:
    """Vectorised alpha for J (..., 2, n) and v (..., 2), or J (..., 3, n) and v (..., 3) (broadcast)."""
    if J.shape[-2] == 3:
        B = _gram3_np(J) + eps * np.eye(3)
        adj, det = _adj_det3_np(B)
        quad = np.maximum(_quad3_np(v, adj), 0.0)
        smooth3 = SMOOTH_INV_ALPHA if eps > 0 else 0.0
        with np.errstate(divide="ignore", invalid="ignore"):
            return 1.0 / (np.sqrt(quad / np.maximum(det, 0.0) + smooth3**2) - smooth3)
    a11, a12, a22 = _gram_np(J)
    vx, vy = v[..., 0], v[..., 1]
    quad_adj = np.maximum(a22 * vx**2 - 2 * a12 * vx * vy + a11 * vy**2, 0.0) + eps * (vx**2 + vy**2)
    det = np.maximum(a11 * a22 - a12**2, 0.0) + eps * (a11 + a22) + eps**2
    # the same smoothing as inv_alpha (so numpy and CasADi agree); eps = 0 gives the exact radius
    smooth = SMOOTH_INV_ALPHA if eps > 0 else 0.0
    with np.errstate(divide="ignore"):
        return 1.0 / (np.sqrt(quad_adj / det + smooth**2) - smooth)


def beta_np(J: np.ndarray, v: np.ndarray, eps: float = EPS_BETA) -> np.ndarray:
    """Vectorised beta for J (..., 2, n) and v (..., 2), or J (..., 3, n) and v (..., 3) (broadcast)."""
    if J.shape[-2] == 3:
        return 1.0 / np.sqrt(_quad3_np(v, _gram3_np(J)) + eps)
    a11, a12, a22 = _gram_np(J)
    vx, vy = v[..., 0], v[..., 1]
    return 1.0 / np.sqrt(a11 * vx**2 + 2 * a12 * vx * vy + a22 * vy**2 + eps)


def jacobian_np(q: np.ndarray, lengths_m: np.ndarray) -> np.ndarray:
    """Vectorised EE Jacobian of eq. (1) of a planar arm: q (m, n) -> J (m, 2, n)."""
    q = np.atleast_2d(q)
    phi = np.cumsum(q, axis=1)
    n = q.shape[1]
    J = np.zeros((q.shape[0], 2, n))
    for j in range(n):
        # dp/dq_j sums over links i >= j
        J[:, 0, j] = np.sum(lengths_m[j:] * np.cos(phi[:, j:]), axis=1)
        J[:, 1, j] = np.sum(lengths_m[j:] * np.sin(phi[:, j:]), axis=1)
    return J


def fk_np(q: np.ndarray, lengths_m: np.ndarray) -> np.ndarray:
    """Vectorised forward kinematics of eq. (1) of a planar arm: q (m, n) -> p (m, 2)."""
    q = np.atleast_2d(q)
    phi = np.cumsum(q, axis=1)
    return np.stack(
        [np.sum(lengths_m * np.sin(phi), axis=1), -np.sum(lengths_m * np.cos(phi), axis=1)], axis=1
    )
