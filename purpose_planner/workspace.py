"""Joint-space sampling of the workspace and the smooth relative-radius normaliser (sec. II-D).

The paper makes alpha and beta comparable by dividing each by the largest radius among the
k = 50 workspace samples nearest the grid point (the point itself included):

    alpha_bar(x) = alpha(q, v) / max_{i in kNN(p(q))} alpha(q_i, v)          (same for beta)

Recomputed literally at every evaluation, that maximum is piecewise constant in p and jumps
whenever a neighbour set changes: a gradient-based solver does not converge on it
(``planning-measurements.md``). Our normaliser keeps the paper's definition at the nodes of a
regular workspace grid and makes it smooth in between and across directions:

1. At every node p_g of a 4 cm grid and for 36 directions theta in [0, pi) (a radius along v
   equals the radius along -v), take the exact kNN maximum of the radius, as the paper does.
2. Fit log(max radius) at each node with a Fourier series in 2*theta (harmonics 0..3): the
   terms cos(2k theta), sin(2k theta) are polynomials of the unit vector v, so no atan2 and no
   wrap-around.
3. Interpolate the 7 Fourier coefficients of alpha and the 7 of beta over the grid with one
   CasADi cubic B-spline of 14 outputs (one evaluation per grid point serves both radii).

The result, ``log_max_radius(p, v)``, is C2 in p and smooth in v; exp of it is positive, so the
relative radius never divides by zero. Its error against the literal kNN maximum is measured in
the tests (median well under 10 %; it is a normaliser, not a radius).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np
from scipy.spatial import cKDTree

from purpose_planner.manipulability import alpha_np, beta_np, fk_np, jacobian_np
from purpose_robot.description import REFERENCE_ROBOT, Robot

K_NEIGHBOURS = 50          # the paper's k
SAMPLE_STEP_RAD = np.pi / 18   # 10 deg joint-space sampling step
GRID_STEP_M = 0.04         # workspace grid of the normaliser
N_DIRECTIONS = 36          # directions in [0, pi) per grid node
N_HARMONICS = 3            # Fourier harmonics of 2*theta


@dataclass(frozen=True)
class WorkspaceSamples:
    """Joint-space samples within the joint range and their workspace images.

    Attributes:
        q: (n, 3) rad; p: (n, 2) m EE positions; J: (n, 2, 3) EE Jacobians; tree: kNN over p.
    """

    q: np.ndarray
    p: np.ndarray
    J: np.ndarray
    tree: Any

    def neighbours(self, points_m: np.ndarray, k: int = K_NEIGHBOURS) -> np.ndarray:
        """Indices (m, k) of the k samples nearest each point (m, 2)."""
        _, idx = self.tree.query(np.atleast_2d(points_m), k=k)
        return np.atleast_2d(idx)


def sample_joint_space(robot: Robot = REFERENCE_ROBOT, step_rad: float = SAMPLE_STEP_RAD) -> WorkspaceSamples:
    """Grid-sample the joint range of ``robot`` with ``step_rad`` and map it to the workspace."""
    axes = [np.linspace(lo, hi, int(round((hi - lo) / step_rad)) + 1)
            for lo, hi in zip(robot.q_min, robot.q_max, strict=True)]
    q = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    p = fk_np(q, robot.lengths_m)
    J = jacobian_np(q, robot.lengths_m)
    return WorkspaceSamples(q=q, p=p, J=J, tree=cKDTree(p))


def _harmonics_np(v: np.ndarray) -> np.ndarray:
    """Fourier features [1, cos 2t, sin 2t, cos 4t, ...] of unit vectors v (..., 2)."""
    c2 = v[..., 0] ** 2 - v[..., 1] ** 2
    s2 = 2 * v[..., 0] * v[..., 1]
    feats = [np.ones_like(c2)]
    ck, sk = c2, s2
    for _ in range(N_HARMONICS):
        feats += [ck, sk]
        ck, sk = ck * c2 - sk * s2, sk * c2 + ck * s2
    return np.stack(feats, axis=-1)


def _harmonics_ca(v: Any) -> list[Any]:
    c2 = v[0] ** 2 - v[1] ** 2
    s2 = 2 * v[0] * v[1]
    feats: list[Any] = [1]
    ck, sk = c2, s2
    for _ in range(N_HARMONICS):
        feats += [ck, sk]
        ck, sk = ck * c2 - sk * s2, sk * c2 + ck * s2
    return feats


class RadiusNormaliser:
    """Smooth kNN-maximum of alpha and beta over the workspace (see module docstring)."""

    def __init__(self, robot: Robot = REFERENCE_ROBOT, samples: WorkspaceSamples | None = None):
        self.samples = samples if samples is not None else sample_joint_space(robot)
        reach = robot.reach_m + GRID_STEP_M
        self.grid_x = np.arange(-reach, reach + 1e-9, GRID_STEP_M)
        self.grid_y = self.grid_x.copy()
        gx, gy = np.meshgrid(self.grid_x, self.grid_y, indexing="ij")
        nodes = np.stack([gx.ravel(), gy.ravel()], axis=1)
        idx = self.samples.neighbours(nodes)                         # (m, k)
        theta = np.arange(N_DIRECTIONS) * np.pi / N_DIRECTIONS
        dirs = np.stack([np.cos(theta), np.sin(theta)], axis=1)      # (d, 2)
        J = self.samples.J[idx]                                      # (m, k, 2, 3)
        feats = _harmonics_np(dirs)                                  # (d, 7)
        self._coef: dict[str, np.ndarray] = {}
        for name, radius in (("alpha", alpha_np), ("beta", beta_np)):
            rmax = np.stack([radius(J, d[None, None, :]).max(axis=1) for d in dirs], axis=1)  # (m, d)
            coef, *_ = np.linalg.lstsq(feats, np.log(rmax).T, rcond=None)                   # (7, m)
            coef = coef.T.reshape(len(self.grid_x), len(self.grid_y), -1)
            self._coef[name] = coef
        both = np.concatenate([self._coef["alpha"], self._coef["beta"]], axis=2)
        # CasADi wants the values flattened column-major over the grid, outputs fastest.
        values = np.transpose(both, (2, 0, 1)).reshape(both.shape[2], -1, order="F").T.ravel()
        self._both = ca.interpolant("log_max_radius_coef", "bspline", [self.grid_x, self.grid_y], values.tolist())

    def log_max_radii(self, p: Any, v_alpha: Any, v_beta: Any) -> tuple[Any, Any]:
        """log of the smoothed kNN-maximum alpha along v_alpha and beta along v_beta at p
        (one B-spline evaluation for both)."""
        coef = self._both(ca.vertcat(p[0], p[1]))
        n = 2 * N_HARMONICS + 1
        fa, fb = _harmonics_ca(v_alpha), _harmonics_ca(v_beta)
        return (sum(coef[i] * fa[i] for i in range(n)), sum(coef[n + i] * fb[i] for i in range(n)))

    def log_max_radius(self, name: str, p: Any, v: Any) -> Any:
        """log of the (smoothed) kNN-maximum radius ``name`` ("alpha"|"beta") at p along v."""
        log_alpha, log_beta = self.log_max_radii(p, v, v)
        return log_alpha if name == "alpha" else log_beta

    def max_radius_np(self, name: str, p: np.ndarray, v: np.ndarray) -> float:
        """Numeric smoothed maximum radius at one point p (2,) along unit v (2,)."""
        return float(np.exp(float(self.log_max_radius(name, ca.DM(p), ca.DM(v)))))

    def exact_max_radius_np(self, name: str, p: np.ndarray, v: np.ndarray, q: np.ndarray | None = None) -> float:
        """The paper's literal kNN maximum at p along v (the point q itself included if given)."""
        idx = self.samples.neighbours(np.asarray(p))[0]
        J = self.samples.J[idx]
        radius = alpha_np if name == "alpha" else beta_np
        r = radius(J, np.asarray(v)[None, :])
        if q is not None:
            Jq = jacobian_np(np.asarray(q)[None, :], REFERENCE_ROBOT.lengths_m)
            r = np.append(r, radius(Jq, np.asarray(v)[None, :]))
        return float(r.max())


@lru_cache(maxsize=2)
def radius_normaliser(robot: Robot = REFERENCE_ROBOT) -> RadiusNormaliser:
    """Cached normaliser of ``robot`` (built in well under a second)."""
    return RadiusNormaliser(robot)
