"""The tracker state machine and the eq. (9) control law (pure, time injected).

States::

    idle ──accept──▶ executing ──end of reference──▶ holding
      ▲                 │  ▲ accept (replace from now)  │ accept
      │                 │  └────────────────────────────┘
      └─── (never) ─────┴── stale / non-finite state ──▶ fault ──accept──▶ executing

Per tick (one per measured state, ``tick(t_s, q, qd)``):

* **executing**: ``tau = u_ff(tau_t) + K(tau_t) (x - x_ref(tau_t))`` with ``tau_t = t_s - start``,
  the reference interpolated linearly on its 1 ms grid and ``K`` the eq. (9) gain of step
  ``floor(tau_t / dt)`` (``K := -K_lqr``: the LQR's ``du = -K_lqr dx``). At the end the tracker
  switches to holding.
* **holding**: ``tau = u_hold + K_hold (x - x_hold)`` with ``x_hold = [q_N, 0]``, ``u_hold = g(q_N)``.
* **idle**: no command (``tick`` returns ``tau_nm = None``): before its first trajectory (a tracker
  just started, or restarted while the arm is up) the tracker does not know what the arm should
  do, and the driver's watchdog holds it (``safe_mode`` hold: gravity compensation of the pose it
  is in). A zero-torque command would override that hold and drop the payload.
* **fault**: no command at all (``tau_nm = None``): the driver's watchdog holds the arm. Entered
  when no state arrived for ``stale_state_timeout_s`` (wall clock,
  :meth:`Tracker.check_stale` or the next tick), or on a non-finite or backwards-stamped state.
  Left only by accepting a new trajectory.

The command is clipped to what the actuator can deliver at the measured speed: the continuous
torque ``+-u_max`` and the motor's torque-speed envelope (``purpose_robot.envelope``, the model
the planner plans within and the simulator's drive applies; at zero acceleration, which the
tracker does not measure). Clipped joints are reported in :attr:`Command.saturated` and
counted.

**Replacement.** A trajectory accepted while another executes or holds replaces it *from now*,
as in ``joint_trajectory_controller``: with ``start_stamp_s = 0`` its ``t = 0`` is the time of
the tick at which it is activated, its first point must be within ``start_tolerance_rad`` of
the state measured then (else it is rejected and the running one continues untouched). With a
non-zero ``start_stamp_s`` the new one waits in ``pending`` while the current mode continues, and
takes over at the first tick at or after that stamp (a stamp in the past starts it part-way).

**Re-planning splices** (issue 14, ``drop_late_trajectories``): a re-planned segment starts at
its stamp, the splice. One accepted after its splice would start part-way with a reference that
has moved on; with the option it is dropped and counted (``counters.dropped_late``) instead,
never applied late. At every splice (a pending trajectory taking over from an executing one)
the tracker measures the jump between the old and the new reference and feedforward at that
instant (:attr:`Tracker.splice`).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from purpose_control.errors import NoCurrentState, StartMismatch
from purpose_control.reference import Reference, UrdfArm, ValidationOptions, validate_reference
from purpose_control.tvlqr import GainReuse, GainSchedule, LqrOptions, compute_gains, reuse_gains
from purpose_robot.description import COMMAND_DELAY_TICKS, REFERENCE_ROBOT, TASK_PAYLOAD_KG, Robot
from purpose_robot.envelope import envelope_rows


class Mode(enum.StrEnum):
    IDLE = "idle"
    EXECUTING = "executing"
    HOLDING = "holding"
    FAULT = "fault"


@dataclass(frozen=True)
class TrackerOptions:
    """Options of the tracker (one home for every number; the node declares its parameters from it).

    Attributes:
        payload_kg: nominal payload of the tracker's model (linearisation, hold torque), kg.
        stale_state_timeout_s: largest wall-clock gap between measured states before fault, s.
        validation: tolerances of trajectory validation (incl. ``start_tolerance_rad``).
        lqr: TV-LQR weights and period.
        robot: the arm (limits, geometry): a planar ``Robot`` (hand model) or a :class:`UrdfArm`
            (any robot from its URDF; every array is then sized from its joints, and ``lqr`` must
            carry that many weights).
        command_delay_ticks: the loop's designed delay (control periods, 0..5): a command computed
            for the state at tick k acts from tick k + d (``purpose_robot.description``).
        delay_compensation: predict the state d ticks ahead with the gain schedule's discrete
            model and the commands already sent, and answer for that time (the reference, gain
            and feedforward of tick k + d). False: answer for tick k as if there were no delay.
        drop_late_trajectories: a trajectory with a start stamp that is accepted at or after that
            stamp is dropped and counted (re-planning: a splice missed is never applied late);
            False: it starts part-way (the default, as before).
        gain_reuse: a re-planned segment close to the one whose gains were last computed takes
            that schedule's gains from its own start on (limits: :class:`GainReuse`); None: every
            segment's gains are computed.
    """

    payload_kg: float = TASK_PAYLOAD_KG["strong"]
    stale_state_timeout_s: float = 0.2
    command_delay_ticks: int = COMMAND_DELAY_TICKS
    delay_compensation: bool = True
    drop_late_trajectories: bool = False
    gain_reuse: GainReuse | None = GainReuse()
    validation: ValidationOptions = field(default_factory=ValidationOptions)
    lqr: LqrOptions = field(default_factory=LqrOptions)
    robot: Robot | UrdfArm = REFERENCE_ROBOT

    def __post_init__(self) -> None:
        if not (isinstance(self.command_delay_ticks, int) and 0 <= self.command_delay_ticks <= 5):
            raise ValueError(f"command_delay_ticks must be an integer 0..5, got {self.command_delay_ticks!r}")


@dataclass(frozen=True)
class PreparedTrajectory:
    """A validated reference on the control grid with its gain schedule, ready to activate.

    Attributes:
        traj_id: caller's id (status reports it).
        reference: the reference resampled to the control period, (N + 1) points.
        gains: its schedule (N steps + hold).
        table: (N + 1, 9) rows ``[q, qd, u_ff]`` for one-shot interpolation per tick; delta: (N + 1, 9)
            the differences to the next row (0 for the last).
    """

    traj_id: int
    reference: Reference
    gains: GainSchedule
    table: np.ndarray = field(init=False, repr=False)
    delta: np.ndarray = field(init=False, repr=False)
    prepare_s: float = field(default=0.0, compare=False)   # the worker's wall time (decode, checks, gains)

    def __post_init__(self) -> None:
        r = self.reference
        table = np.ascontiguousarray(np.hstack([r.q, r.qd, r.u_ff]))
        object.__setattr__(self, "table", table)
        object.__setattr__(self, "delta", np.vstack([np.diff(table, axis=0), np.zeros((1, table.shape[1]))]))

    def __reduce__(self) -> tuple[Any, ...]:
        """Pickled without ``table`` and ``delta`` (rebuilt from the reference on unpickling): the gain
        worker's answer crosses the pipe and is unpickled in the rt host, in the GIL its loop shares."""
        return (type(self), (self.traj_id, self.reference, self.gains, self.prepare_s))

    @property
    def duration_s(self) -> float:
        return self.reference.duration_s


def prepare(ref: Reference, options: TrackerOptions = TrackerOptions(), q_now_rad: np.ndarray | None = None,
            traj_id: int = 0, gains: GainSchedule | None = None,
            base: PreparedTrajectory | None = None) -> PreparedTrajectory:
    """Validate ``ref``, put it on the control grid and compute its TV-LQR gains (slow: ~0.4 s / 4 s).

    Args:
        ref: the reference.
        options: tracker options (tolerances, weights, nominal payload).
        q_now_rad: (3,) measured position for the start check (skipped if None; activation checks
            it again).
        traj_id: id reported in the status.
        gains: use this schedule instead of computing one (feedforward-only or PD comparisons); its
            step count must match the resampled reference.
        base: an earlier re-planned segment whose gains this one may reuse
            (:func:`purpose_control.tvlqr.reuse_gains`, ``options.gain_reuse``; None: compute).

    Raises:
        TrajectoryRejected: the first validation problem; GainComputationError.
    """
    validate_reference(ref, options.robot, q_now_rad, options.validation)
    grid = ref.resample(options.lqr.dt_s)
    if gains is None and base is not None and options.gain_reuse is not None:
        gains = reuse_gains(base.reference, base.gains, grid, options.gain_reuse)
    if gains is None:
        gains = compute_gains(grid, options.payload_kg, options.lqr, options.robot)
    elif gains.n_steps != grid.n_points - 1:
        raise ValueError(f"gain schedule has {gains.n_steps} steps, the reference {grid.n_points - 1}")
    return PreparedTrajectory(traj_id=traj_id, reference=grid, gains=gains)


@dataclass
class Command:
    """Result of one tick (arrays must not be modified: they may be views of the tracker's tables).

    Attributes:
        tau_nm: (3,) torque to send, Nm, or None (fault: send nothing).
        mode: mode after the tick.
        saturated: (3,) True where the command was clipped to the actuator's limits.
    """

    tau_nm: np.ndarray | None
    mode: Mode
    saturated: np.ndarray


@dataclass
class Counters:
    ticks: int = 0
    saturated_ticks: int = 0
    accepted: int = 0
    rejected: int = 0
    faults: int = 0
    replaced: int = 0
    dropped_late: int = 0


@dataclass
class SpliceStats:
    """The reference and feedforward jumps at the splices (new minus old at the splice instant).

    Attributes:
        count: splices (a pending trajectory took over from an executing one).
        last_q_rad, last_qd_rad_s, last_u_nm: the latest splice's largest |jump| over the joints.
        max_q_rad, max_qd_rad_s, max_u_nm: the largest since start.
        in_force_s: per splice of a re-planned segment (source "replan:<seq>:<state ns>"), its
            splice less the stamp of the state it was planned from: state -> in force (s, newest last).
    """

    count: int = 0
    last_q_rad: float = 0.0
    last_qd_rad_s: float = 0.0
    last_u_nm: float = 0.0
    max_q_rad: float = 0.0
    max_qd_rad_s: float = 0.0
    max_u_nm: float = 0.0

    in_force_s: deque[float] = field(default_factory=lambda: deque(maxlen=4000))

    def record(self, old_row: np.ndarray, new_row: np.ndarray, splice_s: float | None = None,
               source: str = "") -> None:
        if splice_s is not None and source.startswith("replan:"):
            try:
                self.in_force_s.append(splice_s - int(source.rsplit(":", 1)[1]) * 1e-9)
            except ValueError:
                pass
        d = np.abs(np.asarray(new_row) - np.asarray(old_row))
        nj = d.shape[0] // 3  # rows [q, qd, u_ff]
        self.count += 1
        self.last_q_rad = float(d[:nj].max())
        self.last_qd_rad_s = float(d[nj:2 * nj].max())
        self.last_u_nm = float(d[2 * nj:].max())
        self.max_q_rad = max(self.max_q_rad, self.last_q_rad)
        self.max_qd_rad_s = max(self.max_qd_rad_s, self.last_qd_rad_s)
        self.max_u_nm = max(self.max_u_nm, self.last_u_nm)


class Tracker:
    """The eq. (9) tracker; see the module docstring for states and semantics.

    Time is injected: ``t_s`` (the measured state's stamp, the reference's time base) and
    ``wall_s`` (a monotonic clock for staleness; defaults to ``t_s``).
    """

    def __init__(self, options: TrackerOptions = TrackerOptions()):
        self.options = options
        self.mode = Mode.IDLE
        self.reason = "no trajectory yet"
        self.counters = Counters()
        self.splice = SpliceStats()
        self.active: PreparedTrajectory | None = None
        self.pending: PreparedTrajectory | None = None
        self._start_s = 0.0
        self._pending_start_s = 0.0
        self._u_max = options.robot.u_max.astype(float)
        nj = self.n_joints = int(options.robot.n_joints)
        self._last_t_s: float | None = None
        self._last_wall_s: float | None = None
        # the last tick, for the status (rebound each tick, never modified in place)
        self.last_q = np.zeros(nj)
        self.last_qd = np.zeros(nj)
        self.last_x_ref = np.zeros(2 * nj)
        self.last_u_ff = np.zeros(nj)
        self.last_tau = np.zeros(nj)
        self.last_saturated = np.zeros(nj, dtype=bool)
        self.last_gain: np.ndarray = np.zeros((nj, 2 * nj))
        self.last_progress = 0.0
        self.last_traj_time_s = 0.0
        self._zero = np.zeros(nj)
        self._no_sat = np.zeros(nj, dtype=bool)
        self._u_min = -self._u_max
        # The envelope's motor rows (purpose_robot.envelope, a = 0): u + cv w <= b and
        # u + (cv + k) w <= b with their mirror images; at speed w the bounds are
        # hi = b - max(cv w, ckw w), lo = -b - min(cv w, ckw w) (scalar-cheap on the 1 kHz path).
        rows = [envelope_rows(a) for a in options.robot.actuators]
        self._env_b = np.array([r[0, 3] for r in rows])
        self._env_cv = np.array([r[0, 1] for r in rows])
        self._env_ck = np.array([r[2, 1] for r in rows])
        # commands sent for the last d states, oldest first: they act over the next d ticks
        self._predict_ticks = options.command_delay_ticks if options.delay_compensation else 0
        self._in_flight: list[np.ndarray] = []

    # ------------------------------------------------------------------------------ transitions
    def _set_mode(self, mode: Mode, reason: str) -> None:
        self.mode = mode
        self.reason = reason

    def fault(self, reason: str) -> None:
        """Enter fault (stop commanding) with ``reason``; drops the active and pending trajectory."""
        if self.mode != Mode.FAULT:
            self.counters.faults += 1
        self.active = None
        self.pending = None
        self._set_mode(Mode.FAULT, reason)

    def has_recent_state(self, wall_s: float) -> bool:
        last = self._last_wall_s
        return last is not None and wall_s - last <= self.options.stale_state_timeout_s

    @property
    def last_state_q(self) -> np.ndarray | None:
        return None if self._last_t_s is None else self.last_q.copy()

    def activate(self, prepared: PreparedTrajectory, t_s: float, wall_s: float | None = None) -> bool:
        """Accept ``prepared`` at state time ``t_s`` (the latest measured state's stamp).

        The start is checked against the latest measured state (a fresh one is required: within
        ``stale_state_timeout_s`` of ``wall_s``). On success the trajectory executes from ``t_s``
        (``start_stamp_s == 0``) or from its stamp; a running trajectory is replaced. With
        ``drop_late_trajectories`` one whose stamp is not after ``t_s`` is dropped.

        Returns:
            True if accepted, False if dropped as late (counted in ``counters.dropped_late``).

        Raises:
            NoCurrentState: no recent measured state.
            StartMismatch: the first point is too far from the measured position.
        """
        wall = t_s if wall_s is None else wall_s
        stamp = prepared.reference.start_stamp_s
        if self.options.drop_late_trajectories and stamp > 0.0 and stamp <= t_s:
            self.counters.dropped_late += 1
            return False
        try:
            if self._last_t_s is None or not self.has_recent_state(wall):
                raise NoCurrentState("no recent /joint_states to check the trajectory's start against")
            self._check_start(prepared, self._predicted_q(stamp, t_s))
        except (NoCurrentState, StartMismatch):
            self.counters.rejected += 1
            raise
        self.counters.accepted += 1
        if stamp > 0.0 and stamp > t_s:
            self.pending = prepared
            self._pending_start_s = stamp
            return True
        self.pending = None
        self._begin(prepared, stamp if stamp > 0.0 else t_s)
        return True

    def _reference_row(self, prepared: PreparedTrajectory, tt: float) -> np.ndarray:
        """``[q, qd, u_ff]`` (9,) of ``prepared`` at its time ``tt`` (the hold point after its end)."""
        gains = prepared.gains
        s = tt / gains.dt_s
        k = int(math.floor(s + 1e-6))
        if k >= gains.n_steps:
            return np.r_[gains.x_hold, gains.u_hold]
        if k < 0:
            return prepared.table[0].copy()
        a = min(max(s - k, 0.0), 1.0)
        return prepared.table[k] + a * prepared.delta[k]

    def _predicted_q(self, stamp: float, t_s: float) -> np.ndarray:
        """The position the start of a trajectory stamped ``stamp`` is checked against: the
        measured one; with ``drop_late_trajectories`` (splices) and a future stamp while executing,
        the measured one predicted to the stamp with the tracking error held (the planner's
        prediction, ``purpose_planner.replan``): the arm moves on until the splice."""
        if not (self.options.drop_late_trajectories and stamp > t_s and self.mode == Mode.EXECUTING
                and self.active is not None):
            return self.last_q
        now = self._reference_row(self.active, t_s - self._start_s)
        then = self._reference_row(self.active, stamp - self._start_s)
        nj = self.n_joints
        return self.last_q + (then[:nj] - now[:nj])

    def _check_start(self, prepared: PreparedTrajectory, q_check: np.ndarray | None = None) -> None:
        q_now = self.last_q if q_check is None else q_check
        gap = np.abs(prepared.reference.q[0] - q_now)
        tol = self.options.validation.start_tolerance_rad
        if not np.all(gap <= tol):
            j = int(np.argmax(gap))
            raise StartMismatch(f"the trajectory starts {gap[j]:.4g} rad away from the measured joint{j + 1} "
                                f"(q_ref(0)={prepared.reference.q[0, j]:.4f}, measured {q_now[j]:.4f}; "
                                f"tolerance {tol:.4g} rad)")

    def _begin(self, prepared: PreparedTrajectory, start_s: float) -> None:
        if self.mode in (Mode.EXECUTING, Mode.HOLDING) and self.active is not None:
            self.counters.replaced += 1
            reason = f"trajectory {prepared.traj_id} replaced {self.active.traj_id} from now"
        else:
            reason = f"executing trajectory {prepared.traj_id}"
        self.active = prepared
        self._start_s = start_s
        # what the status shows until the first tick of the new trajectory
        self.last_gain = prepared.gains.feedback[0]
        self.last_x_ref = prepared.table[0, :2 * self.n_joints]
        self.last_u_ff = prepared.table[0, 2 * self.n_joints:]
        self.last_progress = 0.0
        self.last_traj_time_s = 0.0
        self._set_mode(Mode.EXECUTING, reason)

    def check_stale(self, wall_s: float) -> bool:
        """Fault if the last state is older than the timeout; returns True if it faulted now."""
        if self.mode == Mode.FAULT or self._last_wall_s is None:
            return False
        gap = wall_s - self._last_wall_s
        if gap > self.options.stale_state_timeout_s:
            self.fault(f"stale_state: no joint state for {gap:.3f} s (timeout "
                       f"{self.options.stale_state_timeout_s:.3f} s)")
            return True
        return False

    # ------------------------------------------------------------------------------------- tick
    def tick(self, t_s: float, q_rad: np.ndarray, qd_rad_s: np.ndarray,
             wall_s: float | None = None) -> Command:
        """One control step for the state measured at ``t_s``; see the module docstring."""
        wall = t_s if wall_s is None else wall_s
        self.counters.ticks += 1
        if self._last_wall_s is not None and self.mode != Mode.FAULT:
            gap = wall - self._last_wall_s
            if gap > self.options.stale_state_timeout_s:
                self.fault(f"stale_state: {gap:.3f} s between joint states (timeout "
                           f"{self.options.stale_state_timeout_s:.3f} s)")
        if self._last_t_s is not None and t_s < self._last_t_s and self.mode != Mode.FAULT:
            self.fault(f"state stamp went backwards ({t_s:.6f} s after {self._last_t_s:.6f} s)")
        self._last_wall_s = wall
        self._last_t_s = t_s
        # (small arrays: every numpy call costs ~1 us, so results are rebound, not copied)
        x = np.concatenate((q_rad, qd_rad_s))
        nj = self.n_joints
        self.last_q = x[:nj]
        self.last_qd = x[nj:]
        if not math.isfinite(x.sum()) and self.mode != Mode.FAULT:
            self.fault("non-finite measured state")
        if self.pending is not None and t_s >= self._pending_start_s:
            prepared, self.pending = self.pending, None
            if self.mode == Mode.EXECUTING and self.active is not None:  # a splice: measure the jump
                old = self._reference_row(self.active, self._pending_start_s - self._start_s)
                self.splice.record(old, prepared.table[0], self._pending_start_s, prepared.reference.source)
            self._begin(prepared, self._pending_start_s)

        mode = self.mode
        if mode == Mode.FAULT:
            self.last_saturated = self._no_sat
            self._in_flight.clear()  # nothing sent: what acts is the driver's, not known here
            return Command(None, mode, self._no_sat)
        if mode == Mode.IDLE:
            self.last_saturated = self._no_sat
            self._in_flight.clear()  # nothing sent: the driver's hold acts
            return Command(None, mode, self._no_sat)

        active = self.active
        assert active is not None
        gains = active.gains
        n = gains.n_steps
        k = n  # the step of the state: n = holding
        if mode == Mode.EXECUTING:
            tt = t_s - self._start_s
            s = tt / gains.dt_s
            k = int(math.floor(s + 1e-6))
            if k >= n:
                self._set_mode(Mode.HOLDING, f"trajectory {active.traj_id} finished; holding its final state")
                mode = Mode.HOLDING
                k = n
            else:
                if k < 0:
                    k, a = 0, 0.0
                else:
                    a = min(max(s - k, 0.0), 1.0)
                row = active.table[k] if a < 1e-9 else active.table[k] + a * active.delta[k]
                self.last_x_ref = row[:2 * nj]
                self.last_u_ff = row[2 * nj:]
                self.last_progress = tt / active.duration_s
                self.last_traj_time_s = tt
        if mode == Mode.HOLDING:
            self.last_x_ref = gains.x_hold
            self.last_u_ff = gains.u_hold
            self.last_progress = 1.0
            self.last_traj_time_s = t_s - self._start_s
        dx = x - self.last_x_ref
        u_ff = self.last_u_ff
        d = self._predict_ticks
        if d and gains.a_d is not None and gains.b_d is not None:
            # The command answers for tick k + d, when it will act: predict the error there from
            # the commands already in flight (eq. 9 on the predicted state; with an exact model
            # this is the LQR of the delayed system).
            flight = self._in_flight
            for j in range(d):
                kj = min(k + j, n)
                u_j = flight[j - d + len(flight)] if j - d + len(flight) >= 0 else self._ff_at(active, kj)
                dx = gains.a_d[kj] @ dx + gains.b_d[kj] @ (u_j - self._ff_at(active, kj))
            k = min(k + d, n)
            u_ff = self._ff_at(active, k)
        K = gains.feedback[k]
        tau = u_ff + K @ dx
        cvw = self._env_cv * x[nj:]
        ckw = self._env_ck * x[nj:]
        hi = np.minimum(self._u_max, self._env_b - np.maximum(cvw, ckw))
        lo = np.maximum(self._u_min, -self._env_b - np.minimum(cvw, ckw))
        tau_c = np.minimum(np.maximum(tau, lo), hi)
        sat = tau_c != tau
        if sat.any():
            self.counters.saturated_ticks += 1
        self.last_tau = tau_c
        self.last_saturated = sat
        self.last_gain = K
        self._sent(tau_c)
        return Command(tau_c, mode, sat)

    def _sent(self, tau: np.ndarray) -> None:
        if self._predict_ticks:
            self._in_flight.append(tau)
            if len(self._in_flight) > self._predict_ticks:
                del self._in_flight[0]

    @staticmethod
    def _ff_at(active: PreparedTrajectory, k: int) -> np.ndarray:
        """Feedforward torque of step ``k`` (the hold torque from the last step on)."""
        return active.table[k, 2 * active.reference.n_joints:] if k < active.gains.n_steps else active.gains.u_hold
