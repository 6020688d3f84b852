"""Re-planning in the loop (issue 14, item 2): splices at the tracker and the planner's re-plan core."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from purpose_control.evaluation import quintic_reference
from purpose_control.reference import Reference
from purpose_control.tracker import Mode, PreparedTrajectory, Tracker, TrackerOptions, prepare

OPTS = TrackerOptions(payload_kg=6.0, stale_state_timeout_s=1e9, command_delay_ticks=0)
DROP = replace(OPTS, drop_late_trajectories=True)
Z = np.zeros(3)
T0 = 10.0  # the states' clock at the first trajectory's start


@pytest.fixture(scope="module")
def traj_a() -> PreparedTrajectory:
    return prepare(quintic_reference(np.array([0.5, 0.4, 0.3]), 1.0, 6.0), OPTS, traj_id=1)


def tail_of(prepared: PreparedTrajectory, k: int, stamp_s: float, offset_rad: float = 0.0,
            traj_id: int = 2) -> PreparedTrajectory:
    """A's reference from step k on (a re-plan that changes nothing), started at ``stamp_s``."""
    r = prepared.reference
    ref = Reference(t_s=r.t_s[k:] - r.t_s[k], q=r.q[k:] + offset_rad, qd=r.qd[k:], qdd=r.qdd[k:],
                    u_ff=r.u_ff[k:], start_stamp_s=stamp_s)
    return prepare(ref, OPTS, traj_id=traj_id)


def executing(traj: PreparedTrajectory, options: TrackerOptions) -> Tracker:
    tr = Tracker(options)
    tr.tick(T0, traj.reference.q[0], Z)
    tr.activate(traj, T0)
    return tr


def test_a_splice_that_changes_nothing_has_no_jump_and_the_tracker_follows_on(traj_a: PreparedTrajectory) -> None:
    tr = executing(traj_a, DROP)
    for k in range(1, 300):
        tr.tick(T0 + k * 1e-3, traj_a.reference.q[k], traj_a.reference.qd[k])
    new = tail_of(traj_a, 400, T0 + 0.4)
    assert tr.activate(new, T0 + 0.299)
    assert tr.pending is new and tr.active is traj_a
    taus: list[np.ndarray] = []
    for k in range(300, 420):
        cmd = tr.tick(T0 + k * 1e-3, traj_a.reference.q[k], traj_a.reference.qd[k])
        assert cmd.tau_nm is not None
        taus.append(cmd.tau_nm)
    assert tr.active is new and tr.mode == Mode.EXECUTING
    assert tr.splice.count == 1
    assert tr.splice.last_q_rad < 1e-12 and tr.splice.last_u_nm < 1e-9
    # the command is continuous across the splice (tick 400): it equals A's feedforward there
    np.testing.assert_allclose(taus[100], traj_a.reference.u_ff[400], atol=1e-9)


def test_the_splice_jump_is_measured(traj_a: PreparedTrajectory) -> None:
    tr = executing(traj_a, DROP)
    tr.tick(T0 + 0.1, traj_a.reference.q[100], traj_a.reference.qd[100])
    tr.activate(tail_of(traj_a, 200, T0 + 0.2, offset_rad=0.01), T0 + 0.1)
    tr.tick(T0 + 0.2, traj_a.reference.q[200], traj_a.reference.qd[200])
    assert tr.splice.count == 1
    assert tr.splice.last_q_rad == pytest.approx(0.01, abs=1e-9)
    assert tr.splice.max_q_rad == pytest.approx(0.01, abs=1e-9)


def test_a_plan_accepted_after_its_splice_is_dropped_and_counted(traj_a: PreparedTrajectory) -> None:
    tr = executing(traj_a, DROP)
    tr.tick(T0 + 0.25, traj_a.reference.q[250], traj_a.reference.qd[250])
    late = tail_of(traj_a, 200, T0 + 0.2)  # its splice was 50 ms ago
    assert not tr.activate(late, T0 + 0.25)
    assert tr.counters.dropped_late == 1 and tr.counters.accepted == 1  # (traj_a's)
    assert tr.active is traj_a and tr.pending is None
    cmd = tr.tick(T0 + 0.251, traj_a.reference.q[251], traj_a.reference.qd[251])
    assert tr.active is traj_a and cmd.tau_nm is not None
    # at its splice exactly is late as well (the tick at the splice has been answered)
    tr.tick(T0 + 0.3, traj_a.reference.q[300], traj_a.reference.qd[300])
    assert not tr.activate(tail_of(traj_a, 300, T0 + 0.3), T0 + 0.3)
    assert tr.counters.dropped_late == 2 and tr.splice.count == 0


def test_without_the_option_a_late_plan_starts_part_way_as_before(traj_a: PreparedTrajectory) -> None:
    tr = executing(traj_a, OPTS)
    tr.tick(T0 + 0.25, traj_a.reference.q[250], traj_a.reference.qd[250])
    late = tail_of(traj_a, 200, T0 + 0.2)
    assert tr.activate(late, T0 + 0.25)
    assert tr.active is late and tr.counters.dropped_late == 0


# ------------------------------------------------------------------------ the planner's re-plan
@pytest.fixture(scope="module")
def planned() -> tuple[object, object, object]:
    from purpose_planner.planner import Planner, PlanRequest

    planner = Planner()
    req = PlanRequest(task="strong")
    plan = planner.plan(req)
    assert plan.ok
    return planner, req, plan


def test_a_replan_starts_at_the_predicted_state_with_the_feedforward_in_force(planned: tuple) -> None:
    from purpose_planner import replan as rp

    planner, req, plan = planned
    opts = rp.ReplanOptions(method="full", lead_s=0.05)
    t_state = 1.0
    q, qd, _, _ = plan.sample(plan.t[0] + t_state)
    err = np.array([0.004, -0.003, 0.002])
    res = rp.replan(planner, req, rp.InForce(plan, 0.0), t_state, q + err, qd, opts)
    assert res.ok, res.status
    assert res.plan is not None and res.plan.ok
    assert res.splice_s == pytest.approx(t_state + 0.05)
    q_s, qd_s, _, u_s = plan.sample(plan.t[0] + res.splice_s)
    # the start is the measured state predicted to the splice (the error held) ...
    np.testing.assert_allclose(res.plan.q[0], q_s + err, atol=1e-9)
    np.testing.assert_allclose(res.plan.qd[0], qd_s, atol=1e-9)
    # ... and the feedforward does not step at the splice
    np.testing.assert_allclose(res.plan.u[0], u_s, atol=1e-6)
    assert res.jump_u_nm < 1e-6
    assert res.jump_q_rad == pytest.approx(float(np.abs(err).max()), abs=1e-9)
    # the shrinking horizon: the rest of the task, ending at rest
    assert res.plan.duration_s < plan.duration_s - t_state
    np.testing.assert_allclose(res.plan.qd[-1], 0.0, atol=1e-9)


def test_no_replan_once_the_horizon_has_run_out(planned: tuple) -> None:
    from purpose_planner import replan as rp

    planner, req, plan = planned
    t_state = plan.duration_s - 0.1
    q, qd, _, _ = plan.sample(plan.t[0] + t_state)
    res = rp.replan(planner, req, rp.InForce(plan, 0.0), t_state, q, qd, rp.ReplanOptions())
    assert not res.ok and res.status == "horizon_ended"
