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

from purpose_planner.manipulability import (
    EPS_ALPHA,
    EPS_BETA,
    SMOOTH_INV_ALPHA,
    _adj_det3_np,
    _gram3_np,
    _quad3_np,
    alpha_np,
    beta_np,
    fk_np,
    jacobian_np,
)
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
        q: (m, n) rad; p: (m, 2) m EE positions (3 in 3-D); J: (m, 2, n) EE Jacobians (3 rows in
        3-D); tree: kNN over p.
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
    q = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes))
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
        self.robot = robot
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
            Jq = jacobian_np(np.asarray(q)[None, :], self.robot.lengths_m)
            r = np.append(r, radius(Jq, np.asarray(v)[None, :]))
        return float(r.max())


@lru_cache(maxsize=2)
def radius_normaliser(robot: Robot = REFERENCE_ROBOT) -> RadiusNormaliser:
    """Cached normaliser of ``robot`` (built in well under a second)."""
    return RadiusNormaliser(robot)


# ---------------------------------------------------------------- 3-D (issue 15 item 3)
#
# The same construction for a spatial arm (a RobotModel from its URDF, positions and a 3 x n
# Jacobian in the base frame):
# 1. seeded uniform joint-space samples in the URDF range (a 10 deg grid is 36^7 points for 7
#    joints), their EE positions and Jacobians from the URDF dynamics;
# 2. at every node of a regular 3-D grid (GRID_STEP_3D_M) the exact kNN maximum (k = 50) of the
#    radius along N_DIRECTIONS_3D unit directions spread over a hemisphere (a radius along v equals
#    the one along -v);
# 3. log(max radius) fitted per node by the even polynomials of degree <= 4 on the sphere (the
#    15 monomials of degree 4 in (vx, vy, vz) span them on the unit sphere: the 3-D analogue of the
#    2-D Fourier series in 2 theta, no angles, no wrap-around);
# 4. the 15 + 15 coefficients interpolated over the grid by one CasADi cubic B-spline.
# exp of the result is positive; it is C2 in p and smooth in v.

GRID_STEP_3D_M = 0.10
N_DIRECTIONS_3D = 48
N_SAMPLES_3D = 40_000
DEGREE_3D = 4              # even degree of the direction polynomials (15 features; 6: 28, 8: 45)


def _exponents(degree: int) -> list[tuple[int, int, int]]:
    """Exponents of the monomials of exactly ``degree`` in (vx, vy, vz): on the unit sphere they span
    every even polynomial of degree <= ``degree`` (multiply lower ones by |v|^2 = 1)."""
    return [(a, b, degree - a - b) for a in range(degree, -1, -1) for b in range(degree - a, -1, -1)]


def hemisphere_directions(n: int = N_DIRECTIONS_3D) -> np.ndarray:
    """n unit vectors spread evenly over the hemisphere z >= 0 (a Fibonacci lattice), (n, 3)."""
    i = np.arange(n) + 0.5
    z = i / n
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(1.0 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _sphere_features_np(v: np.ndarray, degree: int = DEGREE_3D) -> np.ndarray:
    return np.stack([v[..., 0] ** a * v[..., 1] ** b * v[..., 2] ** c for a, b, c in _exponents(degree)], axis=-1)


def _sphere_features_ca(v: Any, degree: int = DEGREE_3D) -> list[Any]:
    return [v[0] ** a * v[1] ** b * v[2] ** c for a, b, c in _exponents(degree)]


def sample_joint_space_3d(model: Any, n_samples: int = N_SAMPLES_3D, seed: int = 0) -> WorkspaceSamples:
    """Seeded uniform samples of a spatial arm's joint range (``RobotModel``) and their EE
    positions (n, 3) and Jacobians (n, 3, joints) in the base frame."""
    dyn = model.dynamics()
    if len(dyn.position_axes) != 3:
        raise ValueError(f"{model.name}: a planar arm; use sample_joint_space (the 2-D normaliser)")
    rng = np.random.default_rng(seed)
    q = rng.uniform(model.q_min_rad, model.q_max_rad, size=(n_samples, model.n_joints))
    p = np.asarray(dyn.fk.map(n_samples)(q.T)).T
    J = np.asarray(dyn.jac.map(n_samples)(q.T)).reshape(3, n_samples, model.n_joints, order="F")
    J = np.transpose(J, (1, 0, 2))
    return WorkspaceSamples(q=q, p=p, J=J, tree=cKDTree(p))


class RadiusNormaliser3D:
    """Smooth kNN-maximum of alpha and beta over a spatial arm's workspace (see the comment above).

    ``degree`` (even, >= 2) sets the direction polynomials and ``n_directions`` the fitted
    directions (default 48 for degree 4, else about 3.4 per feature): docs/robot_model.md has the
    measured error against the literal kNN maximum per degree.
    """

    def __init__(self, model: Any, samples: WorkspaceSamples | None = None, grid_step_m: float = GRID_STEP_3D_M,
                 degree: int = DEGREE_3D, n_directions: int | None = None):
        if degree < 2 or degree % 2:
            raise ValueError(f"degree must be even and >= 2, got {degree}")
        self.degree = degree
        n_feat = len(_exponents(degree))
        if n_directions is None:
            n_directions = N_DIRECTIONS_3D if degree == DEGREE_3D else int(np.ceil(3.4 * n_feat))
        if n_directions < n_feat:
            raise ValueError(f"n_directions {n_directions} < the {n_feat} features of degree {degree}")
        self.samples = samples if samples is not None else sample_joint_space_3d(model)
        lo = self.samples.p.min(axis=0) - grid_step_m
        hi = self.samples.p.max(axis=0) + grid_step_m
        self.grid = [np.arange(a, b + 1e-9, grid_step_m) for a, b in zip(lo, hi, strict=True)]
        g = np.meshgrid(*self.grid, indexing="ij")
        nodes = np.stack([x.ravel() for x in g], axis=1)
        idx = self.samples.neighbours(nodes)                                   # (m, k)
        dirs = hemisphere_directions(n_directions)
        feats = _sphere_features_np(dirs, degree)                              # (d, features)
        rmax = {"alpha": np.empty((len(nodes), len(dirs))), "beta": np.empty((len(nodes), len(dirs)))}
        smooth = SMOOTH_INV_ALPHA
        for start in range(0, len(nodes), 2000):                               # bounded memory
            J = self.samples.J[idx[start:start + 2000]]                        # (c, k, 3, n)
            A = _gram3_np(J)                                                   # once per chunk
            adj, det = _adj_det3_np(A + EPS_ALPHA * np.eye(3))
            for j, d in enumerate(dirs):                                       # as alpha_np / beta_np
                inv_a = np.sqrt(np.maximum(_quad3_np(d, adj), 0.0) / det + smooth**2) - smooth
                rmax["alpha"][start:start + 2000, j] = (1.0 / inv_a).max(axis=1)
                rmax["beta"][start:start + 2000, j] = (1.0 / np.sqrt(_quad3_np(d, A) + EPS_BETA)).max(axis=1)
        fit = np.linalg.pinv(feats)                                            # least squares, once
        coefs = {name: (fit @ np.log(rmax[name]).T).T for name in ("alpha", "beta")}   # (m, features)
        self.n_features = feats.shape[1]
        both = np.concatenate([coefs["alpha"], coefs["beta"]], axis=1)          # (m, 2 features), C order
        shape = tuple(len(a) for a in self.grid)
        # Cubic interpolating B-spline, fitted axis by axis (not-a-knot knots, a 1-D solve per axis:
        # ca.interpolant's global fit takes ~30 s on this grid), then handed to CasADi as coefficients.
        from scipy.interpolate import BSpline

        C = both.reshape(*shape, -1)
        knots = []
        for ax, x in enumerate(self.grid):
            k = np.concatenate([[x[0]] * 4, x[2:-2], [x[-1]] * 4])
            B = BSpline.design_matrix(x, k, 3).toarray()
            C = np.moveaxis(np.tensordot(np.linalg.inv(B), np.moveaxis(C, ax, 0), axes=(1, 0)), 0, ax)
            knots.append(k.tolist())
        # CasADi wants the grid flattened column-major (first axis fastest), outputs fastest.
        coef = C.transpose(2, 1, 0, 3).ravel()
        spline = ca.Function.bspline("log_max_radius_coef_3d", knots, coef.tolist(), [3, 3, 3], both.shape[1])
        # A call node, never inlined: the planner's stages are SX, and an MX B-spline has no SX
        # expansion ("'eval_sx' not defined for BSpline": the Panda's blend could not be built).
        p_in = ca.MX.sym("p", 3)
        self._both = ca.Function("log_max_radius_coef_3d_call", [p_in], [spline(p_in)], {"never_inline": True})

    def log_max_radii(self, p: Any, v_alpha: Any, v_beta: Any) -> tuple[Any, Any]:
        """log of the smoothed kNN-maximum alpha along v_alpha and beta along v_beta at p (3,)."""
        coef = self._both(ca.vertcat(p[0], p[1], p[2]))
        n = self.n_features
        fa, fb = _sphere_features_ca(v_alpha, self.degree), _sphere_features_ca(v_beta, self.degree)
        return (sum(coef[i] * fa[i] for i in range(n)), sum(coef[n + i] * fb[i] for i in range(n)))

    def log_max_radius(self, name: str, p: Any, v: Any) -> Any:
        log_alpha, log_beta = self.log_max_radii(p, v, v)
        return log_alpha if name == "alpha" else log_beta

    def max_radius_np(self, name: str, p: np.ndarray, v: np.ndarray) -> float:
        return float(np.exp(float(self.log_max_radius(name, ca.DM(p), ca.DM(v)))))

    def exact_max_radius_np(self, name: str, p: np.ndarray, v: np.ndarray) -> float:
        """The paper's literal kNN maximum at p (3,) along unit v (3,)."""
        idx = self.samples.neighbours(np.asarray(p))[0]
        radius = alpha_np if name == "alpha" else beta_np
        return float(radius(self.samples.J[idx], np.asarray(v)[None, :]).max())


@lru_cache(maxsize=2)
def radius_normaliser_3d(model: Any) -> RadiusNormaliser3D:
    """Cached 3-D normaliser of a spatial arm (a ``RobotModel``; 7-65 s to build for the Panda)."""
    return RadiusNormaliser3D(model)
