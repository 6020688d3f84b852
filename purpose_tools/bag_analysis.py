"""Metrics of one executed plan: the planned trajectory against what the robot did (ROS-free).

Inputs are plain arrays (see :class:`Recording`); ``analyze_bag.py`` fills them from a bag. All
times are seconds on one clock, with the plan's ``time_from_start = 0`` at ``t_start_s`` (the
tracker's execution start).

Metrics (the paper's Figs. 5-7 and Table II figures):

* planned duration (the plan's tF) and measured settling time (the arm stays within
  ``SETTLE_TOL_RAD`` of the plan's final pose on every joint from then on; NaN if it never does),
  and, if the tracker's status says so, how long it reported "executing";
* peak and RMS torque per joint over the plan window ``[0, tF]`` for the feedforward (plan),
  the command (``/sea/torque_command``) and the measurement (``/joint_states`` effort);
* RMS and max joint tracking error (measured minus planned, over ``[0, tF]``);
* final EE error (distance between the measured and planned EE positions at tF, and at the last
  sample given, which ``analyze_bag.py`` cuts at tF + 1.5 s), and EE speed (max measured,
  planned, and both at tF with direction).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from purpose_robot.model import ArmModel

SETTLE_TOL_RAD = 0.02  # per joint, for the measured settling time
EE_AT_REST_M_S = 1e-3  # below this EE speed no direction is reported
EE_SPEED_SLACK_S = 0.05  # max EE speed is searched over [0, tF + slack] (a throw peaks at tF)


class AnalysisError(ValueError):
    """The recording does not hold what the analysis needs (no plan, no measured states, ...)."""


@dataclass
class Recording:
    """One executed plan.

    Attributes:
        plan_t_s: (n,) time from start of the plan's points, s.
        plan_q, plan_qd, plan_tau_ff: (n, 3) planned angles (rad), speeds (rad/s) and
            feedforward torque (Nm).
        t_start_s: execution start on the recording's time axis, s (``analyze_bag.py`` puts the
            origin at the execution start, so 0 there).
        start_source: how ``t_start_s`` was found (e.g. "tracker_status").
        meas_t_s: (m,) measured sample times, s (recording clock).
        meas_q, meas_qd, meas_tau: (m, 3) measured angles, speeds, spring torque.
        cmd_t_s: (k,) command times, s; cmd_tau: (k, 3) commanded torque, Nm (may be empty).
        executing_s: how long the tracker reported "executing", s (NaN if unknown).
        task: task name if the recording says ("" otherwise).
        t_origin_ns: the time axis' origin on the recording clock, ns since the epoch (or sim time).
    """

    plan_t_s: np.ndarray
    plan_q: np.ndarray
    plan_qd: np.ndarray
    plan_tau_ff: np.ndarray
    t_start_s: float
    start_source: str
    meas_t_s: np.ndarray
    meas_q: np.ndarray
    meas_qd: np.ndarray
    meas_tau: np.ndarray
    cmd_t_s: np.ndarray
    cmd_tau: np.ndarray
    executing_s: float = float("nan")
    task: str = ""
    t_origin_ns: int = 0

    @property
    def duration_s(self) -> float:
        return float(self.plan_t_s[-1] - self.plan_t_s[0])

    def check(self) -> None:
        """Raises:
        AnalysisError: shapes disagree or a series is empty.
        """
        n, m = len(self.plan_t_s), len(self.meas_t_s)
        nj = self.plan_q.shape[1] if self.plan_q.ndim == 2 else 3   # the robot's joints
        if n < 2:
            raise AnalysisError("the plan has fewer than 2 points")
        if m < 2:
            raise AnalysisError("fewer than 2 measured joint states")
        for name, a, rows in (
            ("plan_q", self.plan_q, n),
            ("plan_qd", self.plan_qd, n),
            ("plan_tau_ff", self.plan_tau_ff, n),
            ("meas_q", self.meas_q, m),
            ("meas_qd", self.meas_qd, m),
            ("meas_tau", self.meas_tau, m),
            ("cmd_tau", self.cmd_tau, len(self.cmd_t_s)),
        ):
            if a.shape != (rows, nj):
                raise AnalysisError(f"{name} has shape {a.shape}, expected ({rows}, {nj})")


def interp_rows(t_s: np.ndarray, t_src_s: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Linear interpolation of each column of ``values`` (t_src rows) at ``t_s``, (len(t_s), cols)."""
    return np.column_stack([np.interp(t_s, t_src_s, values[:, j]) for j in range(values.shape[1])])


def _window(t_s: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return (t_s >= lo - 1e-9) & (t_s <= hi + 1e-9)


def _torque_stats(tau: np.ndarray) -> dict[str, Any]:
    if len(tau) == 0:
        return {"peak_abs_nm": None, "rms_nm": None, "rms_all_nm": None}
    return {
        "peak_abs_nm": np.max(np.abs(tau), axis=0).tolist(),
        "rms_nm": np.sqrt(np.mean(tau**2, axis=0)).tolist(),
        "rms_all_nm": float(np.sqrt(np.mean(tau**2))),
    }


def ee_positions(model: ArmModel, q: np.ndarray) -> np.ndarray:
    """(n, 2) EE positions (m) for (n, 3) angles, by the model's forward kinematics."""
    if len(q) == 0:
        return np.zeros((0, 2))
    return np.asarray(model.fk.map(len(q))(q.T)).T


def ee_velocities(model: ArmModel, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """(n, 2) EE velocities (m/s) for (n, 3) angles and speeds: J(q) qd."""
    if len(q) == 0:
        return np.zeros((0, 2))
    return np.asarray(model.ee_velocity.map(len(q))(q.T, qd.T)).T


def settling_time_s(t_rel_s: np.ndarray, q: np.ndarray, q_final: np.ndarray, tol_rad: float) -> float:
    """First time (relative to start, >= 0) after which every joint stays within ``tol_rad``."""
    after = t_rel_s >= 0
    t, qq = t_rel_s[after], q[after]
    if len(t) == 0:
        return float("nan")
    outside = np.any(np.abs(qq - q_final) > tol_rad, axis=1)
    if outside[-1]:
        return float("nan")
    idx = np.flatnonzero(outside)
    return float(t[0] if len(idx) == 0 else t[idx[-1] + 1])


def _direction_deg(v: np.ndarray) -> float | None:
    """Direction of a planar velocity, degrees from +x (None when the EE is at rest)."""
    return float(np.degrees(np.arctan2(v[1], v[0]))) if np.linalg.norm(v) > EE_AT_REST_M_S else None


def compute_metrics(
    rec: Recording, model: ArmModel, settle_tol_rad: float = SETTLE_TOL_RAD
) -> dict[str, Any]:
    """The metrics listed in the module docstring, JSON-ready (None where not defined).

    Raises:
        AnalysisError: see :meth:`Recording.check`, or no measurement inside the plan window.
    """
    rec.check()
    T = rec.duration_s
    t0_plan = float(rec.plan_t_s[0])
    meas_rel = rec.meas_t_s - rec.t_start_s
    cmd_rel = rec.cmd_t_s - rec.t_start_s
    in_plan = _window(meas_rel, 0.0, T)
    if np.count_nonzero(in_plan) < 2:
        raise AnalysisError(f"fewer than 2 measured joint states inside the plan window [0, {T:.3f}] s")

    def plan_at(t_rel_s: np.ndarray, values: np.ndarray) -> np.ndarray:
        return interp_rows(t_rel_s + t0_plan, rec.plan_t_s, values)

    t_m = meas_rel[in_plan]
    err_q = rec.meas_q[in_plan] - plan_at(t_m, rec.plan_q)
    err_qd = rec.meas_qd[in_plan] - plan_at(t_m, rec.plan_qd)

    q_meas_T = interp_rows(np.array([T]), meas_rel, rec.meas_q)[0]
    qd_meas_T = interp_rows(np.array([T]), meas_rel, rec.meas_qd)[0]
    ee_plan_T = ee_positions(model, rec.plan_q[-1:])[0]
    ee_meas_T = ee_positions(model, q_meas_T[None, :])[0]
    ee_meas_last = ee_positions(model, rec.meas_q[-1:])[0]

    v_plan = ee_velocities(model, rec.plan_q, rec.plan_qd)
    speed_win = _window(meas_rel, 0.0, T + EE_SPEED_SLACK_S)
    v_meas = ee_velocities(model, rec.meas_q[speed_win], rec.meas_qd[speed_win])
    v_meas_T = ee_velocities(model, q_meas_T[None, :], qd_meas_T[None, :])[0]
    i_peak = int(np.argmax(np.linalg.norm(v_meas, axis=1))) if len(v_meas) else -1

    cmd_in = _window(cmd_rel, 0.0, T)
    return {
        "task": rec.task or None,
        "start_source": rec.start_source,
        "planned_duration_s": T,
        "settling_time_s": _none_if_nan(
            settling_time_s(meas_rel, rec.meas_q, rec.plan_q[-1], settle_tol_rad)
        ),
        "settle_tol_rad": settle_tol_rad,
        "executing_s": _none_if_nan(rec.executing_s),
        "recorded_after_start_s": float(meas_rel[-1]),
        "n_measured_in_plan": int(np.count_nonzero(in_plan)),
        "torque_feedforward": _torque_stats(rec.plan_tau_ff),
        "torque_command": _torque_stats(rec.cmd_tau[cmd_in]),
        "torque_measured": _torque_stats(rec.meas_tau[in_plan]),
        "tracking_rms_rad": np.sqrt(np.mean(err_q**2, axis=0)).tolist(),
        "tracking_max_abs_rad": np.max(np.abs(err_q), axis=0).tolist(),
        "speed_tracking_rms_rad_s": np.sqrt(np.mean(err_qd**2, axis=0)).tolist(),
        "ee_error_at_plan_end_m": float(np.linalg.norm(ee_meas_T - ee_plan_T)),
        "ee_error_final_m": float(np.linalg.norm(ee_meas_last - ee_plan_T)),
        "ee_planned_final_m": ee_plan_T.tolist(),
        "ee_measured_final_m": ee_meas_last.tolist(),
        "ee_speed_max_measured_m_s": float(np.linalg.norm(v_meas[i_peak])) if i_peak >= 0 else None,
        "ee_speed_max_measured_direction_deg": _direction_deg(v_meas[i_peak]) if i_peak >= 0 else None,
        "ee_speed_max_planned_m_s": float(np.max(np.linalg.norm(v_plan, axis=1))),
        "ee_speed_planned_at_end_m_s": float(np.linalg.norm(v_plan[-1])),
        "ee_speed_planned_at_end_direction_deg": _direction_deg(v_plan[-1]),
        "ee_speed_measured_at_end_m_s": float(np.linalg.norm(v_meas_T)),
        "ee_speed_measured_at_end_direction_deg": _direction_deg(v_meas_T),
    }


def _none_if_nan(x: float) -> float | None:
    return None if not np.isfinite(x) else float(x)


def format_metrics(m: dict[str, Any]) -> str:
    """A readable table of :func:`compute_metrics`' result."""

    def vec(v: list[float] | None, fmt: str = "{:7.3f}") -> str:
        return "   n/a" if v is None else " ".join(fmt.format(x) for x in v)

    def num(x: float | None, fmt: str = "{:.3f}") -> str:
        return "n/a" if x is None else fmt.format(x)

    lines = [
        f"task: {m['task'] or 'unknown'}    execution start from: {m['start_source']}",
        f"duration: planned {m['planned_duration_s']:.3f} s, measured settling "
        f"{num(m['settling_time_s'])} s (all joints within {m['settle_tol_rad']} rad of the final pose), "
        f"tracker executing {num(m['executing_s'])} s",
        "torque [Nm]               " + "".join(f"  joint{j + 1}" for j in range(len(m["tracking_rms_rad"])))
        + "   RMS all",
    ]
    for key, label in (
        ("torque_feedforward", "feedforward (plan)"),
        ("torque_command", "commanded"),
        ("torque_measured", "measured (spring)"),
    ):
        s = m[key]
        lines.append(f"  {label:<19} peak {vec(s['peak_abs_nm'])}")
        lines.append(f"  {'':<19} RMS  {vec(s['rms_nm'])}  {num(s['rms_all_nm'], '{:7.3f}')}")
    lines += [
        f"tracking error [rad]      RMS {vec(m['tracking_rms_rad'], '{:8.5f}')}",
        f"                          max {vec(m['tracking_max_abs_rad'], '{:8.5f}')}",
        f"speed tracking [rad/s]    RMS {vec(m['speed_tracking_rms_rad_s'], '{:8.5f}')}",
        f"EE error: {1000 * m['ee_error_at_plan_end_m']:.2f} mm at plan end, "
        f"{1000 * m['ee_error_final_m']:.2f} mm at the last analysed sample "
        f"({m['recorded_after_start_s']:.2f} s after the start)",
        f"EE speed [m/s]: max measured {num(m['ee_speed_max_measured_m_s'])} "
        f"at {num(m['ee_speed_max_measured_direction_deg'], '{:.1f}')} deg, max planned "
        f"{m['ee_speed_max_planned_m_s']:.3f}; at plan end planned {m['ee_speed_planned_at_end_m_s']:.3f} "
        f"at {num(m['ee_speed_planned_at_end_direction_deg'], '{:.1f}')} deg, measured "
        f"{m['ee_speed_measured_at_end_m_s']:.3f} "
        f"at {num(m['ee_speed_measured_at_end_direction_deg'], '{:.1f}')} deg",
    ]
    return "\n".join(lines)
