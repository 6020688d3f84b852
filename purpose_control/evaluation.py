"""In-process closed loop of the tracker and a plant (no ROS): the figures of the docs and tests.

A *plant* has ``step(tau_nm)`` (advance one control period under a (3,) torque) and ``measure()``
returning an object with ``t_s``, ``q_rad`` (3,) and ``qd_rad_s`` (3,): the SEA simulator
(``sea_driver_sim.sim.SeaArmSim``) or :class:`RigidArmPlant`. The loop is the lockstep of the
real graph: measure, tick, step.

Three controllers run on the same reference for comparison:

* ``tvlqr``: eq. (9) with the TV-LQR schedule;
* ``ff``: feedforward only (K = 0);
* ``pd``: PD only, no feedforward: ``tau = Kp (q_ref - q) + Kd (qd_ref - qd)`` with the diagonal
  of the hold gain's position and velocity blocks (the same stiffness scale as the TV-LQR).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache
from typing import Any, Protocol

import casadi as ca
import numpy as np

from purpose_control.reference import Reference, UrdfArm, arm_dynamics
from purpose_control.tracker import Command, PreparedTrajectory, Tracker, TrackerOptions, prepare
from purpose_control.tvlqr import GainSchedule
from purpose_robot.description import REFERENCE_ROBOT, Robot


class Plant(Protocol):
    def step(self, tau_nm: np.ndarray) -> Any: ...

    def measure(self) -> Any: ...


@dataclass
class RigidMeasurement:
    t_s: float
    q_rad: np.ndarray
    qd_rad_s: np.ndarray


class RigidArmPlant:
    """The rigid model itself (one compiled RK4 step per sub-step) with its own payload, as a plant."""

    def __init__(self, payload_kg: float, q0_rad: np.ndarray, dt_s: float = 1e-3, substeps: int = 1,
                 robot: Robot | UrdfArm = REFERENCE_ROBOT):
        self.payload_kg = payload_kg
        self.q = np.asarray(q0_rad, float).copy()
        self.qd = np.zeros_like(self.q)
        self.t_s = 0.0
        self.dt_s = dt_s
        self.substeps = substeps
        self._step = _rk4_function(robot)

    def step(self, tau_nm: np.ndarray) -> None:
        h = self.dt_s / self.substeps
        x = np.r_[self.q, self.qd]
        for _ in range(self.substeps):
            x = np.asarray(self._step(x, tau_nm, self.payload_kg, h)).ravel()
        nj = self.q.shape[0]
        self.q, self.qd = x[:nj], x[nj:]
        self.t_s += self.dt_s

    def measure(self) -> RigidMeasurement:
        return RigidMeasurement(self.t_s, self.q.copy(), self.qd.copy())


@lru_cache(maxsize=2)
def _rk4_function(robot: Robot | UrdfArm) -> ca.Function:
    """(x (2n,), u (n,), payload_kg, h) -> x after one RK4 step of the rigid dynamics (compiled)."""
    fd = arm_dynamics(robot).forward_dynamics
    nj = robot.n_joints
    x = ca.SX.sym("x", 2 * nj)
    u = ca.SX.sym("u", nj)
    m_p = ca.SX.sym("m")
    h = ca.SX.sym("h")

    def f(z: ca.SX) -> ca.SX:
        return ca.vertcat(z[nj:], fd(z[:nj], z[nj:], u, m_p))

    k1 = f(x)
    k2 = f(x + 0.5 * h * k1)
    k3 = f(x + 0.5 * h * k2)
    k4 = f(x + h * k3)
    return ca.Function("rk4", [x, u, m_p, h], [x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)])


@dataclass(frozen=True)
class RunResult:
    """One closed-loop run.

    Attributes:
        t_s: (n,) tick times; q, qd: (n, 3) measured; q_ref, qd_ref: (n, 3) reference (hold after
        the end); tau_nm: (n, 3) commands; saturated_ticks: ticks with any joint clipped.
        rms_q_err_rad, max_q_err_rad: over the whole run, (3,) per joint.
        final_q_err_rad: (3,) at the last tick; final_ee_err_m: EE distance to the reference's final EE.
        rms_ee_err_m, max_ee_err_m: EE distance to the reference's EE, over the run.
    """

    name: str
    t_s: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    q_ref: np.ndarray
    qd_ref: np.ndarray
    tau_nm: np.ndarray
    saturated_ticks: int
    rms_q_err_rad: np.ndarray
    max_q_err_rad: np.ndarray
    final_q_err_rad: np.ndarray
    final_ee_err_m: float
    rms_ee_err_m: float
    max_ee_err_m: float

    HEADER = ("| controller | RMS joint error j1 / j2 / j3 [deg] | max joint error [deg] | "
              "RMS EE error [mm] | max EE error [mm] | final EE error [mm] | saturated ticks |\n"
              "|---|---|---|---|---|---|---|")

    def row(self) -> str:
        rms = " / ".join(f"{v:.2f}" for v in np.degrees(self.rms_q_err_rad))
        return (f"| {self.name} | {rms} | {np.degrees(self.max_q_err_rad.max()):.2f} | "
                f"{1000 * self.rms_ee_err_m:.1f} | {1000 * self.max_ee_err_m:.1f} | "
                f"{1000 * self.final_ee_err_m:.2f} | {self.saturated_ticks} |")


def pd_schedule(prepared: PreparedTrajectory) -> GainSchedule:
    """PD-only gains: the diagonals of the hold gain's position and velocity blocks, constant."""
    g = prepared.gains
    K = g.feedback[-1]
    nj = K.shape[0]
    pd = np.zeros((nj, 2 * nj))
    pd[:, :nj] = np.diag(np.diag(K[:, :nj]))
    pd[:, nj:] = np.diag(np.diag(K[:, nj:]))
    return GainSchedule.constant(pd, g.n_steps, g.x_hold, np.zeros(nj), g.dt_s, g.payload_kg)


def variants(ref: Reference, options: TrackerOptions) -> dict[str, PreparedTrajectory]:
    """The TV-LQR, feedforward-only and PD-only versions of ``ref``."""
    tv = prepare(ref, options, traj_id=1)
    g = tv.gains
    nj = ref.n_joints
    zero = GainSchedule.constant(np.zeros((nj, 2 * nj)), g.n_steps, g.x_hold, g.u_hold, g.dt_s, g.payload_kg)
    ff = prepare(ref, options, traj_id=2, gains=zero)
    no_ff = replace(ref, u_ff=np.zeros_like(ref.u_ff))
    pd = prepare(no_ff, options, traj_id=3, gains=pd_schedule(tv))
    return {"tvlqr": tv, "ff": ff, "pd": pd}


def run(plant: Plant, prepared: PreparedTrajectory, options: TrackerOptions, hold_s: float = 0.5,
        name: str = "tvlqr", delay_ticks: int | None = None) -> RunResult:
    """Execute ``prepared`` from the plant's current state, then hold for ``hold_s``.

    ``delay_ticks`` > 0 applies each command that many periods late, as the graph's loop does
    (``None``: the tracker's designed ``options.command_delay_ticks``; a larger value emulates a
    late command).
    """
    if delay_ticks is None:
        delay_ticks = options.command_delay_ticks
    nj = prepared.reference.n_joints
    pipeline = [np.zeros(nj)] * delay_ticks
    tracker = Tracker(options)
    m = plant.measure()
    tracker.tick(m.t_s, m.q_rad, m.qd_rad_s)  # a first state (idle: no command yet)
    tracker.activate(prepared, m.t_s)
    n = int(round((prepared.duration_s + hold_s) / options.lqr.dt_s))
    ts = np.empty(n)
    q = np.empty((n, nj))
    qd = np.empty((n, nj))
    qr = np.empty((n, nj))
    qdr = np.empty((n, nj))
    tau = np.empty((n, nj))
    for i in range(n):
        cmd: Command = tracker.tick(m.t_s, m.q_rad, m.qd_rad_s)
        assert cmd.tau_nm is not None, tracker.reason
        ts[i] = m.t_s
        q[i] = m.q_rad
        qd[i] = m.qd_rad_s
        qr[i] = tracker.last_x_ref[:nj]
        qdr[i] = tracker.last_x_ref[nj:]
        tau[i] = cmd.tau_nm
        pipeline.append(cmd.tau_nm.copy())
        plant.step(pipeline.pop(0))
        m = plant.measure()
    err = q - qr
    model = arm_dynamics(options.robot)
    fk = model.fk.map(n)
    ee_err = np.linalg.norm(np.asarray(fk(q.T)) - np.asarray(fk(qr.T)), axis=0)
    ee_final_ref = np.asarray(model.fk(prepared.reference.q[-1])).ravel()
    ee_final = np.asarray(model.fk(m.q_rad)).ravel()
    return RunResult(name=name, t_s=ts, q=q, qd=qd, q_ref=qr, qd_ref=qdr, tau_nm=tau,
                     saturated_ticks=tracker.counters.saturated_ticks,
                     rms_q_err_rad=np.sqrt(np.mean(err**2, axis=0)), max_q_err_rad=np.abs(err).max(axis=0),
                     final_q_err_rad=m.q_rad - prepared.reference.q[-1],
                     final_ee_err_m=float(np.linalg.norm(ee_final - ee_final_ref)),
                     rms_ee_err_m=float(np.sqrt(np.mean(ee_err**2))), max_ee_err_m=float(ee_err.max()))


def quintic_reference(q_final_rad: np.ndarray, duration_s: float, payload_kg: float,
                      q_start_rad: np.ndarray | None = None, dt_s: float = 1e-3,
                      robot: Robot | UrdfArm = REFERENCE_ROBOT) -> Reference:
    """A smooth rest-to-rest quintic joint path with its inverse-dynamics feedforward (tests, bench).

    Args:
        q_final_rad: (3,) end pose; q_start_rad: (3,) start pose (default hanging, zeros).
        duration_s: length, s; payload_kg: payload of the feedforward; dt_s: point spacing, s.
    """
    q0 = np.zeros(robot.n_joints) if q_start_rad is None else np.asarray(q_start_rad, float)
    dq = np.asarray(q_final_rad, float) - q0
    n = int(round(duration_s / dt_s)) + 1
    t = np.linspace(0.0, duration_s, n)
    s = t / duration_s
    h = 10 * s**3 - 15 * s**4 + 6 * s**5
    hd = (30 * s**2 - 60 * s**3 + 30 * s**4) / duration_s
    hdd = (60 * s - 180 * s**2 + 120 * s**3) / duration_s**2
    q = q0 + np.outer(h, dq)
    qd = np.outer(hd, dq)
    qdd = np.outer(hdd, dq)
    inv = arm_dynamics(robot).inverse_dynamics.map(n)
    u = np.asarray(inv(q.T, qd.T, qdd.T, payload_kg)).T
    return Reference(t_s=t, q=q, qd=qd, qdd=qdd, u_ff=u, payload_kg=payload_kg, source="quintic")
