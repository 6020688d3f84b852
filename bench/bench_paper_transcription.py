"""Does the paper's transcription make strong linger and blend shorter? Trapezoid vs our planner.

    python bench/bench_paper_transcription.py [--knots 20,60] [--sweep] [--sweep-knots 20,25,30]
                                              [--payloads 5,6,7] [--initial 2,3,4]

The paper solved eqs. (6) and (8) with OptimTraj: trapezoidal direct collocation on a 20-point
grid (state and torque at the knots, torque linear between knots, trapezoid dynamics defects
x_k+1 - x_k = h/2 (f_k + f_k+1) with the explicit forward dynamics, trapezoid quadrature of the
cost, limits only at the knots), interior point from the paper's guess (joint-space line from
[0, 0, 0] to [pi, 0, 0], zero speed and torque). This script builds that transcription with the
project's own pieces, so the costs are the planner's: the arm model (``purpose_robot.model``),
1/alpha and 1/beta (``manipulability``), the smooth kNN normaliser of blend (``workspace``),
Table I (``tasks.TABLE_I``), the state box and speed margin, duration bounds, objective scaling
and IPOPT + MUMPS settings of ``collocation``; the motion direction runs from each knot to the
next (the last knot, at rest, reuses the previous one), the force direction is gravity, the
final pose is fixed at [pi, 0, 0] (full reach, as the planner does). The initial duration is the
planner's (3 s).

For strong and blend it prints one row per transcription (trapezoid with each ``--knots``, and
our planner: Legendre degree 5, 20 intervals): status, duration, RMS torque (exact for the
linear torque), peak |u| per joint, cost, and the interval error: RK4 of the true dynamics at
0.5 ms from each knot, torque interpolated linearly as the trapezoid assumes (the planner:
constant per interval), against the next knot, and the largest |qd| / cap on those rollouts
(limits at knots only are not limits). "RMS needed" is the RMS of the torque the true dynamics
need for the motion the knots describe (trapezoid: the cubic through each interval's end
positions and speeds; planner: its own polynomials), against the plan's own RMS torque.
``--sweep`` repeats the trapezoid over neighbouring problems (knots, payloads, initial
durations; cf. ``bench_blend_vs_strong.py``) and counts how often blend is shorter than strong.
Costs are each transcription's own objective (quadratures differ). About 20 s; ``--sweep`` adds
5-10 min; 100 knots make blend take minutes (2000+ IPOPT iterations).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from purpose_planner import manipulability as mp  # noqa: E402
from purpose_planner.collocation import N_PARAM, OBJECTIVE_SCALE, make_solver, state_box  # noqa: E402
from purpose_planner.planner import Planner  # noqa: E402
from purpose_planner.tasks import TABLE_I, PlannerOptions, PlanRequest  # noqa: E402
from purpose_planner.workspace import radius_normaliser  # noqa: E402
from purpose_robot.description import REFERENCE_ROBOT, TASK_PAYLOAD_KG, UPRIGHT_TARGET_M  # noqa: E402
from purpose_robot.model import arm_model  # noqa: E402

ROBOT = REFERENCE_ROBOT
OPTIONS = PlannerOptions()
START_Q = np.zeros(3)
FINAL_Q = np.array([math.pi, 0.0, 0.0])   # the upright target at full reach: the pose is fixed
CHECK_DT_S = 5e-4                          # RK4 step of the interval check (the planner's)


@dataclass
class Trapezoid:
    """The trapezoidal NLP of one task and knot count; w = [T, X (6, n) column-wise, Ubar (3, n)]."""

    task: str
    knots: int
    solver: Any
    n_g: int

    def unpack(self, w: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        n = self.knots
        return float(w[0]), w[1:1 + 6 * n].reshape(n, 6), w[1 + 6 * n:].reshape(n, 3) * ROBOT.u_max


def build(task: str, knots: int) -> Trapezoid:
    """OptimTraj's trapezoidal transcription of eq. (6) (strong) or eq. (8) (blend)."""
    model = arm_model(ROBOT)
    u_max, qd_max = ROBOT.u_max, ROBOT.qd_max
    par = ca.SX.sym("par", N_PARAM)     # the planner's parameter layout (collocation.N_PARAM)
    payload, fdir, R_u, R_pf, R_pv = par[2], par[3:5], par[6:9], par[10], par[11]
    x, ub, v_m = ca.SX.sym("x", 6), ca.SX.sym("ub", 3), ca.SX.sym("v_m", 2)
    u = ub * u_max
    xdot = ca.vertcat(x[3:], model.forward_dynamics(x[:3], x[3:], u, payload))
    Jq = model.jac(x[:3])
    qdbar = x[3:] / qd_max
    L = ca.dot(R_u * u, u)              # the integrand of eqs. (6), (8) at one knot
    if task == "strong":
        L += R_pf * ca.dot(ub, ub) * mp.inv_beta(Jq, fdir)
    else:
        log_a, log_b = radius_normaliser(ROBOT).log_max_radii(model.fk(x[:3]), v_m, fdir)
        L += R_pv * ca.dot(qdbar, qdbar) * mp.inv_alpha(Jq, v_m) * ca.exp(log_a)
        L += R_pf * ca.dot(ub, ub) * mp.inv_beta(Jq, fdir) * ca.exp(log_b)
    at_knots = ca.Function("knot", [x, ub, v_m, par], [xdot, L]).map(knots)

    n, N = knots, knots - 1
    w = ca.MX.sym("w", 1 + 9 * n)
    pm = ca.MX.sym("par", N_PARAM)
    T = w[0]
    X = ca.reshape(w[1:1 + 6 * n], 6, n)
    Ub = ca.reshape(w[1 + 6 * n:], 3, n)
    h = T / N
    P = ca.horzcat(*[model.fk(X[:3, k]) for k in range(n)])
    dp = P[:, 1:] - P[:, :-1]
    dp = ca.horzcat(dp, dp[:, -1])      # the last knot (at rest, qdbar = 0) reuses the last direction
    V = dp / ca.repmat(ca.sqrt(ca.sum1(dp**2) + OPTIONS.direction_eps_m**2), 2, 1)
    F, Ls = at_knots(X, Ub, V, pm)
    defects = X[:, 1:] - X[:, :-1] - h / 2 * (F[:, 1:] + F[:, :-1])
    J = pm[5] * T + h * (ca.sum2(Ls) - 0.5 * (Ls[0] + Ls[n - 1]))
    nlp = {"x": w, "p": pm, "f": OBJECTIVE_SCALE * J, "g": ca.vec(defects)}
    return Trapezoid(task, knots, make_solver("ipopt", nlp, OPTIONS, {}), 6 * N)


def parameters(task: str, payload_kg: float) -> np.ndarray:
    """[target, payload, force direction (gravity), Table I weights]: the planner's parameters."""
    return np.concatenate([UPRIGHT_TARGET_M, [payload_kg, 0.0, -1.0], TABLE_I[task].as_vector()])


def solve(tr: Trapezoid, payload_kg: float, initial_s: float) -> dict[str, Any]:
    n = tr.knots
    xlo, xhi = state_box(ROBOT, OPTIONS)      # limits at the knots only
    Xlo, Xhi = np.tile(xlo, (n, 1)), np.tile(xhi, (n, 1))
    Xlo[0] = Xhi[0] = np.concatenate([START_Q, np.zeros(3)])
    Xlo[-1] = Xhi[-1] = np.concatenate([FINAL_Q, np.zeros(3)])
    lbw = np.concatenate([[OPTIONS.min_duration_s], Xlo.ravel(), -np.ones(3 * n)])
    ubw = np.concatenate([[OPTIONS.max_duration_s], Xhi.ravel(), np.ones(3 * n)])
    s = np.linspace(0.0, 1.0, n)[:, None]
    X0 = np.hstack([START_Q + s * (FINAL_Q - START_Q), np.zeros((n, 3))])   # the paper's guess
    w0 = np.concatenate([[initial_s], X0.ravel(), np.zeros(3 * n)])
    t0 = time.perf_counter()
    sol = tr.solver(x0=w0, p=parameters(tr.task, payload_kg), lbx=lbw, ubx=ubw, lbg=0.0, ubg=0.0)
    elapsed = time.perf_counter() - t0
    stats = tr.solver.stats()
    T, X, U = tr.unpack(np.asarray(sol["x"]).ravel())
    t = np.linspace(0.0, T, n)
    err_q, err_qd, speed = interval_error(t, X, U[:-1], U[1:], payload_kg)
    h = np.diff(t)[:, None]
    # exact for u linear on each interval: int u^2 = h (a^2 + ab + b^2) / 3
    rms_joint = np.sqrt((h * (U[:-1] ** 2 + U[:-1] * U[1:] + U[1:] ** 2) / 3).sum(axis=0) / T)
    return {"status": stats["return_status"], "ok": bool(stats["success"]), "T": T,
            "rms": float(np.sqrt(np.mean(rms_joint**2))), "peak": np.abs(U).max(axis=0),
            "cost": float(sol["f"]) / OBJECTIVE_SCALE, "err_q": err_q, "err_qd": err_qd, "speed": speed,
            "iter": int(stats["iter_count"]), "time": elapsed, "q_peak": X[:, :3].max(axis=0),
            "needed": needed_rms(hermite(t, X), payload_kg), "t": t, "X": X, "U": U}


Motion = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]   # t, q, qd, qdd


def hermite(t: np.ndarray, X: np.ndarray, period_s: float = 1e-3) -> Motion:
    """The motion the knots describe, every ``period_s``: the cubic through each interval's end
    positions and speeds (t, q, qd, qdd)."""
    ts = np.append(np.arange(0.0, t[-1], period_s), t[-1])
    k = np.clip(np.searchsorted(t, ts, side="right") - 1, 0, len(t) - 2)
    h = (t[k + 1] - t[k])[:, None]
    s = (ts - t[k])[:, None] / h
    q0, v0, q1, v1 = X[k, :3], X[k, 3:] * h, X[k + 1, :3], X[k + 1, 3:] * h
    q = (2 * s**3 - 3 * s**2 + 1) * q0 + (s**3 - 2 * s**2 + s) * v0 + (3 * s**2 - 2 * s**3) * q1 + (s**3 - s**2) * v1
    dq = (6 * s**2 - 6 * s) * q0 + (3 * s**2 - 4 * s + 1) * v0 + (6 * s - 6 * s**2) * q1 + (3 * s**2 - 2 * s) * v1
    ddq = (12 * s - 6) * q0 + (6 * s - 4) * v0 + (6 - 12 * s) * q1 + (6 * s - 2) * v1
    return ts, q, dq / h, ddq / h**2


def needed_rms(motion: Motion, payload_kg: float) -> float:
    """RMS (as the planner's metric) of the torque the true dynamics need for this motion (Nm)."""
    ts, q, qd, qdd = motion
    u = np.asarray(arm_model(ROBOT).rnea.map(len(ts))(q.T, qd.T, qdd.T, payload_kg)).T
    dt = np.diff(ts)[:, None]
    per_joint = (dt * (u[:-1] ** 2 + u[1:] ** 2) / 2).sum(axis=0) / (ts[-1] - ts[0])
    return float(np.sqrt(per_joint.mean()))


def interval_error(t: np.ndarray, X: np.ndarray, U_start: np.ndarray, U_end: np.ndarray,
                   payload_kg: float) -> tuple[float, float, float]:
    """RK4 (0.5 ms) of the true dynamics from every knot, u linear from U_start to U_end over
    each interval, against the next knot: (max |dq| rad, max |dqd| rad/s, max |qd| / cap on the
    rollouts)."""
    model = arm_model(ROBOT)
    N = len(t) - 1
    h = float(t[1] - t[0])
    steps = int(np.ceil(h / CHECK_DT_S))
    dt = h / steps
    x, ua, ub, s = ca.SX.sym("x", 6), ca.SX.sym("ua", 3), ca.SX.sym("ub", 3), ca.SX.sym("s")

    def f(xx: Any, ss: Any) -> Any:
        return ca.vertcat(xx[3:], model.forward_dynamics(xx[:3], xx[3:], ua + ss * (ub - ua), payload_kg))

    ds = 1.0 / steps
    k1 = f(x, s)
    k2 = f(x + dt / 2 * k1, s + ds / 2)
    k3 = f(x + dt / 2 * k2, s + ds / 2)
    k4 = f(x + dt * k3, s + ds)
    rk4 = ca.Function("rk4", [x, ua, ub, s], [x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)]).expand().map(N)
    xs, Ua, Ub = X[:-1].T, U_start.T, U_end.T
    speed = 0.0
    for i in range(steps):
        xs = np.asarray(rk4(xs, Ua, Ub, i * ds))
        speed = max(speed, float(np.max(np.abs(xs[3:]) / ROBOT.qd_max[:, None])))
    err = np.abs(xs - X[1:].T)
    if not np.all(np.isfinite(err)):
        return float("inf"), float("inf"), float("inf")
    return float(err[:3].max()), float(err[3:].max()), speed


def planner_row(planner: Planner, task: str, payload_kg: float) -> dict[str, Any]:
    """Our planner on the same problem (Legendre degree 5, 20 intervals, torque constant)."""
    plan = planner.plan(PlanRequest(task=task, payload_kg=payload_kg))
    last = next((p for p in reversed(plan.passes) if p["success"]), plan.passes[-1])
    dense = plan.dense()
    # the same check (u constant per interval), for the rollout speeds; the errors are the plan's
    _, _, speed = interval_error(plan.t, np.hstack([plan.q, plan.qd]), plan.u[:-1], plan.u[:-1], payload_kg)
    return {"status": plan.status, "ok": plan.ok, "T": plan.duration_s, "rms": plan.metrics["rms_torque_nm"],
            "peak": np.array(plan.metrics["peak_abs_torque_nm"]), "cost": last["objective"],
            "err_q": plan.interval_error_q_rad, "err_qd": plan.interval_error_qd_rad_s, "speed": speed,
            "iter": plan.iterations, "time": plan.solve_time_s, "q_peak": plan.q.max(axis=0),
            "needed": needed_rms((dense["t"], dense["q"], dense["qd"], dense["qdd"]), payload_kg)}


def row(name: str, task: str, r: dict[str, Any]) -> str:
    peak = ", ".join(f"{p:.1f}" for p in r["peak"])
    qp = ", ".join(f"{p:.2f}" for p in r["q_peak"])
    return (f"| {name} | {task} | {r['status']} | {r['T']:.3f} | {r['rms']:.2f} | {r['needed']:.2f} | [{peak}] | "
            f"{r['cost']:.0f} | "
            f"{r['err_q']:.3g}, {r['err_qd']:.3g} | {r['speed']:.2f} | [{qp}] | {r['iter']} | {r['time']:.2f} |")


def floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",")]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--knots", default="20,60", help="trapezoid knot counts (the paper: 20 points)")
    ap.add_argument("--payload", type=float, default=TASK_PAYLOAD_KG["strong"], help="kg")
    ap.add_argument("--sweep", action="store_true", help="also the neighbour sweep of the trapezoid")
    ap.add_argument("--sweep-knots", default="20,25,30")
    ap.add_argument("--payloads", default="5,6,7", help="kg (sweep)")
    ap.add_argument("--initial", default="2,3,4", help="initial-guess durations, s (sweep)")
    args = ap.parse_args()
    print("| transcription | task | status | duration s | RMS Nm | RMS needed Nm |"
          " peak abs u Nm | cost | interval error rad, rad/s "
          "| max qd/cap on rollouts | max q rad | iterations | solve s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    built: dict[tuple[str, int], Trapezoid] = {}
    for knots in [int(k) for k in floats(args.knots)]:
        for task in ("strong", "blend"):
            tr = built.setdefault((task, knots), build(task, knots))
            print(row(f"trapezoid, {knots} knots", task, solve(tr, args.payload, OPTIONS.initial_duration_s)),
                  flush=True)
    planner = Planner()
    for task in ("strong", "blend"):
        print(row(f"planner, Legendre {OPTIONS.degree}, 20 intervals", task, planner_row(planner, task, args.payload)),
              flush=True)
    if not args.sweep:
        return 0
    print("\n| knots | payload kg | initial s | strong s | strong RMS Nm | blend s | blend RMS Nm | blend shorter "
          "| blend more torque | interval error strong / blend rad |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    shorter = more = total = 0
    for knots in [int(k) for k in floats(args.sweep_knots)]:
        trs = {task: built.setdefault((task, knots), build(task, knots)) for task in ("strong", "blend")}
        for payload in floats(args.payloads):
            for t0 in floats(args.initial):
                s, b = (solve(trs[task], payload, t0) for task in ("strong", "blend"))
                if not (s["ok"] and b["ok"]):
                    print(f"| {knots} | {payload:g} | {t0:g} | {s['status']} | | {b['status']} | | | | |")
                    continue
                total += 1
                shorter += b["T"] < s["T"]
                more += b["rms"] > s["rms"]
                yes = {True: "yes", False: "no"}
                print(f"| {knots} | {payload:g} | {t0:g} | {s['T']:.3f} | {s['rms']:.2f} | {b['T']:.3f} | "
                      f"{b['rms']:.2f} | {yes[b['T'] < s['T']]} | {yes[b['rms'] > s['rms']]} "
                      f"| {s['err_q']:.2f} / {b['err_q']:.2f} |", flush=True)
    print(f"\ntrapezoid: blend shorter than strong in {shorter} of {total} ok pairs; more RMS torque in {more}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
