"""The planning core on the three reference tasks: convergence, dynamic consistency, the paper's claims."""

import dataclasses
import json
import math

import numpy as np
import pytest

from msgs_json import validate
from purpose_planner import collocation
from purpose_planner.errors import InfeasibleTarget, InvalidRequest, PlanningError
from purpose_planner.plan import resampled
from purpose_planner.planner import COARSE_GRID, Planner, interval_error, limit_excess, max_ee_speed_along
from purpose_planner.tasks import InitialGuess, PlannerOptions, PlanRequest
from purpose_robot.description import REFERENCE_ROBOT
from purpose_robot.envelope import envelope_excess, motor_torque_limits, motor_torque_needed
from purpose_robot.model import arm_model, rk4_step

# robot-model.md: largest EE speed along 45 deg the speed caps allow, and the naive hold torque.
SPEED_CAP_LIMIT_MPS = 5.16
NAIVE_HOLD_NM = 72.0
# issue 2: the accuracy a plan must have against the true dynamics
MAX_INTERVAL_ERROR_Q_RAD = 0.01
MAX_INTERVAL_ERROR_QD_RAD_S = 0.1


@pytest.fixture(scope="session")
def planner():
    return Planner()


@pytest.fixture(scope="session")
def plans(planner):
    return {task: planner.plan(PlanRequest(task=task)) for task in ("strong", "fast", "blend")}


@pytest.mark.parametrize("task", ["strong", "fast", "blend"])
def test_reference_task_converges_dynamically_consistent(plans, task):
    plan = plans[task]
    assert plan.ok, plan.message
    assert [p["solver"] for p in plan.passes] == ["fatrop", "sqp"] and plan.passes[0]["success"]
    assert plan.passes[1]["status"]  # the SQP pass reports what it did
    assert plan.max_constraint_violation < 1e-5
    assert plan.interval_error_q_rad <= MAX_INTERVAL_ERROR_Q_RAD
    assert plan.interval_error_qd_rad_s <= MAX_INTERVAL_ERROR_QD_RAD_S
    # the paper's 20-interval grid; the fast task's braking adds its own intervals
    assert len(plan.t) == 21 + (PlannerOptions().brake_grid if task == "fast" else 0)
    assert plan.torque_interpolation == "linear"
    for key in ("t", "q", "qd", "u"):
        assert np.all(np.isfinite(getattr(plan, key)))


@pytest.mark.parametrize("task", ["strong", "fast", "blend"])
def test_ok_plans_respect_every_limit_on_the_dense_plan(plans, task):
    dense = plans[task].dense()
    excess, where = limit_excess(dense)
    assert excess <= 1e-3, where
    r = REFERENCE_ROBOT
    assert np.all(np.abs(dense["u"]) <= r.u_max + 1e-9)
    assert np.all(np.abs(dense["qd"]) <= r.qd_max * (1 + 1e-3))
    assert np.all(dense["q"] >= r.q_min - 2e-3) and np.all(dense["q"] <= r.q_max + 2e-3)


def test_interval_error_is_an_independent_forward_simulation(plans):
    """Recompute the interval error for the strong plan with a plain numpy RK4 at 0.25 ms, the
    torque linear between the knots (held at each step's midpoint value)."""
    plan = plans["strong"]
    model = arm_model()
    worst_q = worst_qd = 0.0
    for k in range(len(plan.t) - 1):
        h = plan.t[k + 1] - plan.t[k]
        n = int(np.ceil(h / 2.5e-4))
        q, qd = plan.q[k].copy(), plan.qd[k].copy()
        for i in range(n):
            u = plan.u[k] + (i + 0.5) / n * (plan.u[k + 1] - plan.u[k])
            q, qd = rk4_step(model, q, qd, u, plan.payload_kg, h / n)
        worst_q = max(worst_q, np.abs(q - plan.q[k + 1]).max())
        worst_qd = max(worst_qd, np.abs(qd - plan.qd[k + 1]).max())
    assert worst_q == pytest.approx(plan.interval_error_q_rad, rel=0.05, abs=1e-5)
    assert worst_qd == pytest.approx(plan.interval_error_qd_rad_s, rel=0.05, abs=1e-4)


def test_interval_error_catches_an_inconsistent_plan(plans):
    plan = plans["strong"]
    broken = plan.__class__(**{**plan.__dict__, "u": plan.u * 1.1})
    eq, eqd = interval_error(broken)
    assert eqd > 10 * plan.interval_error_qd_rad_s


def test_strong_reaches_upright_at_rest_with_low_torque_through_singular_poses(plans):
    plan = plans["strong"]
    m = plan.metrics
    assert m["target_error_m"] < 1e-4
    assert np.allclose(plan.qd[-1], 0.0, atol=1e-9) and np.allclose(plan.qd[0], 0.0)
    assert m["naive_horizontal_hold_torque_nm"] == pytest.approx(NAIVE_HOLD_NM, abs=0.5)
    # paper: 27 vs 51 Nm; here the joint-1 peak is well under half the naive hold
    assert m["peak_abs_torque_nm"][0] < 0.5 * NAIVE_HOLD_NM
    # Fig. 5's clean-and-jerk: first link 3 folds up (q3 -> pi), then link 2 (q2 -> pi), each
    # fold close to a singular pose (links collinear), then the arm extends upright.
    dense = plan.dense()
    q = dense["q"]
    assert q[:, 2].max() > 0.8 * np.pi and q[:, 1].max() > 0.6 * np.pi
    assert np.argmax(q[:, 2]) < np.argmax(q[:, 1])
    model = arm_model()
    sigma = [np.linalg.svd(np.asarray(model.jac(x)), compute_uv=False)[-1] for x in q[100:-100:10]]
    rng = np.random.default_rng(0)
    typical = np.median([np.linalg.svd(np.asarray(model.jac(x)), compute_uv=False)[-1]
                         for x in rng.uniform(REFERENCE_ROBOT.q_min, REFERENCE_ROBOT.q_max, (200, 3))])
    assert min(sigma) < 0.5 * typical


def test_fast_throws_at_45_degrees_then_brakes_to_rest(plans):
    """Throw then brake: the release (metrics["release"], at the release knot) is along 45 deg at
    the speed caps' limit of its pose, underhand (q1 about +45 deg, every joint turning positive);
    the plan continues, brakes to rest within the limits and ends where it holds (its last torque
    the gravity torque there)."""
    plan = plans["fast"]
    m = plan.metrics
    assert max_ee_speed_along((1 / math.sqrt(2), 1 / math.sqrt(2))) == pytest.approx(SPEED_CAP_LIMIT_MPS, abs=0.005)
    assert m["speed_cap_limit_mps"] == pytest.approx(SPEED_CAP_LIMIT_MPS, abs=0.005)
    # the envelope's zero-torque speeds (3.81, 3.81, 6.12 rad/s) are above the caps: its bound is theirs
    assert m["release_speed_bound_mps"] == pytest.approx(SPEED_CAP_LIMIT_MPS, abs=0.005)
    rel = m["release"]
    k = plan.release_index
    assert k == 20 and rel["time_s"] == pytest.approx(plan.t[k])
    vx, vy = rel["velocity_mps"]
    assert vx > 0 and vy == pytest.approx(vx, abs=1e-5) and rel["angle_deg"] == pytest.approx(45.0, abs=1e-4)
    model = arm_model()
    pd = np.asarray(model.ee_velocity(plan.q[k], plan.qd[k])).ravel()
    assert rel["speed_mps"] == pytest.approx(float(np.hypot(*pd)), rel=1e-9)
    # at the caps (less the 1 % planning margin) on every joint, so at 98 % of what its pose allows
    cap = REFERENCE_ROBOT.qd_max * (1 - PlannerOptions().speed_margin)
    assert np.all(plan.qd[k] > 0.95 * cap)
    assert rel["speed_mps"] >= 0.97 * m["release_pose_speed_limit_mps"]
    assert rel["speed_mps"] >= 0.9 * m["release_speed_bound_mps"]
    # underhand: joint 1 past the hanging pose, below the base on the right, every joint turning positive
    assert 0.0 < plan.q[k, 0] < math.pi / 2 and rel["position_m"][0] > 0 > rel["position_m"][1]
    assert np.all(plan.qd[k] > 0)
    # then it brakes: at rest at the end, within range and caps (limit check), after a short stop
    assert np.allclose(plan.qd[-1], 0.0) and np.all(np.isfinite(plan.u))
    assert 0.1 <= plan.duration_s - rel["time_s"] <= 1.05
    assert np.hypot(*m["ee_final_velocity_mps"]) < 1e-9
    hold = np.asarray(model.gravity(plan.q[-1], plan.payload_kg)).ravel()
    assert np.abs(plan.u[-1] - hold).max() < 2.0
    assert np.abs(plan.u[0]).max() < 2.0   # and starts from the hanging hold (no torque)


def test_dense_plan_and_trajectory_effort_are_within_the_simulators_actuators(plans):
    """The 1 ms plan as the trajectory message carries it (positions, velocities, accelerations,
    effort) asks of every motor no more than the simulator's drive gives: the motor torque (2)
    of purpose_robot.envelope with the simulator's friction model, at the motor speed qd + du/dt / k
    (du/dt from the effort's 1 ms differences), against the drive's limits as SeaArmSim.step
    applies them, with 0.05 Nm tolerance. The same check flags the fast plan with 10 Nm more
    motoring torque."""
    from purpose_control.reference import Reference
    from purpose_planner.node import to_joint_trajectory, trajectory_arrays
    from sea_driver_sim.sim import SimConfig

    smooth = SimConfig().friction_smoothing_rad_s
    k_s = np.array([a.spring_stiffness_nm_rad for a in REFERENCE_ROBOT.actuators])

    def worst_excess(ref: Reference) -> float:
        udot = np.gradient(ref.u_ff, ref.t_s, axis=0)
        w = ref.qd + udot / k_s
        worst = -np.inf
        for j, a in enumerate(REFERENCE_ROBOT.actuators):
            tau_m = motor_torque_needed(a, ref.u_ff[:, j], w[:, j], ref.qdd[:, j], smooth)
            lo, hi = motor_torque_limits(a, w[:, j])
            worst = max(worst, float(np.max(tau_m - hi)), float(np.max(lo - tau_m)),
                        float(np.max(np.abs(ref.u_ff[:, j]) - a.continuous_torque_nm)))
        return worst

    for task in ("strong", "fast", "blend"):
        plan = plans[task]
        msg = to_joint_trajectory(trajectory_arrays(plan))
        ref = Reference.from_joint_trajectory(msg)
        dense = plan.dense()
        np.testing.assert_allclose(ref.u_ff, dense["u"], atol=1e-9)
        assert worst_excess(ref) <= 0.05, task
        # 10 Nm more motoring torque (in the direction of motion) would not be executable
        pushed = Reference(t_s=ref.t_s, q=ref.q, qd=ref.qd, qdd=ref.qdd, u_ff=ref.u_ff + 10.0 * np.sign(ref.qd))
        if task == "fast":
            assert worst_excess(pushed) > 1.0
        # the planner's own check: at least the 5 % headroom (margin) below the envelope's rows
        w = dense["qd"] + plan.torque_rate_many(dense["t"]) / k_s
        excess = envelope_excess(REFERENCE_ROBOT, dense["u"], w, dense["qdd"])
        peak = np.array([a.peak_torque_nm for a in REFERENCE_ROBOT.actuators])
        assert np.all(excess.max(axis=0) <= -0.05 * peak + 0.05), (task, excess.max(axis=0))


def test_torque_is_continuous_and_linear_between_knots(plans):
    """First-order hold: the dense torque has no step bigger than the 1 ms change of its steepest
    interval, and at the knots equals plan.u (the tracker reads it exactly on its 1 kHz grid)."""
    for task in ("strong", "fast", "blend"):
        plan = plans[task]
        d = plan.dense()
        rate = np.abs(np.diff(plan.u, axis=0) / np.diff(plan.t)[:, None]).max()
        assert np.abs(np.diff(d["u"], axis=0)).max() <= rate * 1e-3 * (1 + 1e-9)
        mid = 0.5 * (plan.t[3] + plan.t[4])
        np.testing.assert_allclose(plan.sample(mid)[3], 0.5 * (plan.u[3] + plan.u[4]), atol=1e-12)
        # rest-to-rest tasks hand over to the hold without a step: g(q_N) at the end (within 2 Nm)
        if task != "fast":
            hold = np.asarray(arm_model().gravity(plan.q[-1], plan.payload_kg)).ravel()
            assert np.abs(plan.u[-1] - hold).max() < 2.0


def test_blend_costs_more_torque_than_strong(plans):
    assert plans["blend"].metrics["rms_torque_nm"] > plans["strong"].metrics["rms_torque_nm"]


def test_plan_json_matches_schema_and_dense_is_1ms(plans):
    fast = json.loads(json.dumps(plans["fast"].to_json()))
    validate("plan", fast)
    assert fast["release_index"] == 20 and fast["metrics"]["release"]["angle_deg"] == pytest.approx(45.0)
    doc = plans["strong"].to_json()
    validate("plan", json.loads(json.dumps(doc)))
    assert doc["torque_interpolation"] == "linear" and doc["release_index"] is None
    dense = doc["dense"]
    dt = np.diff(dense["t"])
    assert np.allclose(dt[:-1], 1e-3) and 0 < dt[-1] <= 1e-3 + 1e-12
    assert dense["t"][-1] == pytest.approx(doc["metrics"]["duration_s"])
    for key in ("status", "task", "t", "q", "qd", "u", "solve_time_s", "metrics"):
        assert key in doc
    # the dense plan samples the collocation polynomials: it passes through every knot
    t_knot = np.array(doc["t"])
    idx = np.searchsorted(dense["t"], t_knot[:-1] - 1e-12)
    close = np.abs(np.array(dense["t"])[idx] - t_knot[:-1]) < 1e-9
    np.testing.assert_allclose(np.array(dense["q"])[idx[close]], np.array(doc["q"])[:-1][close], atol=1e-9)


def test_ipopt_solves_the_same_strong_nlp_and_stays_at_fatrops_optimum(plans):
    """IPOPT + MUMPS and fatrop solve the same NLP. Started from fatrop's optimum, IPOPT stays
    there (the same duration and cost: both take it for a KKT point). Cold from the same guess,
    IPOPT converges too, to a local optimum of the same cost within 0.5 %: which neighbouring
    optimum of this flat landscape depends on the CPU's rounding inside MUMPS (the same as
    fatrop's on the earlier machine; on an AMD EPYC with AVX-512, 2026-12-24: 3.44 s and 0.09 %
    above it)."""
    fatrop = plans["strong"]
    planner = Planner(options=PlannerOptions(passes=("ipopt", "sqp")))
    cold = planner.plan(PlanRequest(task="strong"))
    assert cold.ok, cold.message
    assert [p["solver"] for p in cold.passes] == ["ipopt", "sqp"]
    assert cold.passes[0]["success"]
    assert cold.passes[0]["objective"] == pytest.approx(fatrop.passes[0]["objective"], rel=5e-3)
    warm = planner.plan(PlanRequest(task="strong"), warm_start=fatrop)
    assert warm.ok and warm.warm_started, warm.message
    assert warm.passes[0]["solver"] == "ipopt_warm" and warm.passes[0]["success"]
    assert warm.metrics["duration_s"] == pytest.approx(fatrop.metrics["duration_s"], rel=1e-3)
    assert warm.passes[0]["objective"] == pytest.approx(fatrop.passes[0]["objective"], rel=1e-4)


def test_sqp_pass_polishes_a_loosely_converged_interior_point_solution():
    """With a loose interior-point tolerance the SQP pass (HPIPM QPs) takes real steps: it lowers
    the constraint violation and does not worsen the objective, in bounded time."""
    planner = Planner(options=PlannerOptions(tol=1e-3, sqp_max_iter=4))
    plan = planner.plan(PlanRequest(task="strong", target_m=(0.0, 0.80)))
    ip, sqp = plan.passes
    assert (ip["solver"], sqp["solver"]) == ("fatrop", "sqp")
    assert sqp["iterations"] >= 1
    assert sqp["constraint_violation"] < ip["constraint_violation"]
    assert sqp["objective"] <= ip["objective"] * (1 + 1e-6)


def test_warm_started_resolve_with_moved_target(planner, plans):
    base = planner.plan(PlanRequest(task="strong", target_m=(0.0, 0.80)))
    assert base.ok, base.message
    moved = planner.plan(PlanRequest(task="strong", target_m=(0.02, 0.80)), warm_start=base)
    assert moved.ok, moved.message
    assert moved.passes[0]["solver"] == "fatrop_warm" and moved.warm_started
    assert moved.iterations < base.iterations  # the warm start pays
    assert moved.metrics["target_error_m"] < 1e-4
    assert moved.interval_error_qd_rad_s <= MAX_INTERVAL_ERROR_QD_RAD_S


def test_warm_resolve_tolerance_trades_little_optimality(planner):
    """The warm re-solve runs at ``warm_tol`` (1e-5), not ``tol`` (1e-7): the objective it reaches
    is the tight one to 1e-4 relative, in fewer iterations."""
    base = planner.plan(PlanRequest(task="strong", target_m=(0.0, 0.80)))
    moved_req = PlanRequest(task="strong", target_m=(0.02, 0.80))
    loose = planner.plan(moved_req, warm_start=base)
    tight = Planner(options=PlannerOptions(warm_tol=1e-7)).plan(moved_req, warm_start=base)
    assert loose.ok and tight.ok, (loose.message, tight.message)
    f_loose, f_tight = loose.passes[0]["objective"], tight.passes[0]["objective"]
    assert f_tight <= f_loose <= f_tight * (1 + 1e-4)
    assert loose.iterations < tight.iterations
    assert abs(loose.metrics["duration_s"] - tight.metrics["duration_s"]) < 5e-3


def test_a_full_reach_plan_is_declined_as_warm_start_for_a_target_inside(planner, plans):
    """The upright plan ends fully extended (singular), where an end-point constraint inside the
    reach cannot be linearised: the planner says so and solves cold."""
    moved = planner.plan(PlanRequest(task="strong", target_m=(0.0, 0.82)), warm_start=plans["strong"])
    assert moved.ok and not moved.warm_started
    assert moved.passes[0]["status"].startswith("skipped") and "fully extended" in moved.passes[0]["status"]
    assert moved.passes[1]["solver"] == "fatrop"


def test_a_failed_warm_resolve_falls_back_to_the_cold_pass(planner):
    base = planner.plan(PlanRequest(task="strong", target_m=(0.0, 0.80)))
    capped = Planner(options=PlannerOptions(warm_max_iter=1))  # the warm pass cannot converge
    moved = capped.plan(PlanRequest(task="strong", target_m=(0.02, 0.80)), warm_start=base)
    assert moved.ok, moved.message
    assert [p["solver"] for p in moved.passes] == ["fatrop_warm", "fatrop"]
    assert not moved.passes[0]["success"] and moved.passes[1]["success"]
    assert not moved.warm_started  # the plan is the cold pass's


def test_arbitrary_start_target_payload_and_grid(planner):
    req = PlanRequest(task="strong", payload_kg=3.0, start_q_rad=(0.3, 0.4, 0.2), target_m=(0.4, 0.3), grid=12)
    plan = planner.plan(req)
    assert plan.ok, plan.message
    assert len(plan.t) == 13
    np.testing.assert_allclose(plan.q[0], [0.3, 0.4, 0.2])
    assert plan.metrics["target_error_m"] < 1e-4


@pytest.mark.parametrize("fields, error, word", [
    ({"task": "juggle"}, InvalidRequest, "task"),
    ({"task": "strong", "payload_kg": float("nan")}, InvalidRequest, "payload_kg"),
    ({"task": "strong", "payload_kg": -1.0}, InvalidRequest, "payload_kg"),
    ({"task": "strong", "target_m": [0.0, 0.9]}, InfeasibleTarget, "reach"),
    ({"task": "strong", "grid": 2}, InvalidRequest, "grid"),
    ({"task": "strong", "grid": 10000}, InvalidRequest, "grid"),
    ({"task": "strong", "grid": 20.5}, InvalidRequest, "grid"),
    ({"task": "strong", "target_m": [0.1]}, InvalidRequest, "target_m"),
    ({"task": "strong", "target_m": ["a", 0.1]}, InvalidRequest, "target_m[0]"),
    ({"task": "strong", "start_q_rad": [0.0, -1.0, 0.0]}, InvalidRequest, "start_q_rad"),
    ({"task": "strong", "weights": {"R_pf": -5}}, InvalidRequest, "weights.R_pf"),
    ({"task": "strong", "speed": 3}, InvalidRequest, "speed"),
    ({"task": "blend", "initial_guess": {"final_q_rad": [9.0, 0.0, 0.0]}}, InvalidRequest, "initial_guess.final_q_rad"),
    ({"task": "blend", "initial_guess": {"bend_rad": [0.0, math.nan]}}, InvalidRequest, "initial_guess.bend_rad[1]"),
    ({"task": "blend", "initial_guess": {"duration_s": -1.0}}, InvalidRequest, "initial_guess.duration_s"),
    ({"task": "blend", "initial_guess": {"start": 1}}, InvalidRequest, "initial_guess.start"),
    ({"task": "blend", "initial_guess": [1, 2]}, InvalidRequest, "initial_guess"),
])
def test_bad_requests_raise_named_errors(planner, fields, error, word):
    with pytest.raises(error) as info:
        planner.plan(PlanRequest.from_dict(fields))
    assert word in str(info.value)
    assert isinstance(info.value, PlanningError)


def test_failed_optimisation_is_never_ok():
    """20 kg at full reach upright exceeds what the torque limits can lift: status says so."""
    planner = Planner(options=PlannerOptions(fatrop_max_iter=150, ipopt_max_iter=150, sqp_max_iter=3))
    plan = planner.plan(PlanRequest(task="strong", payload_kg=20.0, grid=6))
    assert not plan.ok
    assert plan.status in ("solver_failed", "limit_violation")
    assert plan.message
    if plan.status == "solver_failed":
        # fatrop failed, so its retries and then the IPOPT fallback ran from the same initial
        # guess; the SQP polish of a failed solve is skipped, and every pass says why
        assert [p["solver"] for p in plan.passes] == ["fatrop", "fatrop_push", "fatrop_mu1", "ipopt", "sqp"]
        assert not any(p["success"] for p in plan.passes)
        assert "fatrop" in plan.message and "ipopt" in plan.message


def test_a_failed_cold_fatrop_pass_is_retried_before_the_ipopt_fallback(monkeypatch):
    """The cold pass capped at 3 iterations fails; the first retry (its cap lifted here) solves
    from the same guess with its own barrier settings, so neither the second retry nor IPOPT runs,
    and the plan is the retry's, polished by the SQP pass."""
    monkeypatch.setitem(collocation.FATROP_RETRY_OPTIONS, "fatrop_push",
                        {**collocation.FATROP_RETRY_OPTIONS["fatrop_push"], "max_iter": 400})
    req = PlanRequest(task="strong", payload_kg=3.0, start_q_rad=(0.3, 0.4, 0.2), target_m=(0.4, 0.3), grid=12)
    plan = Planner(options=PlannerOptions(fatrop_max_iter=3)).plan(req)
    assert plan.ok, plan.message
    assert [p["solver"] for p in plan.passes] == ["fatrop", "fatrop_push", "sqp"]
    assert not plan.passes[0]["success"] and plan.passes[0]["iterations"] <= 4   # the cap (and iteration 0)
    assert plan.passes[1]["success"] and plan.passes[1]["iterations"] > 4
    assert "fatrop_push" in plan.message or "sqp" in plan.message
    reference = Planner().plan(req)   # the default chain, solved by the cold pass itself
    assert [p["solver"] for p in reference.passes] == ["fatrop", "sqp"]
    assert plan.passes[1]["objective"] == pytest.approx(reference.passes[0]["objective"], rel=1e-5)


def test_a_fine_grid_whose_cold_pass_fails_restarts_from_the_coarse_grids_plan(monkeypatch):
    """On a grid finer than COARSE_GRID a failed cold pass (made to fail here) is followed by the
    same request solved on the coarse grid and resampled: the warm pass from it solves, before
    any retry or IPOPT, and the plan is not marked as warm-started from a previous plan."""
    real = Planner._solve_pass

    def cold_fails_on_the_fine_grid(self, tr, name, *args):
        result = real(self, tr, name, *args)
        if name == "fatrop" and tr.grid == 24:
            result["converged"] = result["report"]["success"] = False
        return result

    monkeypatch.setattr(Planner, "_solve_pass", cold_fails_on_the_fine_grid)
    req = PlanRequest(task="strong", grid=24, target_m=(0.3, 0.5), payload_kg=2.0)
    plan = Planner().plan(req)
    assert plan.ok, plan.message
    assert [p["solver"] for p in plan.passes] == ["fatrop", f"grid {COARSE_GRID}",
                                                  f"fatrop_refine from grid {COARSE_GRID}", "sqp"]
    assert plan.passes[2]["success"] and not plan.warm_started
    assert len(plan.t) == 25 and plan.metrics["target_error_m"] < 1e-4
    monkeypatch.setattr(Planner, "_solve_pass", real)
    cold = Planner().plan(req)      # the same optimum as the fine grid's own cold pass
    assert [p["solver"] for p in cold.passes] == ["fatrop", "sqp"]
    assert plan.passes[2]["objective"] == pytest.approx(cold.passes[0]["objective"], rel=1e-4)


def test_resampled_plan_follows_the_interpolant_of_the_original(plans):
    """The resampled plan's knots and collocation values lie on the original's interpolant, and
    its knot torques are the original's means over the new intervals (a 4000-point average)."""
    plan = plans["strong"]
    fine = resampled(plan, 37)
    assert fine.q.shape == (38, 3) and fine.colloc_q.shape == (37, plan.colloc_tau.size, 3)
    times = np.linspace(plan.t[0], plan.t[-1], 38)
    for k in (0, 5, 17, 37):
        q, qd, _, u = plan.sample(times[k])
        np.testing.assert_allclose(fine.q[k], q, atol=1e-12)
        np.testing.assert_allclose(fine.qd[k], qd, atol=1e-12)
        if k < 37:
            inside = np.linspace(times[k], times[k + 1], 4000)
            np.testing.assert_allclose(fine.u[k], plan.sample_many(inside)["u"].mean(axis=0), atol=0.02)
    np.testing.assert_array_equal(fine.u[37], fine.u[36])
    mid = fine.sample_many(np.array([times[10] + 0.3 * (times[11] - times[10])]))
    np.testing.assert_allclose(mid["q"][0], plan.sample(times[10] + 0.3 * (times[11] - times[10]))[0], atol=1e-6)


def test_initial_guess_picks_the_homotopy_class(planner, plans):
    """The mirrored guess (joint 1 to -pi) ends at the other turn of the upright pose and finds
    another local optimum, which costs more than the paper's guess (+pi) finds; the request and
    its guess round-trip through JSON and the request schema."""
    fields = {"request_id": "r1", "task": "strong", "initial_guess": {"final_q_rad": [-3.1416, 0.0, 0.0],
                                                                      "bend_rad": [0.0, 0.0], "duration_s": 3.0}}
    validate("planning_request", fields)
    req = PlanRequest.from_dict(fields)
    assert req.initial_guess == InitialGuess(final_q_rad=(-3.1416, 0.0, 0.0), bend_rad=(0.0, 0.0), duration_s=3.0)
    assert PlanRequest.from_dict({**req.to_dict(), "request_id": "r1"}).initial_guess == req.initial_guess
    mirrored = planner.plan(req)
    assert mirrored.ok, mirrored.message
    assert mirrored.q[-1, 0] == pytest.approx(-math.pi, abs=1e-9)
    assert plans["strong"].q[-1, 0] == pytest.approx(math.pi, abs=1e-9)
    assert mirrored.metrics["target_error_m"] < 1e-4
    assert mirrored.passes[0]["objective"] > plans["strong"].passes[0]["objective"]
    assert mirrored.request["initial_guess"]["final_q_rad"] == [-3.1416, 0.0, 0.0]


def test_initial_guess_path_bend_and_duration():
    """The guess is the documented path: start + s (end - start) + sin(pi s) [0, b2, b3] over
    duration_s, at rest for strong and blend."""
    pl = Planner()
    req = PlanRequest(task="blend", target_m=(0.3, 0.5), grid=8,
                      initial_guess=InitialGuess(final_q_rad=(1.0, 0.5, 0.4), bend_rad=(0.7, -0.2), duration_s=2.5))
    tr = pl._transcription(req.validated())
    parts = tr.unpack(pl._initial_guess(tr, req, None))
    s = np.linspace(0.0, 1.0, 9)[:, None]
    expected = s * np.array([1.0, 0.5, 0.4]) + np.sin(np.pi * s) * np.array([0.0, 0.7, -0.2])
    np.testing.assert_allclose(parts["X"][:, :3], expected, atol=1e-12)
    np.testing.assert_array_equal(parts["X"][:, 3:], 0.0)
    assert parts["T"] == 2.5


def test_linear_torque_executes_smoother_than_constant_on_the_simulated_arm(plans):
    """The measurement behind the default (bench/bench_torque_interpolation.py, docs/planner.md),
    on the fast task: executed by the tracker on SeaArmSim, the linear-torque plan's spring torque
    ripples less and follows the plan more closely than the constant-torque plan's, and its
    release lands within 3 % and 2 deg of the planned one."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / "bench_torque_interpolation.py"
    spec = importlib.util.spec_from_file_location("bench_torque_interpolation", path)
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    linear = bench.execute(plans["fast"], hold_s=0.3)
    constant_plan = Planner(options=PlannerOptions(torque_interpolation="constant")).plan(PlanRequest(task="fast"))
    assert constant_plan.ok and constant_plan.torque_interpolation == "constant"
    constant = bench.execute(constant_plan, hold_s=0.3)
    assert max(linear["ripple_rms_nm"]) < 0.5 * max(constant["ripple_rms_nm"])
    assert linear["tau_vs_plan_rms_nm"] < 0.5 * constant["tau_vs_plan_rms_nm"]
    planned = plans["fast"].metrics["release"]
    assert linear["release_mps"] == pytest.approx(planned["speed_mps"], rel=0.03)
    assert linear["release_deg"] == pytest.approx(45.0, abs=2.0)
    assert linear["envelope_excess"] < 0.0   # measured spring torque inside the envelope


def _pose_terms_nlp_and_integral(planner, req, plan, pieces=4):
    """The blend plan's pose terms as its NLP sums them, and their integral on its interpolant
    (5-point Gauss on ``pieces`` pieces of every interval, v_m the EE velocity's direction),
    evaluated with the NumPy radii (manipulability.alpha_np / beta_np, the normaliser's maxima)."""
    from purpose_planner.manipulability import alpha_np, beta_np
    from purpose_planner.workspace import radius_normaliser

    req = req.validated(planner.robot)
    tr = planner._transcription(req)
    z = tr.to_nlp(planner._pack_plan(tr, plan))
    par = np.asarray(planner._parameters(req), dtype=float)
    no_pose = par.copy()
    no_pose[10:12] = 0.0                       # R_pf, R_pv (after target, payload, force direction, R_t, R_u, R_v)
    w = req.task_weights
    assert (par[10], par[11]) == (w.R_pf, w.R_pv)
    nlp_pose = float(tr.funcs["f"](z, par)) - float(tr.funcs["f"](z, no_pose))
    model, norm = arm_model(REFERENCE_ROBOT), radius_normaliser(REFERENCE_ROBOT)
    gx, gw = np.polynomial.legendre.leggauss(5)
    fdir = par[3:5]
    total = 0.0
    for a, b in zip(plan.t[:-1], plan.t[1:], strict=True):
        for s in range(pieces):
            lo, width = a + (b - a) * s / pieces, (b - a) / pieces
            smp = plan.sample_many(lo + width * (gx + 1) / 2)
            for k in range(5):
                q, qd, ub = smp["q"][k], smp["qd"][k], smp["u"][k] / REFERENCE_ROBOT.u_max
                J = np.asarray(model.jac(q))
                p = np.asarray(model.fk(q)).ravel()
                pd = J @ qd
                v = pd / np.sqrt(pd @ pd + 1e-12)
                qdbar = qd / REFERENCE_ROBOT.qd_max
                e = w.R_pv * (qdbar @ qdbar) * norm.max_radius_np("alpha", p, v) / float(alpha_np(J, v))
                e += w.R_pf * (ub @ ub) * norm.max_radius_np("beta", p, fdir) / float(beta_np(J, fdir))
                total += width * gw[k] / 2 * e
    return nlp_pose, total


def test_collocation_pose_quadrature_integrates_the_pose_terms_the_knot_rule_misses(planner, plans):
    """pose_quadrature="collocation": the NLP's pose terms are their integral along the plan (to
    2 %), and blend's plan costs less in that integral than the default's, whose knot sum leaves
    out more than 10 % of it (the plan is costly between the knots, where the knot rule looks away)."""
    req = PlanRequest(task="blend")
    gauss = Planner(options=PlannerOptions(pose_quadrature="collocation"))
    plan = gauss.plan(req)
    assert plan.ok, plan.message
    nlp_g, integral_g = _pose_terms_nlp_and_integral(gauss, req, plan)
    nlp_k, integral_k = _pose_terms_nlp_and_integral(planner, req, plans["blend"])
    assert abs(nlp_g - integral_g) < 0.02 * integral_g
    assert integral_k > 1.1 * nlp_k
    objective = {name: next(p["objective"] for p in reversed(pl.passes) if p["success"])
                 for name, pl in (("gauss", plan), ("knot", plans["blend"]))}
    # the whole cost with the pose terms integrated: the collocation plan's is lower by > 5 %
    assert objective["gauss"] - nlp_g + integral_g < 0.95 * (objective["knot"] - nlp_k + integral_k)
    with pytest.raises(ValueError, match="pose_quadrature"):
        Planner(options=PlannerOptions(pose_quadrature="simpson")).plan(req)


def test_a_fine_grids_fatrop_passes_stop_earlier_than_grid_20s(planner):
    """A fine grid's stalling cold pass stops at FINE_MAX_ITER_BASE + FINE_MAX_ITER_PER_INTERVAL x
    grid iterations (grid 60: 220), not at the 400 of grid 20 (whose NLP and passes are unchanged)."""
    from purpose_planner.planner import FINE_MAX_ITER_BASE, FINE_MAX_ITER_PER_INTERVAL

    coarse = planner._transcription(PlanRequest(task="strong").validated(planner.robot))
    fine = planner._transcription(PlanRequest(task="strong", grid=60).validated(planner.robot))
    assert coarse.options.fatrop_max_iter == PlannerOptions().fatrop_max_iter == 400
    assert fine.options.fatrop_max_iter == FINE_MAX_ITER_BASE + 60 * FINE_MAX_ITER_PER_INTERVAL == 220
    assert fine.options == dataclasses.replace(PlannerOptions(), fatrop_max_iter=220)
