"""Gain reuse for re-planned segments (issue 14, the latency budget): a segment close to the one
whose gains the worker last computed takes that schedule from its own start on, instead of a
new linearisation and Riccati pass; the gains it gets are within 1 % of the recomputed ones."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from purpose_control import gain_worker
from purpose_control.tracker import TrackerOptions, prepare
from purpose_control.tvlqr import GainReuse, compute_gains, reuse_gains
from purpose_planner import replan as rp
from purpose_planner.node import trajectory_arrays
from purpose_planner.planner import Planner, PlanRequest
from purpose_robot.description import JOINT_NAMES
from purpose_ros import trajectory_cdr

OPTIONS = replace(TrackerOptions(), drop_late_trajectories=True)


@pytest.fixture(scope="module")
def lift():
    planner = Planner()
    req = PlanRequest(task="strong")
    plan = planner.plan(req)
    assert plan.ok
    return planner, req, plan


def _raw(plan, splice_s: float, state_s: float) -> bytes:
    a = trajectory_arrays(plan)
    return trajectory_cdr.encode(round(splice_s * 1e9), f"replan:1:{round(state_s * 1e9)}", JOINT_NAMES, a["t_s"],
                                 a["q_rad"], a["qd_rad_s"], a["qdd_rad_s2"], a["tau_ff_nm"])


def test_reuse_maps_the_base_by_time_and_holds_past_its_end(lift) -> None:
    _, _, plan = lift
    base_ref = prepare(gain_worker._replan_reference(_raw(plan, 1.0, 0.9)) or pytest.fail("not a segment"),
                       OPTIONS).reference
    base = compute_gains(base_ref, OPTIONS.payload_kg, OPTIONS.lqr)
    # the same reference from 7 ms in (a splice 7.4 ms after the base's start), 3 ms shorter
    k = 7
    tail = replace(base_ref, t_s=base_ref.t_s[k:-3] - base_ref.t_s[k], q=base_ref.q[k:-3], qd=base_ref.qd[k:-3],
                   qdd=base_ref.qdd[k:-3], u_ff=base_ref.u_ff[k:-3], start_stamp_s=1.0 + 0.0074)
    tail = replace(tail, q=tail.q.copy())
    tail.q[-1] = base_ref.q[-1]     # (the same end pose: the strong lift's)
    got = reuse_gains(base_ref, base, tail)
    assert got is not None and got.reused
    n = tail.n_points - 1
    assert np.array_equal(got.k_lqr, base.k_lqr[k:k + n])
    assert np.array_equal(got.a_d[:-1], base.a_d[k:k + n]) and np.array_equal(got.a_d[-1], base.a_d[-1])
    assert np.array_equal(got.k_hold_lqr, base.k_hold_lqr) and np.array_equal(got.x_hold, base.x_hold)
    # 3 ms past the base's end: its hold gain there
    longer = replace(base_ref, start_stamp_s=1.003)
    got = reuse_gains(base_ref, base, longer)
    assert got is not None and np.array_equal(got.k_lqr[-3:], np.repeat(base.k_hold_lqr[None], 3, axis=0))
    # refused: ends 6 ms apart, starts before the base, another end pose, a torque 2 Nm off
    assert reuse_gains(base_ref, base, replace(base_ref, start_stamp_s=1.006)) is None
    assert reuse_gains(base_ref, base, replace(tail, start_stamp_s=0.99)) is None
    moved = replace(tail, q=tail.q + np.r_[0.0, 0.0, 1e-3])
    assert reuse_gains(base_ref, base, moved) is None
    pushed = replace(tail, u_ff=tail.u_ff + 2.0)
    assert reuse_gains(base_ref, base, pushed) is None


def test_replanned_segments_reuse_gains_within_one_percent(lift) -> None:
    planner, req, plan = lift
    rp.warm_up(planner, req, "rti")
    lx, lg, _ = rp.initial_multipliers(planner, req, plan)
    in_force = rp.InForce(plan, 0.0, lx, lg)
    off = replace(OPTIONS, gain_reuse=None)
    gain_worker._GAIN_BASE.clear()
    reused = fresh = refreshed = 0
    rng = np.random.default_rng(3)
    for t in np.arange(0.1, 2.5, 0.15):
        # the state a little off the segment in force, as the tracker measures it
        rel = t - in_force.start_s
        q, qd, _, _ = in_force.plan.sample(in_force.plan.t[0] + rel)
        res = rp.replan(planner, req, in_force, t, q + rng.normal(0, 1e-3, 3), qd + rng.normal(0, 0.01, 3),
                        rp.ReplanOptions(lead_s=0.045))
        if not res.ok:
            continue
        base_before = gain_worker._GAIN_BASE[0][1] if gain_worker._GAIN_BASE else None
        got = gain_worker.prepare_message(_raw(res.plan, res.splice_s, t), OPTIONS, 1, None)
        gain_worker.wait_refresh()   # (a refresh of the base runs after the answer, in a thread)
        assert not isinstance(got, gain_worker.Rejection), got
        if got.gains.reused and gain_worker._GAIN_BASE[0][1] is not base_before:
            refreshed += 1   # this segment's own gains, computed after it was answered: the next base
            assert gain_worker._GAIN_BASE[0][1].reference.start_stamp_s == got.reference.start_stamp_s
        want = prepare(got.reference, off)      # the same segment's gains, computed
        assert want.gains.n_steps == got.gains.n_steps
        scale = np.abs(want.gains.feedback).max()
        assert np.abs(got.gains.feedback - want.gains.feedback).max() < 0.01 * scale
        assert np.abs(got.gains.a_d - want.gains.a_d).max() < 0.03 * np.abs(want.gains.a_d).max()
        if got.gains.reused:
            reused += 1
        else:
            fresh += 1
            assert np.array_equal(got.gains.feedback, want.gains.feedback)
        in_force = rp.InForce(res.plan, res.splice_s, *res.lam)
    assert fresh >= 1 and reused >= fresh, (reused, fresh)
    assert refreshed >= 1, (reused, fresh, refreshed)   # the chain drifts from its first base
    # a reference beyond the limits (a target moved: another end pose) computes its own
    base = gain_worker._GAIN_BASE[0][1]
    assert reuse_gains(base.reference, base.gains, replace(base.reference, q=base.reference.q + 0.03),
                       GainReuse()) is None


def test_the_plan_the_tracker_starts_seeds_the_base_of_the_first_re_plan(lift) -> None:
    """The first re-planned segment has no computed segment before it: the node tells the worker
    when the plan started (``seed_base``), and the segment re-planned from it reuses its gains."""
    from rclpy.serialization import serialize_message

    from purpose_planner.node import to_joint_trajectory

    planner, req, plan = lift
    gain_worker._GAIN_BASE.clear()
    raw = serialize_message(to_joint_trajectory(trajectory_arrays(plan)))
    first = gain_worker.prepare_message(raw, OPTIONS, 7, None)
    assert not isinstance(first, gain_worker.Rejection) and not first.gains.reused
    assert not gain_worker._GAIN_BASE                         # its start is not known yet
    assert not gain_worker.seed_base(6, 20.0)                 # another trajectory's id: nothing
    assert gain_worker.seed_base(7, 20.0)
    base = gain_worker._GAIN_BASE[0][1]
    assert base.reference.start_stamp_s == 20.0 and base.gains is first.gains
    rp.warm_up(planner, req, "rti")
    lx, lg, _ = rp.initial_multipliers(planner, req, plan)
    for t in (0.5, 0.6, 0.7):     # (a step may be not used: the next sample)
        q, qd, _, _ = plan.sample(plan.t[0] + t)
        res = rp.replan(planner, req, rp.InForce(plan, 20.0, lx, lg), 20.0 + t, q + 1e-3, qd, rp.ReplanOptions())
        if res.ok:
            break
    assert res.ok, res.status
    got = gain_worker.prepare_message(_raw(res.plan, res.splice_s, res.state_stamp_s), OPTIONS, 8, None)
    gain_worker.wait_refresh()
    assert not isinstance(got, gain_worker.Rejection) and got.gains.reused
    want = prepare(got.reference, replace(OPTIONS, gain_reuse=None))
    assert np.abs(got.gains.feedback - want.gains.feedback).max() < 0.01 * np.abs(want.gains.feedback).max()
