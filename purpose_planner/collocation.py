"""Direct collocation of the task-specific trajectory optimisation (seed eqs. 5-8).

Transcription: ``grid`` intervals of equal length h = T / grid over the free duration
T = tF - t0 (the dynamics are time invariant, so t0 = 0 loses nothing). In each interval the
state x = [q, qd] is a polynomial of degree ``d`` through the knot and ``d`` Legendre points
(orthogonal collocation); the torque is constant per interval. At every collocation point:

    qd_poly'(t) = qd                                   (kinematics)
    M(q) qd_poly'(t) + C(q, qd) qd + g(q) = u          (eq. 4, implicit: no inverse of M)

The left side is evaluated by recursive Newton-Euler (``purpose_robot.model.rnea``).

The implicit form keeps every constraint a short polynomial of sin/cos terms, so IPOPT's exact
derivatives are cheap and sparse. Joint range and speed limits hold at every knot and
collocation point (box bounds), the torque bound on every interval.

Costs are integrated with the collocation quadrature. Pose terms ("request pose on demand"):

    strong  R_pf ubar'ubar / beta(x, v_f)               v_f: gravity + external force
    fast    R_pv qdbar'qdbar / alpha(x, v_m)            v_m: this knot -> next knot
    blend   both, with the relative radii alpha_bar, beta_bar (workspace.RadiusNormaliser)

Decision vector ``w`` (all scaled ~1): [T, X (grid+1, 6), Xc (grid, d, 6), Ubar (grid, 3)]
with Ubar = u / u_max.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from purpose_planner import manipulability as mp
from purpose_planner.tasks import PlannerOptions
from purpose_planner.workspace import radius_normaliser
from purpose_robot.description import Robot
from purpose_robot.model import arm_model

SPEED_CHECKS_PER_INTERVAL = 24  # interior points per interval where the speed caps are enforced
RANGE_CHECKS_PER_INTERVAL = 24  # ... and where the joint range is
# qrqp can spin in singular steps on a degenerate active set: cap each QP (the pass is a polish).
QP_MAX_ITER = 10
OBJECTIVE_SCALE = 1e-3  # the Table I costs are O(1e4); IPOPT converges better near O(10)
N_PARAM = 2 + 1 + 2 + 7  # target (2), payload (1), force direction (2), weights (7)


@dataclass
class Transcription:
    """A compiled NLP of one problem structure (task, grid, degree, end condition)."""

    task: str
    grid: int
    degree: int
    fixed_final_pose: bool
    tau: np.ndarray              # (d+1,) collocation points in [0, 1], 0 first
    solvers: dict[str, Any]      # pass name -> ca.nlpsol
    n_w: int
    lbg: np.ndarray
    ubg: np.ndarray
    funcs: dict[str, ca.Function]
    options: PlannerOptions
    nlp: dict[str, Any]

    def solver(self, name: str) -> Any:
        """The compiled solver of pass ``name`` (built on first use, then cached)."""
        if name not in self.solvers:
            self.solvers[name] = make_solver(name, self.nlp, self.options)
        return self.solvers[name]

    # --- layout of w ---------------------------------------------------------------
    def index(self) -> dict[str, Any]:
        N, d = self.grid, self.degree
        i_T = 0
        i_X = 1
        i_Xc = i_X + (N + 1) * 6
        i_U = i_Xc + N * d * 6
        return {"T": i_T, "X": i_X, "Xc": i_Xc, "U": i_U, "end": i_U + N * 3}

    def unpack(self, w: np.ndarray) -> dict[str, Any]:
        ix = self.index()
        N, d = self.grid, self.degree
        return {
            "T": float(w[ix["T"]]),
            "X": w[ix["X"]:ix["Xc"]].reshape(N + 1, 6),
            "Xc": w[ix["Xc"]:ix["U"]].reshape(N, d, 6),
            "Ubar": w[ix["U"]:ix["end"]].reshape(N, 3),
        }

    def pack(self, T: float, X: np.ndarray, Xc: np.ndarray, Ubar: np.ndarray) -> np.ndarray:
        return np.concatenate([[T], np.ravel(X), np.ravel(Xc), np.ravel(Ubar)])


EXPAND = True


def _lagrange(tau: np.ndarray, r: int, s: float) -> float:
    """Lagrange basis polynomial r of the points tau, at s."""
    out = 1.0
    for m in range(len(tau)):
        if m != r:
            out *= (s - tau[m]) / (tau[r] - tau[m])
    return out


def build_transcription(task: str, grid: int, degree: int, fixed_final_pose: bool,
                        robot: Robot, options: PlannerOptions) -> Transcription:
    """Build and compile the NLP; parameters are set per solve (see :data:`N_PARAM`)."""
    model = arm_model(robot)
    N, d = grid, degree
    tau = np.append(0.0, ca.collocation_points(d, "legendre"))
    C = np.zeros((d + 1, d + 1))  # C[r, j]: derivative of basis r at point j
    D = np.zeros(d + 1)           # D[r]: basis r at s = 1
    B = np.zeros(d + 1)           # B[j]: quadrature weight of point j
    for r in range(d + 1):
        coeff = np.poly1d([1.0])
        for m in range(d + 1):
            if m != r:
                coeff *= np.poly1d([1.0, -tau[m]]) / (tau[r] - tau[m])
        D[r] = coeff(1.0)
        dcoeff = np.polyder(coeff)
        for j in range(d + 1):
            C[r, j] = dcoeff(tau[j])
        B[r] = np.polyint(coeff)(1.0)

    u_max = robot.u_max
    qd_max = robot.qd_max
    par = ca.SX.sym("par", N_PARAM)
    # par = [target (2), payload, force direction (2), R_t, R_u (3), R_v, R_pf, R_pv]
    payload, fdir = par[2], par[3:5]
    R_u, R_pf, R_pv = par[6:9], par[10], par[11]

    # Extra points inside each interval where the speed caps and the joint range are enforced
    # too: the polynomial between collocation points would otherwise overshoot them (~5 %).
    # Speeds peak sharply and need a fine comb; angles are smoother and need few points.
    s_speed = np.linspace(0.0, 1.0, SPEED_CHECKS_PER_INTERVAL + 2)[1:-1]
    s_range = np.linspace(0.0, 1.0, RANGE_CHECKS_PER_INTERVAL + 2)[1:-1]
    basis_speed = np.array([[_lagrange(tau, r, s) for r in range(d + 1)] for s in s_speed])
    basis_range = np.array([[_lagrange(tau, r, s) for r in range(d + 1)] for s in s_range])

    # --- one interval as a small SX function, mapped over the grid --------------------
    xk = ca.SX.sym("xk", 6)
    xc = ca.SX.sym("xc", 6, d)
    ub = ca.SX.sym("ub", 3)
    xn = ca.SX.sym("xn", 6)
    T = ca.SX.sym("T")
    h = T / N
    normaliser = radius_normaliser(robot) if task == "blend" else None
    u = ub * u_max
    pts = [xk] + [xc[:, j] for j in range(d)]
    dp = model.fk(xn[0:3]) - model.fk(xk[0:3])
    v_m = dp / ca.sqrt(ca.dot(dp, dp) + options.direction_eps_m**2)   # motion direction, knot -> next
    x_end = sum(D[r] * pts[r] for r in range(d + 1))
    g_int = [xn - x_end]
    cost = 0
    for j in range(1, d + 1):
        xdot = sum(C[r, j] * pts[r] for r in range(d + 1)) / h
        q_j, qd_j = pts[j][0:3], pts[j][3:6]
        g_int.append(xdot[0:3] - qd_j)
        g_int.append(model.rnea(q_j, qd_j, xdot[3:6], payload) - u)
        L = ca.dot(R_u * u, u)
        qdbar = qd_j / qd_max
        Jq = model.jac(q_j)
        if task == "strong":
            L += R_pf * ca.dot(ub, ub) * mp.inv_beta(Jq, fdir)
        elif task == "fast":
            L += R_pv * ca.dot(qdbar, qdbar) * mp.inv_alpha(Jq, v_m)
        else:
            assert normaliser is not None
            p_j = model.fk(q_j)
            # 1 / alpha_bar = alpha_max(p, v) / alpha(q, v); the same for beta
            L += R_pv * ca.dot(qdbar, qdbar) * mp.inv_alpha(Jq, v_m) * ca.exp(
                normaliser.log_max_radius("alpha", p_j, v_m))
            L += R_pf * ca.dot(ub, ub) * mp.inv_beta(Jq, fdir) * ca.exp(
                normaliser.log_max_radius("beta", p_j, fdir))
        cost = cost + h * B[j] * L
    x_checks = [sum(basis_speed[i, r] * pts[r][3:6] for r in range(d + 1)) for i in range(len(s_speed))]
    x_checks += [sum(basis_range[i, r] * pts[r][0:3] for r in range(d + 1)) for i in range(len(s_range))]
    interval = ca.Function(
        "interval", [xk, xc, ub, xn, T, par],
        [ca.vertcat(*g_int), cost, ca.vertcat(*x_checks)],
    )
    n_eq = 6 + 6 * d

    # --- the NLP over the grid (MX, mapped interval function) ---------------------------
    Tm = ca.MX.sym("T")
    X = ca.MX.sym("X", 6, N + 1)
    Xc = ca.MX.sym("Xc", 6, N * d)
    Ub = ca.MX.sym("Ub", 3, N)
    pm = ca.MX.sym("par", N_PARAM)
    g_all, cost_all, checks = interval.map(N, "serial")(X[:, :N], Xc, Ub, X[:, 1:], Tm, pm)
    g_list: list[Any] = [ca.vec(g_all)]
    lbg: list[float] = [0.0] * (n_eq * N)
    ubg: list[float] = [0.0] * (n_eq * N)
    xlo, xhi = state_box(robot, options)
    g_list.append(ca.vec(checks))
    per_interval_lo = np.concatenate([np.tile(xlo[3:], len(s_speed)), np.tile(xlo[:3], len(s_range))])
    per_interval_hi = np.concatenate([np.tile(xhi[3:], len(s_speed)), np.tile(xhi[:3], len(s_range))])
    lbg += np.tile(per_interval_lo, N).tolist()
    ubg += np.tile(per_interval_hi, N).tolist()
    J_cost = pm[5] * Tm + ca.sum2(cost_all)

    q_F, qd_F = X[0:3, N], X[3:6, N]
    fk_f = model.fk
    if task == "fast":
        pd_F = model.jac(q_F) @ qd_F
        J_cost = J_cost + pm[9] / (ca.dot(pd_F, pd_F) + options.speed_eps_m2_s2)
        g_list += [pd_F[0] - pd_F[1], pd_F[0]]     # 45 deg: pd_x = pd_y > 0
        lbg += [0.0, 0.0]
        ubg += [0.0, ca.inf]
    elif not fixed_final_pose:
        g_list.append(fk_f(q_F) - pm[0:2])
        lbg += [0.0, 0.0]
        ubg += [0.0, 0.0]
    # (rest at the end, qd_F = 0, and a fixed final pose are bounds on w, see bounds())

    w = ca.vertcat(Tm, ca.vec(X), ca.vec(Xc), ca.vec(Ub))
    # vec() is column-major: X columns are knots, matching Transcription.unpack's (N+1, 6) rows
    g = ca.vertcat(*g_list)
    f = OBJECTIVE_SCALE * J_cost
    nlp = {"x": w, "p": pm, "f": f, "g": g}

    solvers: dict[str, Any] = {}
    funcs = {"g": ca.Function("g", [w, pm], [g]), "f": ca.Function("f", [w, pm], [f / OBJECTIVE_SCALE])}
    return Transcription(task, N, d, fixed_final_pose, tau, solvers, int(w.numel()),
                         np.array(lbg), np.array(ubg), funcs, options, nlp)


def state_box(robot: Robot, options: PlannerOptions) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of x = [q, qd] used in the NLP: the joint range, and the speed caps shrunk by
    ``options.speed_margin`` so the polynomial between constrained points stays within the caps."""
    qd_cap = robot.qd_max * (1.0 - options.speed_margin)
    return np.concatenate([robot.q_min, -qd_cap]), np.concatenate([robot.q_max, qd_cap])


def bounds(tr: Transcription, robot: Robot, start_q: np.ndarray, final_q: np.ndarray | None,
           min_duration_s: float, max_duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Box bounds on w: limits, the fixed start at rest, rest (and pose) at the end."""
    N, d = tr.grid, tr.degree
    xlo, xhi = state_box(robot, tr.options)
    Xlo = np.tile(xlo, (N + 1, 1))
    Xhi = np.tile(xhi, (N + 1, 1))
    Xlo[0] = Xhi[0] = np.concatenate([start_q, np.zeros(3)])
    if tr.task != "fast":
        Xlo[N, 3:] = Xhi[N, 3:] = 0.0
        if final_q is not None:
            Xlo[N, :3] = Xhi[N, :3] = final_q
    Xclo = np.tile(xlo, (N, d, 1))
    Xchi = np.tile(xhi, (N, d, 1))
    Ulo = -np.ones((N, 3))
    Uhi = np.ones((N, 3))
    lbw = tr.pack(min_duration_s, Xlo, Xclo, Ulo)
    ubw = tr.pack(max_duration_s, Xhi, Xchi, Uhi)
    return lbw, ubw


def make_solver(name: str, nlp: dict[str, Any], options: PlannerOptions) -> Any:
    """One solver pass: "ipopt" (cold), "ipopt_warm" (warm-started re-solve) or "sqp"."""
    ipopt_common: dict[str, Any] = {
        "print_level": 0, "sb": "yes", "max_iter": options.ipopt_max_iter, "tol": options.tol,
        "acceptable_tol": 1e-5, "linear_solver": "mumps",
    }
    if name == "ipopt":
        return ca.nlpsol("ipopt_pass", "ipopt", nlp, {
            "expand": EXPAND, "print_time": False,
            "ipopt": {**ipopt_common, "mu_strategy": "adaptive"},
        })
    if name == "ipopt_warm":
        return ca.nlpsol("ipopt_warm_pass", "ipopt", nlp, {
            "expand": EXPAND, "print_time": False,
            "ipopt": {**ipopt_common, "warm_start_init_point": "yes", "mu_init": 1e-5,
                      "warm_start_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6,
                      "warm_start_slack_bound_push": 1e-6, "warm_start_slack_bound_frac": 1e-6,
                      "warm_start_bound_frac": 1e-6},
        })
    if name == "sqp":
        return ca.nlpsol("sqp_pass", "sqpmethod", nlp, {
            "expand": EXPAND, "print_time": False, "print_header": False,
            "print_iteration": False, "print_status": False,
            "max_iter": options.sqp_max_iter, "tol_pr": 1e-7, "tol_du": 1e-5,
            "convexify_strategy": "regularize", "qpsol": "qrqp",
            "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False,
                              "max_iter": QP_MAX_ITER},
            "error_on_fail": False,
        })
    raise ValueError(f"unknown solver pass {name!r}")
