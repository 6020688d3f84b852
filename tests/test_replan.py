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
    # the splice is the first knot of the plan in force at least the lead after the state
    k = int(np.nonzero(plan.t - plan.t[0] >= t_state + 0.05)[0][0])
    assert res.knot == k and res.intervals == len(plan.t) - 1   # full: the task's grid
    assert res.splice_s == pytest.approx(plan.t[k] - plan.t[0])
    assert res.splice_s - plan.t[k - 1] < t_state + 0.05
    q_s, qd_s, _, u_s = plan.sample(plan.t[k])
    # the start is the measured state predicted to the splice (the error held) ...
    np.testing.assert_allclose(res.plan.q[0], q_s + err, atol=1e-9)
    np.testing.assert_allclose(res.plan.qd[0], qd_s, atol=1e-9)
    # ... and the feedforward steps at the splice by at most the band (fixed, a start on joint 2's
    # speed cap with this error is infeasible: see replan.U0_BAND_NM)
    assert np.abs(res.plan.u[0] - u_s).max() <= rp.U0_BAND_NM + 1e-6
    assert res.jump_u_nm <= rp.U0_BAND_NM + 1e-6
    assert res.jump_q_rad == pytest.approx(float(np.abs(err).max()), abs=1e-9)
    # the shrinking horizon: the rest of the task, ending at rest
    assert len(res.plan.t) == len(plan.t)
    assert res.plan.duration_s < plan.duration_s - t_state
    np.testing.assert_allclose(res.plan.qd[-1], 0.0, atol=1e-9)


def test_the_shrinking_horizon_guess_has_no_defects_but_its_start(planned: tuple) -> None:
    """The shift keeps the previous solution: the in-force plan from knot j on, on a grid of its
    remaining intervals, satisfies the NLP's constraints as the plan does (before: re-gridding the
    old polynomials onto new intervals left 1-5 Nm of dynamics defects)."""
    from dataclasses import replace

    from purpose_planner import replan as rp
    from purpose_planner.collocation import bounds

    planner, req, plan = planned
    robot = planner.robot
    for j in (1, 7):
        r = replace(req, grid=len(plan.t) - 1 - j, start_q_rad=tuple(plan.q[j])).validated(robot)
        tr = planner._transcription(r)
        x0 = np.r_[plan.q[j], plan.qd[j]]
        w = rp.knot_guess(tr, plan, j, x0, robot.u_max)
        lbw, ubw = bounds(tr, robot, plan.q[j], planner._final_pose(r), 0.1, 10.0)
        lbw[tr.index()["X"] + 3:tr.index()["X"] + 6] = ubw[tr.index()["X"] + 3:tr.index()["X"] + 6] = plan.qd[j]
        assert planner._violation(tr, w, planner._parameters(r), lbw, ubw) < 1e-7
        # with the start moved by 3 mrad the offset fades out along the horizon: the start is the
        # new one, the end the plan's, and no row carries the whole offset's 1/h
        w3 = rp.knot_guess(tr, plan, j, x0 + 0.003, robot.u_max)
        parts = tr.unpack(w3)
        np.testing.assert_allclose(parts["X"][0], x0 + 0.003, atol=1e-12)
        np.testing.assert_allclose(parts["X"][-1], np.r_[plan.q[-1], plan.qd[-1]], atol=1e-12)
        g = np.asarray(tr.funcs["g"](tr.to_nlp(w3), planner._parameters(r))).ravel()
        off = np.maximum(g - tr.ubg, tr.lbg - g).clip(0.0)
        assert 1e-4 < off.max() < 0.5


def test_the_real_time_iteration_finds_the_multipliers_and_converges_on_one_knot(planned: tuple) -> None:
    """At the one-off plan (a KKT point) one condensed RTI step is ~0 and gives the NLP's
    multipliers (checked against the NLP's own gradient and Jacobian: stationarity); from the
    shifted plan with a 3 mrad start error, iterating on the same knot, the violation falls at
    every step (the first step is already usable), each step is one HPIPM solve."""
    import casadi as ca

    from purpose_planner import replan as rp

    planner, req, plan = planned
    lx, lg, step = rp.initial_multipliers(planner, req, plan, splice="knot")
    assert step < 1e-3
    r = req.validated(planner.robot)
    tr = planner._transcription(r)
    z = tr.to_nlp(planner._pack_plan(tr, plan))
    nlp = tr.nlp
    jac = ca.Function("kkt", [nlp["x"], nlp["p"]], [ca.gradient(nlp["f"], nlp["x"]), ca.jacobian(nlp["g"], nlp["x"])])
    grad, J = (np.asarray(ca.DM(v).full()) for v in jac(z, planner._parameters(r)))
    stationarity = grad.ravel() + J.T @ lg + lx
    # (the plan is converged to the warm tolerances: 2e-4 seen against multipliers up to 68)
    assert np.abs(stationarity).max() < 1e-5 * max(1.0, np.abs(lg).max())
    # iterate on one knot
    opts = rp.ReplanOptions(splice="knot", method="rti", lead_s=0.05)
    in_force = rp.InForce(plan, 0.0, lx, lg)
    q, qd, _, _ = plan.sample(plan.t[0] + 0.3)
    it: rp.InForce | None = None
    viols: list[float] = []
    splice = 0.0
    for _ in range(4):
        res = rp.replan(planner, req, in_force, 0.3, q + 0.003, qd, opts, iterate=it)
        assert res.candidate is not None and res.lam is not None, res.status
        assert res.detail["qp_iterations"] > 0 and res.detail["qp_status"] == 0
        viols.append(res.violation)
        # the first on a knot of the plan, the next ones on the same knot (the iterate's start)
        splice = res.splice_s if it is None else splice
        assert res.splice_s == pytest.approx(splice) and (it is not None or res.knot == 3)
        assert splice == pytest.approx(plan.t[3] - plan.t[0])
        it = rp.InForce(res.candidate, res.splice_s, *res.lam)
    assert viols[0] < rp.RTI_MAX_VIOLATION
    assert all(b < a for a, b in zip(viols, viols[1:], strict=False)), viols
    assert viols[-1] < 1e-4


def test_a_splice_between_knots_is_exactly_a_lead_after_the_state_and_its_first_interval_shorter(
        planned: tuple) -> None:
    """Splice "time" (the default): the segment starts at state + lead, its first interval runs to
    the plan's next knot (the free-interval twin with the scales fixed), the rest keep their
    length; the multipliers on that twin satisfy its stationarity; the feedforward does not jump
    and the reference jumps by the tracking error. Chained every 0.1 s from the segment in force,
    the steps are usable and the last segment ends where the plan does."""
    import casadi as ca

    from purpose_planner import replan as rp

    planner, req, plan = planned
    lx, lg, step = rp.initial_multipliers(planner, req, plan)
    assert step < 1e-3
    fp = rp.rti_planner(planner, "time")
    assert fp is not planner and fp.options.free_intervals == rp.SPLICE_SCALES
    r = req.validated(planner.robot)
    tr = fp._transcription(r, rp.FORCE_DYNAMICS)
    z = tr.to_nlp(rp.on_free_intervals(tr, planner._transcription(r, rp.FORCE_DYNAMICS), planner._pack_plan(
        planner._transcription(r, rp.FORCE_DYNAMICS), plan)))
    nlp = tr.nlp
    kkt = ca.Function("kkt", [nlp["x"], nlp["p"]], [ca.gradient(nlp["f"], nlp["x"]), ca.jacobian(nlp["g"], nlp["x"])])
    grad, J = (np.asarray(ca.DM(v).full()) for v in kkt(z, fp._parameters(r, tr.external_force)))
    stationarity = grad.ravel() + J.T @ lg + lx
    assert np.abs(stationarity).max() < 1e-5 * max(1.0, np.abs(lg).max())
    opts = rp.ReplanOptions(lead_s=0.045)
    assert opts.splice == "time"
    in_force = rp.InForce(plan, 0.0, lx, lg)
    h = plan.t[1] - plan.t[0]
    used = 0
    for t in np.arange(0.3, 2.9, 0.1):
        q, qd, _, u = in_force.plan.sample(in_force.plan.t[0] + t - in_force.start_s)
        res = rp.replan(planner, req, in_force, t, q + 0.002, qd, opts)
        if res.status == "horizon_ended":
            break
        assert res.splice_s == pytest.approx(t + 0.045, abs=0.05 * h + 1e-9), res.status
        if not res.ok:
            continue
        used += 1
        p = res.plan
        first, rest = p.t[1] - p.t[0], np.diff(p.t[1:])
        assert np.allclose(rest, rest[0], rtol=1e-6) and first <= rest[0] * (1 + rp.MIN_FIRST_INTERVAL)
        if used == 1:   # from the one-off plan: the first interval ends at its next knot
            k = int(np.searchsorted(plan.t - plan.t[0], res.splice_s, side="right"))
            scale = p.duration_s / (plan.duration_s - res.splice_s)
            assert first == pytest.approx((plan.t[k] - plan.t[0] - res.splice_s) * scale, rel=1e-6)
        band = opts.rti_u0_band_nm if res.detail["u0_banded"] else 1e-6   # (a step on an active cap)
        assert res.jump_u_nm <= band + 1e-9 and res.jump_q_rad == pytest.approx(0.002, abs=5e-4)
        in_force = rp.InForce(p, res.splice_s, *res.lam)
    assert used >= 15, used
    assert np.abs(in_force.plan.q[-1] - plan.q[-1]).max() < 1e-6


def test_a_splice_on_an_active_speed_cap_bands_the_first_torque_and_is_used(planned: tuple) -> None:
    """The strong lift's joint 2 runs on its speed cap from 2.36 to 2.86 s: a splice at knot 15
    (2.52 s, qd2 -2.97 of 3 rad/s) with the first knot torque fixed to the feedforward in force
    and 3 mrad of error leaves HPIPM's QP without a solution (not usable); the step taken again
    with that torque within ``rti_u0_band_nm`` is used, its feedforward jump within the band."""
    from purpose_planner import replan as rp

    planner, req, plan = planned
    lx, lg, _ = rp.initial_multipliers(planner, req, plan, splice="knot")
    in_force = rp.InForce(plan, 0.0, lx, lg)
    t_state = 2.37
    q, qd, _, _ = plan.sample(plan.t[0] + t_state)
    assert abs(plan.qd[15, 1]) > 0.98 * planner.robot.qd_max[1]   # (the premise: on the cap there)
    for err in (0.003, -0.003):
        fixed = rp.replan(planner, req, in_force, t_state, q + err, qd,
                          rp.ReplanOptions(splice="knot", lead_s=0.15, rti_steps=1, rti_u0_band_nm=0.0))
        assert fixed.knot == 15 and not fixed.ok and fixed.detail["qp_status"] != 0, fixed.status
        banded = rp.replan(planner, req, in_force, t_state, q + err, qd,
                           rp.ReplanOptions(splice="knot", lead_s=0.15, rti_steps=1))
        assert banded.ok and banded.detail["u0_banded"] and banded.detail["qp_status"] == 0, banded.status
        assert banded.violation < rp.RTI_MAX_VIOLATION
        assert banded.jump_u_nm <= rp.ReplanOptions().rti_u0_band_nm + 1e-9
        # the banded QP is the fixed one's with other bounds: its matrices are reused, not rebuilt
        assert banded.detail["qp_reused"] and banded.detail["t_eval_s"] == 0.0


def test_a_step_not_usable_is_followed_by_more_steps_in_the_same_sample(planned: tuple) -> None:
    """A splice at knot 14 (2.36 s, joint 2 reaching its cap) with -3 mrad of error: one step
    leaves the rows far from feasible; with the first knot torque banded after it, further steps
    in the same sample reach a usable one; with that torque fixed, more steps do not help."""
    from purpose_planner import replan as rp

    planner, req, plan = planned
    lx, lg, _ = rp.initial_multipliers(planner, req, plan, splice="knot")
    in_force = rp.InForce(plan, 0.0, lx, lg)
    q, qd, _, _ = plan.sample(plan.t[0] + 2.2)
    runs = {}
    for steps in (1, 3):
        for band in (0.0, 0.2):
            opts = rp.ReplanOptions(splice="knot", lead_s=0.15, rti_steps=steps, rti_u0_band_nm=band,
                                    rti_step_budget=10.0)
            runs[steps, band] = rp.replan(planner, req, in_force, 2.2, q - 0.003, qd, opts)
    one = runs[1, 0.2]
    assert one.knot == 14 and not one.ok and one.violation > rp.RTI_FALLBACK_VIOLATION, one.status
    three = runs[3, 0.2]
    assert three.ok and three.detail["steps"] == 3 and three.iterations == 3, three.status
    assert three.violation < rp.RTI_MAX_VIOLATION < one.violation
    assert not runs[3, 0.0].ok and runs[3, 0.0].violation > rp.RTI_FALLBACK_VIOLATION


def test_no_replan_once_the_horizon_has_run_out(planned: tuple) -> None:
    from purpose_planner import replan as rp

    planner, req, plan = planned
    t_state = plan.duration_s - 0.1
    q, qd, _, _ = plan.sample(plan.t[0] + t_state)
    res = rp.replan(planner, req, rp.InForce(plan, 0.0), t_state, q, qd, rp.ReplanOptions())
    assert not res.ok and res.status == "horizon_ended"


def test_the_hold_point_lqr_is_cached_and_equal_to_a_fresh_one() -> None:
    """Re-planned segments of a task end at the same pose: the hold point's model and DARE gain are
    computed once (a fixed ~3-10 ms of every segment's gains) and equal to a fresh computation."""
    from purpose_control import tvlqr

    ref = quintic_reference(np.array([0.5, 0.4, 0.3]), 1.0, 0.5)
    opts = tvlqr.LqrOptions()
    tvlqr._hold_cache.clear()
    fresh = tvlqr.compute_gains(ref, 6.0, opts)
    hits = tvlqr.hold_cache_stats["hits"]
    again = tvlqr.compute_gains(ref, 6.0, opts)
    assert tvlqr.hold_cache_stats["hits"] == hits + 1
    np.testing.assert_array_equal(again.k_hold_lqr, fresh.k_hold_lqr)
    np.testing.assert_array_equal(again.k_lqr, fresh.k_lqr)
    # another payload is another hold point: computed, and its gain differs
    other = tvlqr.compute_gains(ref, 2.0, opts)
    assert tvlqr.hold_cache_stats["hits"] == hits + 1
    assert np.abs(other.k_hold_lqr - fresh.k_hold_lqr).max() > 1e-6
    # the reference computation (no cache in its path but the hold point's) agrees
    ref_gains = tvlqr.compute_gains(ref, 6.0, opts, method="reference")
    np.testing.assert_allclose(ref_gains.k_hold_lqr, fresh.k_hold_lqr, rtol=1e-10, atol=1e-12)


# ------------------------------------------------------- the fast task: release knot, braking after it
FAST_GRID = 8   # the throw's intervals (a coarse grid: the plan solves in seconds); braking: options.brake_grid


@pytest.fixture(scope="module")
def planned_fast() -> tuple[object, object, object, np.ndarray, np.ndarray]:
    from purpose_planner import replan as rp
    from purpose_planner.planner import Planner, PlanRequest

    planner = Planner()
    req = PlanRequest(task="fast", grid=FAST_GRID)
    plan = planner.plan(req)
    assert plan.ok and plan.release_index == FAST_GRID
    lx, lg, step = rp.initial_multipliers(planner, req, plan, splice="knot")
    assert step < 1e-3   # at the KKT point the step is ~0
    return planner, req, plan, lx, lg


def _ee_velocity(planner: object, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    from purpose_planner.manipulability import jacobian_np

    return jacobian_np(q, planner.robot.lengths_m)[0] @ qd  # type: ignore[attr-defined]


def test_the_fast_tasks_multipliers_are_its_nlps_with_the_release_knots_rows(planned_fast: tuple) -> None:
    """The condensed step's QP carries the release knot's own rows (EE velocity along 45 deg) and
    cost (R_v / |pd|^2) and the braking phase's stage function: at the one-off fast plan the
    multipliers it returns satisfy the NLP's stationarity (a missing row or cost term would not)."""
    import casadi as ca

    planner, req, plan, lx, lg = planned_fast
    r = req.validated(planner.robot)
    tr = planner._transcription(r)
    assert tr.n_phases == 2 and tr.release_knot == FAST_GRID
    z = tr.to_nlp(planner._pack_plan(tr, plan))
    nlp = tr.nlp
    kkt = ca.Function("kkt", [nlp["x"], nlp["p"]], [ca.gradient(nlp["f"], nlp["x"]), ca.jacobian(nlp["g"], nlp["x"])])
    grad, J = (np.asarray(ca.DM(v).full()) for v in kkt(z, planner._parameters(r)))
    stationarity = grad.ravel() + J.T @ lg + lx
    assert np.abs(stationarity).max() < 1e-5 * max(1.0, np.abs(lg).max())
    # the release rows are active: their multipliers are not zero
    S = tr.structure
    n_std = int(S["ng"][0])
    row_rel = FAST_GRID * (int(S["nx"][0]) + n_std) + int(S["nx"][0]) + n_std
    assert int(S["ng"][FAST_GRID]) == n_std + 2
    assert np.abs(lg[row_rel:row_rel + 2]).max() > 1e-6


def test_the_fast_task_is_re_planned_on_the_shrinking_throw_with_its_release_and_braking(planned_fast: tuple) -> None:
    """From 0.2 s into the throw with a 3 mrad error: the splice is a knot of the throw, the new
    plan's release is its knot (the throw's remaining intervals), the braking phase follows with
    its own intervals and ends at rest; the release condition holds (EE velocity along 45 deg,
    upwards) to the step's tolerance; iterating on the knot the violation falls."""
    from purpose_planner import replan as rp

    planner, req, plan, lx, lg = planned_fast
    brake = planner.options.brake_grid
    opts = rp.ReplanOptions(splice="knot", method="rti", lead_s=0.1)
    in_force = rp.InForce(plan, 0.0, lx, lg)
    t_state = 0.2
    q, qd, _, _ = plan.sample(plan.t[0] + t_state)
    err = np.array([0.003, -0.003, 0.003])
    it: rp.InForce | None = None
    viols = []
    first = None
    for _ in range(3):
        res = rp.replan(planner, req, in_force, t_state, q + err, qd, opts, iterate=it)
        assert res.ok, res.status
        first = first or res
        viols.append(res.violation)
        assert res.plan is not None and res.lam is not None
        it = rp.InForce(res.plan, res.splice_s, *res.lam)
    assert first is not None and first.plan is not None
    j = int(np.nonzero(plan.t - plan.t[0] >= t_state + 0.1)[0][0])
    assert first.knot == j and first.splice_s == pytest.approx(plan.t[j] - plan.t[0])
    assert first.intervals == FAST_GRID - j     # the throw's intervals left
    p = first.plan
    assert p.release_index == FAST_GRID - j and len(p.t) - 1 == FAST_GRID - j + brake
    # the start: the state predicted to the splice (the error held), the feedforward in force
    q_s, qd_s, _, u_s = plan.sample(plan.t[j])
    np.testing.assert_allclose(p.q[0], q_s + err, atol=1e-9)
    np.testing.assert_allclose(p.qd[0], qd_s, atol=1e-9)
    np.testing.assert_allclose(p.u[0], u_s, atol=1e-6)
    # the release: along 45 deg, upwards, about as fast as planned; the braking ends at rest
    for pl in (p, res.plan):
        assert pl is not None
        v = _ee_velocity(planner, pl.q[pl.release_index], pl.qd[pl.release_index])
        v0 = _ee_velocity(planner, plan.q[FAST_GRID], plan.qd[FAST_GRID])
        assert v[0] > 0.5 and abs(v[0] - v[1]) < rp.RTI_MAX_VIOLATION
        assert np.linalg.norm(v) == pytest.approx(np.linalg.norm(v0), rel=0.05)
        np.testing.assert_allclose(pl.qd[-1], 0.0, atol=1e-6)
        brake_s = pl.t[-1] - pl.t[pl.release_index]
        lo, hi = planner.options.brake_duration_s
        assert lo - 1e-6 <= brake_s <= hi + 1e-6
    assert viols[0] < rp.RTI_MAX_VIOLATION
    assert all(b < a for a, b in zip(viols, viols[1:], strict=False)), viols


def test_the_fast_task_is_not_re_planned_past_its_release_nor_by_full_solves(planned_fast: tuple) -> None:
    from purpose_planner import replan as rp

    planner, req, plan, lx, lg = planned_fast
    in_force = rp.InForce(plan, 0.0, lx, lg)
    t_rel = plan.t[FAST_GRID] - plan.t[0]
    # fewer than MIN_INTERVALS throw intervals after the lead: the rest runs as planned
    t_state = plan.t[FAST_GRID - rp.MIN_INTERVALS + 1] - plan.t[0] - 0.1
    q, qd, _, _ = plan.sample(plan.t[0] + t_state)
    res = rp.replan(planner, req, in_force, t_state, q, qd, rp.ReplanOptions(method="rti", lead_s=0.1))
    assert not res.ok and res.status == "horizon_ended"
    assert t_state < t_rel   # (still before the release)
    res = rp.replan(planner, req, in_force, 0.1, plan.q[2], plan.qd[2], rp.ReplanOptions(method="full", lead_s=0.1))
    assert not res.ok and res.status.startswith("unsupported: the fast task")
