"""The tracker state machine with injected time: control law, hold, saturation, replacement, faults."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg

from purpose_control import errors
from purpose_control.evaluation import RigidArmPlant, quintic_reference, run
from purpose_control.reference import Reference
from purpose_control.tracker import Mode, PreparedTrajectory, Tracker, TrackerOptions, prepare
from purpose_control.tvlqr import GainSchedule, LqrOptions
from purpose_robot.model import arm_model

# the control law as eq. (9) writes it: no loop delay to predict across (tested separately below)
OPTS = TrackerOptions(payload_kg=6.0, stale_state_timeout_s=0.2, command_delay_ticks=0)
# the tests that jump the state time by more than the stale timeout use this one
NO_STALE = replace(OPTS, stale_state_timeout_s=1e9)
DT = 1e-3
Z = np.zeros(3)


@pytest.fixture(scope="module")
def traj_a() -> PreparedTrajectory:
    return prepare(quintic_reference(np.array([0.5, 0.4, 0.3]), 1.0, 6.0), OPTS, traj_id=1)


@pytest.fixture(scope="module")
def traj_b_from(traj_a: PreparedTrajectory) -> Reference:
    # a trajectory starting where A is at 0.2 s, going elsewhere (rest-to-rest from there)
    q_start = traj_a.reference.q[200]
    return quintic_reference(np.array([0.1, 0.8, 0.3]), 0.8, 6.0, q_start_rad=q_start)


def started(prepared: PreparedTrajectory, t0: float = 10.0, options: TrackerOptions = NO_STALE) -> Tracker:
    tr = Tracker(options)
    tr.tick(t0, prepared.reference.q[0], Z)
    tr.activate(prepared, t0)
    return tr


def test_idle_sends_no_command() -> None:
    """Before its first trajectory the tracker leaves the arm to the driver's hold: a zero-torque
    command would override it and drop the payload (a tracker restarted with the arm up)."""
    tr = Tracker(OPTS)
    cmd = tr.tick(0.0, Z, Z)
    assert tr.mode == Mode.IDLE and cmd.tau_nm is None
    assert not cmd.saturated.any()
    cmd = tr.tick(0.001, np.array([1.0, 0.5, 0.2]), Z)
    assert tr.mode == Mode.IDLE and cmd.tau_nm is None


def independent_gains(ref: Reference, k: int, payload_kg: float, lqr: LqrOptions) -> tuple[np.ndarray, np.ndarray]:
    """(K_lqr of step k, hold gain) computed here without purpose_control.tvlqr: central finite
    differences of the model's dynamics, zero-order hold by scipy's expm, the hold gain from
    scipy's DARE at the final point at rest, the backward Riccati recursion written out."""
    model = arm_model()
    dt, Q, R = lqr.dt_s, lqr.Q, lqr.R
    h = 1e-6

    def discrete(q: np.ndarray, qd: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        def f(x: np.ndarray, uu: np.ndarray) -> np.ndarray:
            return np.r_[x[3:], np.asarray(model.qdd(x[:3], x[3:], uu, payload_kg)).ravel()]

        x = np.r_[q, qd]
        Ac = np.stack([(f(x + h * e, u) - f(x - h * e, u)) / (2 * h) for e in np.eye(6)], axis=1)
        Bc = np.stack([(f(x, u + h * e) - f(x, u - h * e)) / (2 * h) for e in np.eye(3)], axis=1)
        big = np.zeros((9, 9))
        big[:6, :6], big[:6, 6:] = Ac * dt, Bc * dt
        E = scipy.linalg.expm(big)
        return E[:6, :6], E[:6, 6:]

    q_f = ref.q[-1]
    Ah, Bh = discrete(q_f, Z, np.asarray(model.gravity(q_f, payload_kg)).ravel())
    P = scipy.linalg.solve_discrete_are(Ah, Bh, Q, R)
    K_hold = np.linalg.solve(R + Bh.T @ P @ Bh, Bh.T @ P @ Ah)
    K = K_hold
    for j in range(ref.t_s.shape[0] - 2, k - 1, -1):
        A, B = discrete(ref.q[j], ref.qd[j], ref.u_ff[j])
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
    return K, K_hold


def test_control_law_is_eq9_with_k_equal_minus_lqr_gain(traj_a: PreparedTrajectory) -> None:
    tr = started(traj_a, 10.0)
    ref = traj_a.reference
    # exactly on the reference: the feedforward alone
    k = 123
    cmd = tr.tick(10.0 + k * DT, ref.q[k], ref.qd[k])
    assert tr.mode == Mode.EXECUTING
    np.testing.assert_allclose(cmd.tau_nm, ref.u_ff[k], atol=1e-9)
    # off the reference: u_ff + K (x - x_ref), K = -K_lqr of step k
    dx = np.array([0.01, -0.02, 0.005, 0.1, 0.0, -0.1])
    k = 940  # (moving still: 60 steps before the end, which keeps the independent pass short)
    cmd = tr.tick(10.0 + k * DT, ref.q[k] + dx[:3], ref.qd[k] + dx[3:])
    K_k, _ = independent_gains(ref, k, OPTS.payload_kg, OPTS.lqr)
    expected = ref.u_ff[k] - K_k @ dx
    # measured: 2.4e-7 Nm apart (feedback of up to 8.5 Nm; the finite differences), 10x margin
    np.testing.assert_allclose(cmd.tau_nm, expected, rtol=0.0, atol=2.5e-6)
    # a positive position error gives a restoring torque on that joint
    assert (cmd.tau_nm - ref.u_ff[k])[1] > 0.0  # dx_q2 < 0 -> push up


def test_reference_is_interpolated_linearly_between_grid_points(traj_a: PreparedTrajectory) -> None:
    tr = started(traj_a, 0.0)
    ref = traj_a.reference
    tr.tick(0.1004, ref.q[100], ref.qd[100])
    expected = 0.6 * ref.q[100] + 0.4 * ref.q[101]
    np.testing.assert_allclose(tr.last_x_ref[:3], expected, atol=1e-12)


def test_end_of_reference_switches_to_holding_the_final_state(traj_a: PreparedTrajectory) -> None:
    tr = started(traj_a, 0.0)
    end = traj_a.duration_s
    tr.tick(end - DT, traj_a.reference.q[-2], Z)
    assert tr.mode == Mode.EXECUTING
    dq = np.array([0.01, 0.0, 0.0])
    cmd = tr.tick(end + 0.5, traj_a.reference.q[-1] + dq, Z)
    assert tr.mode == Mode.HOLDING and "finished" in tr.reason
    np.testing.assert_allclose(tr.last_x_ref, np.r_[traj_a.reference.q[-1], Z])
    _, K_hold = independent_gains(traj_a.reference, traj_a.reference.t_s.shape[0] - 1, OPTS.payload_kg, OPTS.lqr)
    u_hold = np.asarray(arm_model().gravity(traj_a.reference.q[-1], OPTS.payload_kg)).ravel()
    # measured: 5.3e-9 Nm apart, 10x margin
    np.testing.assert_allclose(cmd.tau_nm, u_hold - K_hold @ np.r_[dq, Z], rtol=0.0, atol=5e-8)


def test_torque_limits_clip_and_report_saturation(traj_a: PreparedTrajectory) -> None:
    tr = started(traj_a, 0.0)
    ref = traj_a.reference
    cmd = tr.tick(0.05, ref.q[50] + np.array([-1.0, 0.0, 1.0]), ref.qd[50])
    assert cmd.tau_nm is not None
    np.testing.assert_allclose(np.abs(cmd.tau_nm[[0, 2]]), [65.0, 36.0])
    assert cmd.saturated[0] and cmd.saturated[2]
    assert tr.counters.saturated_ticks == 1


def test_an_infeasible_plan_is_clipped_where_it_asks_too_much_and_only_there(
        traj_a: PreparedTrajectory) -> None:
    # A's feedforward times 2.5 (prepare would refuse it; built directly): about 2.5 x 28 = 70 Nm on
    # joint 1 at its peak, over the 65 Nm. Ticked exactly on the reference the law is the
    # feedforward, so the command must be the feedforward clipped to the drive's interval at that
    # speed, computed here from the limits and the envelope, flagged where (and only where) clipped.
    from purpose_robot.envelope import link_torque_interval

    ref = replace(traj_a.reference, u_ff=2.5 * traj_a.reference.u_ff)
    tr = started(PreparedTrajectory(traj_id=4, reference=ref, gains=traj_a.gains), 0.0)
    u_max = np.array(OPTS.robot.limits.u_max_nm)
    n_clipped = 0
    for k in range(1, ref.t_s.shape[0] - 1, 7):
        cmd = tr.tick(k * DT, ref.q[k], ref.qd[k])
        assert cmd.tau_nm is not None and tr.mode == Mode.EXECUTING
        for j, act in enumerate(OPTS.robot.actuators):
            lo, hi = link_torque_interval(act, ref.qd[k, j])
            lo_j, hi_j = max(float(lo), -float(u_max[j])), min(float(hi), float(u_max[j]))
            want = float(ref.u_ff[k, j])
            inside = lo_j <= want <= hi_j
            assert cmd.tau_nm[j] == pytest.approx(min(max(want, lo_j), hi_j), abs=1e-9), (k, j)
            assert cmd.saturated[j] == (not inside), (k, j, want, lo_j, hi_j)
            n_clipped += int(not inside)
    assert n_clipped > 5  # the plan really is infeasible somewhere


def test_new_trajectory_during_execution_replaces_from_now(traj_a: PreparedTrajectory,
                                                           traj_b_from: Reference) -> None:
    tr = started(traj_a, 5.0)
    for k in range(0, 201):
        tr.tick(5.0 + k * DT, traj_a.reference.q[k], traj_a.reference.qd[k])
    b = prepare(traj_b_from, OPTS, traj_id=2)
    t_switch = 5.0 + 200 * DT
    tr.activate(b, t_switch)
    assert tr.mode == Mode.EXECUTING and tr.active is b and tr.counters.replaced == 1
    assert "replaced 1" in tr.reason
    # B's t = 0 is now: the next tick 1 ms later reads B's point 1, not A's point 201
    cmd = tr.tick(t_switch + DT, b.reference.q[1], b.reference.qd[1])
    np.testing.assert_allclose(tr.last_x_ref[:3], b.reference.q[1], atol=1e-12)
    np.testing.assert_allclose(cmd.tau_nm, b.reference.u_ff[1], atol=1e-9)
    # and B ends (then holds) at its own duration after the switch, not A's
    tr.tick(t_switch + b.duration_s + DT, b.reference.q[-1], Z)
    assert tr.mode == Mode.HOLDING
    np.testing.assert_allclose(tr.last_x_ref[:3], b.reference.q[-1])


def test_rejected_replacement_leaves_the_running_trajectory_untouched(traj_a: PreparedTrajectory) -> None:
    tr = started(traj_a, 0.0)
    tr.tick(0.5, traj_a.reference.q[500], traj_a.reference.qd[500])
    far = prepare(quintic_reference(np.array([0.3, 0.3, 0.3]), 1.0, 6.0), OPTS, traj_id=7)  # starts at 0
    with pytest.raises(errors.StartMismatch, match="away from the measured"):
        tr.activate(far, 0.5)
    assert tr.active is traj_a and tr.mode == Mode.EXECUTING and tr.counters.rejected == 1
    cmd = tr.tick(0.501, traj_a.reference.q[501], traj_a.reference.qd[501])
    np.testing.assert_allclose(cmd.tau_nm, traj_a.reference.u_ff[501], atol=1e-9)


def test_stale_state_faults_stops_commanding_and_recovers_only_on_a_new_trajectory(
        traj_a: PreparedTrajectory) -> None:
    tr = started(traj_a, 0.0, options=OPTS)
    tr.tick(0.001, traj_a.reference.q[1], Z)
    assert tr.mode == Mode.EXECUTING
    assert not tr.check_stale(0.15)
    assert tr.check_stale(0.25)
    assert tr.mode == Mode.FAULT and tr.reason.startswith("stale_state")
    assert tr.active is None and tr.counters.faults == 1
    # states resume: still fault, nothing is commanded
    for i in range(5):
        cmd = tr.tick(0.3 + i * DT, Z, Z)
        assert cmd.tau_nm is None and tr.mode == Mode.FAULT
    # a new trajectory (starting where the arm is) recovers
    tr.activate(traj_a, 0.305)
    assert tr.mode == Mode.EXECUTING
    assert tr.tick(0.306, traj_a.reference.q[1], Z).tau_nm is not None


def test_a_gap_between_states_longer_than_the_timeout_faults_on_the_next_tick() -> None:
    tr = Tracker(OPTS)
    tr.tick(0.0, Z, Z, wall_s=1.0)
    cmd = tr.tick(0.001, Z, Z, wall_s=1.3)
    assert cmd.tau_nm is None and tr.mode == Mode.FAULT and "0.300 s between" in tr.reason


def test_activation_needs_a_recent_state(traj_a: PreparedTrajectory) -> None:
    tr = Tracker(OPTS)
    with pytest.raises(errors.NoCurrentState):
        tr.activate(traj_a, 0.0)
    tr.tick(0.0, Z, Z, wall_s=0.0)
    with pytest.raises(errors.NoCurrentState):
        tr.activate(traj_a, 0.0, wall_s=0.5)
    assert tr.counters.rejected == 2 and tr.mode == Mode.IDLE


def test_non_finite_and_backwards_states_fault() -> None:
    tr = Tracker(OPTS)
    tr.tick(0.0, Z, Z)
    assert tr.tick(0.001, np.array([0.0, np.nan, 0.0]), Z).tau_nm is None
    assert "non-finite" in tr.reason
    tr2 = Tracker(OPTS)
    tr2.tick(1.0, Z, Z)
    assert tr2.tick(0.5, Z, Z).tau_nm is None and "backwards" in tr2.reason


def test_future_start_stamp_waits_then_starts_on_time(traj_a: PreparedTrajectory) -> None:
    tr = Tracker(NO_STALE)
    tr.tick(1.0, Z, Z)
    later = PreparedTrajectory(traj_id=3, reference=replace(traj_a.reference, start_stamp_s=1.5),
                               gains=traj_a.gains)
    tr.activate(later, 1.0)
    assert tr.mode == Mode.IDLE and tr.pending is later
    assert tr.tick(1.2, Z, Z).tau_nm is None  # still idle: no command until it starts
    tr.tick(1.55, traj_a.reference.q[50], Z)
    assert tr.mode == Mode.EXECUTING
    np.testing.assert_allclose(tr.last_x_ref[:3], traj_a.reference.q[50], atol=1e-12)


def test_rigid_closed_loop_with_payload_mismatch_tracks_and_holds_with_the_predicted_offset() -> None:
    # The rigid model carrying +10 % payload (6.6 kg), the tracker's model 6 kg.
    # (a motion within the motors' torque-speed envelope, which the tracker clips to: to 2.0 rad
    # on joint 1 the feedforward alone asks 2.5 Nm more than the envelope at 1.9 rad/s)
    prepared = prepare(quintic_reference(np.array([1.5, 1.0, 0.5]), 2.0, 6.0), OPTS)
    res = run(RigidArmPlant(6.6, np.zeros(3)), prepared, OPTS, hold_s=1.5)
    assert np.degrees(res.max_q_err_rad).max() < 1.5  # measured 0.55 deg (joint 1), 2.7x
    # a feasible plan: the law's commands stay inside the limits by themselves, no tick is clipped
    assert res.saturated_ticks == 0, res.saturated_ticks
    # Without integral action the hold settles where gravity of the true payload balances the
    # nominal hold torque plus the position feedback: (K_q - dg/dq) dq = g_true(q_f) - g_nom(q_f).
    model = arm_model()
    q_f = prepared.reference.q[-1]
    g_true = np.asarray(model.gravity(q_f, 6.6)).ravel()
    h = 1e-6

    def g(q: np.ndarray) -> np.ndarray:
        return np.asarray(model.gravity(q, 6.6)).ravel()

    G = np.stack([(g(q_f + h * e) - g(q_f - h * e)) / (2 * h) for e in np.eye(3)], axis=1)
    K_q = prepared.gains.feedback[-1][:, :3]
    dq_pred = np.linalg.solve(K_q - G, g_true - prepared.gains.u_hold)
    assert np.abs(dq_pred).max() > 1e-3  # the offset is not negligible, so the check means something
    np.testing.assert_allclose(res.final_q_err_rad, dq_pred, rtol=0.05, atol=5e-5)
    # feedforward alone drifts far away on the same run
    ff = GainSchedule.constant(np.zeros((3, 6)), prepared.gains.n_steps, prepared.gains.x_hold,
                               prepared.gains.u_hold)
    res_ff = run(RigidArmPlant(6.6, np.zeros(3)), PreparedTrajectory(9, prepared.reference, ff), OPTS,
                 hold_s=0.0)
    assert res_ff.rms_q_err_rad.max() > 10 * res.rms_q_err_rad.max()


def test_at_speed_the_command_is_clipped_to_the_motor_envelope_not_only_the_continuous_torque(
        traj_a: PreparedTrajectory) -> None:
    # joint 1 moving at +3 rad/s asked for a large positive torque (motoring): the drive can give
    # peak - coulomb - (viscous + peak/no-load) * 3 = 120 - 2 - 31 * 3 = 25 Nm, not 65
    from purpose_robot.envelope import link_torque_interval

    tr = started(traj_a, 0.0)
    ref = traj_a.reference
    qd = ref.qd[50] + np.array([3.0 - ref.qd[50][0], 0.0, 0.0])
    cmd = tr.tick(0.05, ref.q[50] + np.array([-1.0, 0.0, 0.0]), qd)
    assert cmd.tau_nm is not None and cmd.saturated[0]
    act = OPTS.robot.actuators[0]
    lo, hi = link_torque_interval(act, 3.0)
    assert cmd.tau_nm[0] == pytest.approx(float(hi)) and cmd.tau_nm[0] == pytest.approx(25.0)
    # braking at that speed keeps the continuous torque: -65 Nm is within the drive's reach
    cmd = tr.tick(0.051, ref.q[51] + np.array([1.0, 0.0, 0.0]), qd)
    assert cmd.tau_nm is not None and cmd.tau_nm[0] == pytest.approx(-65.0) and float(lo) <= -65.0
