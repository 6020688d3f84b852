"""The planner's result: knots, the transcription's interpolant, diagnostics and metrics.

Shapes: ``t: (n_knot,)`` s, ``q, qd: (n_knot, n)`` rad, rad/s, ``u: (n_knot, n)`` Nm (n joints, 3 for
the reference arm) where
``n_knot = grid + 1`` (the fast task's braking adds its intervals). The torque is, by
``torque_interpolation``, "linear": continuous, ``u[k]`` at knot k and linear between knots (a
first-order hold), or "constant": ``u[k]`` acts on ``[t[k], t[k+1])`` and the last row repeats
the last interval's torque so every knot has one. Inside an interval the state is the
collocation polynomial of that interval, which is what :meth:`Plan.sample` evaluates. Knots may
be unevenly spaced (the fast task's throw and braking have their own interval lengths).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

DENSE_PERIOD_S = 1e-3  # the tracker runs at 1 kHz: the dense plan is its reference, sample by sample


@dataclass
class Plan:
    """A solved (or failed) planning problem.

    Attributes:
        status: "ok", or an error status ("solver_failed", "limit_violation", ...).
        message: readable reason (the solver's own for a failed solve).
        task: "strong", "fast", "blend" or "custom".
        payload_kg: payload the plan was made for.
        t, q, qd, u: knots, see module docstring.
        colloc_tau: (degree + 1,) collocation points in [0, 1] (0 first), the interpolant's basis.
        colloc_q, colloc_qd: (grid, degree + 1, n) state at the collocation points of each interval.
        solve_time_s: wall time of all solver passes (not the one-off solver build).
        iterations: total solver iterations.
        passes: one dict per solver pass (solver, status, iterations, time, objective).
        warm_started: the plan is the warm re-solve's, started from a previous plan
            (``Planner.plan(..., warm_start=)``); False if it was declined or failed and a cold
            pass solved it.
        max_constraint_violation: largest violation of the NLP constraints at the solution.
        limit_violation: largest violation of joint, speed and torque limits on the 1 ms dense plan.
        interval_error_q_rad, interval_error_qd_rad_s: largest gap, over all intervals, between
            the next knot and an RK4 (0.5 ms) integration of the true dynamics from this knot
            under the planned torque.
        metrics: the paper's figures (see :func:`compute_metrics`).
        torque_interpolation: "linear" or "constant", see the module docstring.
        release_index: the fast task's release knot (t[release_index] is the release), or None.
        route: the planner route that made it ("paper" or "near_optimal", ``PlannerOptions.route``;
            a near-optimal request whose refinement failed is the paper's plan: "paper").
    """

    status: str
    message: str
    task: str
    payload_kg: float
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    u: np.ndarray
    colloc_tau: np.ndarray
    colloc_q: np.ndarray
    colloc_qd: np.ndarray
    solve_time_s: float = 0.0
    iterations: int = 0
    passes: list[dict[str, Any]] = field(default_factory=list)
    warm_started: bool = False
    max_constraint_violation: float = float("nan")
    limit_violation: float = float("nan")
    interval_error_q_rad: float = float("nan")
    interval_error_qd_rad_s: float = float("nan")
    metrics: dict[str, Any] = field(default_factory=dict)
    request: dict[str, Any] = field(default_factory=dict)
    torque_interpolation: str = "constant"
    release_index: int | None = None
    route: str = "paper"
    _dense_cache: dict[float, dict[str, np.ndarray]] = field(default_factory=dict, repr=False, compare=False)

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def transcription(self) -> dict[str, Any]:
        """The route, intervals (fast: throw and braking) and collocation degree of the plan."""
        return {"route": self.route, "intervals": len(self.t) - 1, "degree": len(self.colloc_tau) - 1}

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])

    def _basis(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lagrange basis values and d/ds at points s (m,) in [0, 1]: two (m, d+1) arrays."""
        tau = self.colloc_tau
        n = len(tau)
        s = np.asarray(s, dtype=float)[:, None]
        diff = s - tau[None, :]                                   # (m, n)
        w = np.ones((s.shape[0], n))
        dw = np.zeros((s.shape[0], n))
        for j in range(n):
            others = [m for m in range(n) if m != j]
            den = np.prod([tau[j] - tau[m] for m in others])
            w[:, j] = np.prod(diff[:, others], axis=1) / den
            for r in others:
                rest = [m for m in others if m != r]
                dw[:, j] += np.prod(diff[:, rest], axis=1) / den
        return w, dw

    def sample_many(self, t_s: np.ndarray) -> dict[str, np.ndarray]:
        """(q, qd, qdd, u) at the times ``t_s`` (m,), vectorised; times are clamped to the plan."""
        t_s = np.clip(np.asarray(t_s, dtype=float), self.t[0], self.t[-1])
        k = np.clip(np.searchsorted(self.t, t_s, side="right") - 1, 0, len(self.t) - 2)
        h = self.t[k + 1] - self.t[k]
        s = (t_s - self.t[k]) / h
        w, dw = self._basis(s)
        if self.torque_interpolation == "linear":
            u = self.u[k] + s[:, None] * (self.u[k + 1] - self.u[k])
        else:
            u = self.u[k].copy()
        return {
            "q": np.einsum("mj,mji->mi", w, self.colloc_q[k]),
            "qd": np.einsum("mj,mji->mi", w, self.colloc_qd[k]),
            "qdd": np.einsum("mj,mji->mi", dw, self.colloc_qd[k]) / h[:, None],
            "u": u,
        }

    def torque_rate_many(self, t_s: np.ndarray) -> np.ndarray:
        """du/dt (m, n) at the times ``t_s`` (Nm/s; at a knot the rate of the interval it starts;
        0 for piecewise-constant torque, whose steps have no rate)."""
        t_s = np.clip(np.asarray(t_s, dtype=float), self.t[0], self.t[-1])
        k = np.clip(np.searchsorted(self.t, t_s, side="right") - 1, 0, len(self.t) - 2)
        if self.torque_interpolation != "linear":
            return np.zeros((len(t_s), self.u.shape[1]))
        return (self.u[k + 1] - self.u[k]) / (self.t[k + 1] - self.t[k])[:, None]

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(q, qd, qdd, u) at time ``t_s`` from the collocation interpolant (clamped to the plan)."""
        one = self.sample_many(np.array([t_s]))
        return one["q"][0], one["qd"][0], one["qdd"][0], one["u"][0]

    def dense(self, period_s: float = DENSE_PERIOD_S) -> dict[str, np.ndarray]:
        """The plan sampled every ``period_s`` (t, q, qd, qdd, u), end point included (cached)."""
        key = round(period_s, 12)
        if key in self._dense_cache:
            return self._dense_cache[key]
        n = int(np.floor(self.duration_s / period_s + 1e-9)) + 1
        times = self.t[0] + period_s * np.arange(n)
        if times[-1] < self.t[-1] - 1e-12:
            times = np.append(times, self.t[-1])
        out = self.sample_many(times)
        out["t"] = times - self.t[0]
        self._dense_cache[key] = out
        return out

    def to_json(self, dense_period_s: float = DENSE_PERIOD_S) -> dict[str, Any]:
        """JSON-ready dict, schema ``msgs_json/plan.schema.json``."""
        d = self.dense(dense_period_s) if len(self.t) > 1 else None
        out: dict[str, Any] = {
            "status": self.status,
            "message": self.message,
            "task": self.task,
            "payload_kg": self.payload_kg,
            "t": _fin(self.t),
            "q": _fin(self.q),
            "qd": _fin(self.qd),
            "u": _fin(self.u),
            "torque_interpolation": self.torque_interpolation,
            "release_index": self.release_index,
            "solve_time_s": self.solve_time_s,
            "iterations": self.iterations,
            "transcription": self.transcription,
            "passes": self.passes,
            "diagnostics": {
                "max_constraint_violation": _num(self.max_constraint_violation),
                "limit_violation": _num(self.limit_violation),
                "interval_error_q_rad": _num(self.interval_error_q_rad),
                "interval_error_qd_rad_s": _num(self.interval_error_qd_rad_s),
            },
            "metrics": self.metrics,
            "request": self.request,
        }
        if d is not None:
            out["dense"] = {k: _fin(v) for k, v in d.items() if k != "qdd"}
            out["dense"]["qdd"] = _fin(d["qdd"])
        return out


def _num(x: float) -> float | None:
    return None if not np.isfinite(x) else float(x)


def _fin(a: np.ndarray) -> Any:
    return np.asarray(a, dtype=float).round(12).tolist()


U_SAMPLES_PER_INTERVAL = 16  # resampled: the torque of a new knot from the old plan's mean over intervals


def resampled(plan: Plan, grid: int) -> Plan:
    """``plan`` on ``grid`` equal intervals, as a warm start (one phase): states from its
    interpolant at the new knots and collocation points; the torque of knot k (and of interval
    k) its mean over the new interval k, the last knot repeating the last interval's (as
    ``bench_grid_convergence.resampled``, measured as the fine grid's start)."""
    T, t0, tau = plan.duration_s, plan.t[0], plan.colloc_tau
    knots = plan.sample_many(t0 + T * np.arange(grid + 1) / grid)
    colloc = plan.sample_many((t0 + T * (np.arange(grid)[:, None] + tau[None, :]) / grid).ravel())
    sub = (np.arange(U_SAMPLES_PER_INTERVAL)[None, :] + 0.5) / U_SAMPLES_PER_INTERVAL
    u = plan.sample_many((t0 + T * (np.arange(grid)[:, None] + sub) / grid).ravel())["u"]
    n = plan.u.shape[1]
    u = u.reshape(grid, U_SAMPLES_PER_INTERVAL, n).mean(axis=1)
    u = np.vstack([u, u[-1:]])
    return Plan(status="ok", message="resampled", task=plan.task, payload_kg=plan.payload_kg,
                t=t0 + T * np.arange(grid + 1) / grid, q=knots["q"], qd=knots["qd"], u=u,
                colloc_tau=tau, colloc_q=colloc["q"].reshape(grid, len(tau), n),
                colloc_qd=colloc["qd"].reshape(grid, len(tau), n), torque_interpolation=plan.torque_interpolation)


def subdivided(plan: Plan, factors: tuple[int, int], tau: np.ndarray | None = None) -> Plan:
    """``plan`` with each interval of its motion (fast: the throw) split into ``factors[0]`` and
    each braking interval into ``factors[1]`` equal ones, as a warm start for a finer grid: states
    on its interpolant, the linear torque exact at the new knots; ``tau``: the finer grid's
    collocation points (None: the plan's own degree)."""
    t, rel = plan.t, plan.release_index
    ts, new_rel = [t[0]], None
    for k in range(len(t) - 1):
        r = factors[0 if rel is None or k < rel else 1]
        ts += list(t[k] + (t[k + 1] - t[k]) * np.arange(1, r + 1) / r)
        if rel is not None and k + 1 == rel:
            new_rel = len(ts) - 1
    t_new = np.array(ts)
    tau = plan.colloc_tau if tau is None else np.asarray(tau, dtype=float)
    M, n = len(t_new) - 1, plan.q.shape[1]
    knots = plan.sample_many(t_new)
    tc = t_new[:-1, None] + np.diff(t_new)[:, None] * tau[None, :]
    tc[:, 0] += 1e-12            # a new interval's first point: in it, not in the one before
    col = plan.sample_many(tc.ravel())
    out = Plan(status="ok", message="subdivided", task=plan.task, payload_kg=plan.payload_kg, t=t_new,
               q=knots["q"], qd=knots["qd"], u=knots["u"], colloc_tau=tau,
               colloc_q=col["q"].reshape(M, len(tau), n), colloc_qd=col["qd"].reshape(M, len(tau), n),
               torque_interpolation=plan.torque_interpolation, release_index=new_rel, request=plan.request)
    out.metrics = plan.metrics
    return out
