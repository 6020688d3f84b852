"""Phases on any arm (issue 15 item 4 on issue 16's phases): the 4-link arm and the 7-DOF Panda
lift the payload strongly to a via point and throw it from there, one NLP each; checked on the
plan with kinematics other than the planner's (this file's own for the 4 links, the URDF
dynamics' FK for the Panda): the state and torque continuous across the phase boundaries, the
via point passed at speed, the release along its direction, the arm at rest at the end, the
interval error and the limits. The phase requests are sized by the robot, bad ones refused
naming the field."""

from __future__ import annotations

import math

import numpy as np
import pytest

from purpose_planner.arm import planner_robot
from purpose_planner.collocation import PHASE_NPAR, PHASE_PAR0, phase_npar
from purpose_planner.errors import InfeasibleTarget, InvalidRequest
from purpose_planner.planner import Planner, interval_error
from purpose_planner.tasks import PlannerOptions, PlanRequest
from purpose_robot.robot_files import shipped_robot

VIA_M = (-0.5, 0.1)
LIFT_THEN_THROW = {
    "payload_kg": 2.0,
    "phases": [
        {"task": "strong", "grid": 8, "duration_s": [0.3, 3.0], "end": {"type": "via", "target_m": list(VIA_M)}},
        {"task": "fast", "grid": 12, "duration_s": [0.3, 3.0], "end": {"type": "release", "angle_deg": 45.0}},
    ],
}


@pytest.fixture(scope="module")
def planar4() -> Planner:
    return Planner(robot=shipped_robot("planar4_arm"), options=PlannerOptions(passes=("fatrop",)))


@pytest.fixture(scope="module")
def lift_then_throw(planar4):
    req = PlanRequest.from_dict(LIFT_THEN_THROW).validated(planar4.robot)
    return req, planar4.plan(req)


def fk(q: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """EE of joint angles (m, 4): p = sum L_i (sin a_i, -cos a_i), a_i the summed angles."""
    a = np.cumsum(np.atleast_2d(q), axis=1)
    return np.stack([(lengths * np.sin(a)).sum(axis=1), -(lengths * np.cos(a)).sum(axis=1)], axis=1)


def ee_velocity(q: np.ndarray, qd: np.ndarray, lengths: np.ndarray, h: float = 1e-6) -> np.ndarray:
    return (fk(q + h * qd, lengths) - fk(q - h * qd, lengths)) / (2 * h)


def continuous_at_phase_ends(plan, req) -> tuple[float, float]:
    """Assert q, qd and u continuous across the via and release boundaries (each side's own
    interval polynomial, 1 ns away); return the two boundary times."""
    ends = np.cumsum([ph.grid for ph in req.phases])
    t_via, t_release = float(plan.t[ends[0]]), float(plan.t[ends[1]])
    for tb in (t_via, t_release):
        left, right = plan.sample_many(np.array([tb - 1e-9])), plan.sample_many(np.array([tb + 1e-9]))
        for key, tol in (("q", 1e-6), ("qd", 1e-5), ("u", 1e-4)):
            assert np.max(np.abs(left[key] - right[key])) < tol, (tb, key)
    return t_via, t_release


def test_request_is_sized_for_the_4_link_arm(planar4):
    req = PlanRequest.from_dict(LIFT_THEN_THROW).validated(planar4.robot)
    assert req.start_q_rad == (0.0,) * 4 and req.task == "fast" and req.grid == 20
    assert all(len(ph.task_weights.R_u) == 4 for ph in req.phases)
    tr = planar4._transcription(req)
    assert tr.n_joints == 4 and phase_npar(4) == 13 and PHASE_NPAR == phase_npar(3) == 12
    assert tr.nlp["p"].numel() == PHASE_PAR0 + 13 * 3        # lift, throw, braking
    assert len(planar4._parameters(req)) == tr.nlp["p"].numel()


@pytest.mark.parametrize("robot, fields, error, text", [
    ("planar4_arm", {"start_q_rad": [0.1, 0.0, 0.0]}, InvalidRequest, "start_q_rad: expected a list of 4 numbers"),
    ("planar4_arm", {"phases[0].weights": {"R_u": [1.0, 2.0, 3.0]}}, InvalidRequest,
     "phases[0].weights.R_u: expected 4 numbers for this robot"),
    ("planar4_arm", {"phases[0].end": {"type": "via", "target_m": [0.0, 0.9]}}, InfeasibleTarget,
     "phases[0].end.target_m: [0.0, 0.9] is at full reach"),
    ("panda", {}, InvalidRequest, "phases[0].end.target_m: expected 3 numbers for this robot (7 joints"),
    ("panda", {"phases[0].end": {"type": "via", "target_m": [0.4, 0.0, 0.6]}}, InvalidRequest,
     "phases[1].end.angle_deg: a spatial arm's release takes its direction as direction (x, y, z)"),
    ("planar4_arm", {"phases[1].end": {"type": "release", "direction": [1.0, 0.0, 0.0]}}, InvalidRequest,
     "phases[1].end.direction: for a spatial arm; a planar arm's release direction is angle_deg"),
    ("panda", {"phases[0].end": {"type": "via", "target_m": [0.4, 0.0, 0.6]},
               "phases[1].end": {"type": "release", "direction": [1.0, 0.0, 1.0]}}, InvalidRequest,
     "phases[1].end.direction: [1.0, 0.0, 1.0] is not a unit vector"),
    ("panda", {"phases[0].end": {"type": "via", "target_m": [0.4, 0.0, 0.6]},
               "phases[1].end": {"type": "release", "direction": [1.0, 0.0, 0.0], "speed_mps": 9.0}},
     InvalidRequest, "phases[1].end.speed_mps: 9.0 m/s is outside (0, "),
])
def test_bad_phase_requests_on_other_robots_name_the_field(robot, fields, error, text):
    doc = {"payload_kg": 2.0, "phases": [dict(ph) for ph in LIFT_THEN_THROW["phases"]]}
    for key, value in fields.items():
        if key.startswith("phases["):
            doc["phases"][int(key[7])][key.split(".", 1)[1]] = value
        else:
            doc[key] = value
    with pytest.raises(error) as exc:
        PlanRequest.from_dict(doc).validated(planner_robot(shipped_robot(robot)))
    assert text in str(exc.value)


def test_lift_to_a_via_point_then_throw(planar4, lift_then_throw):
    req, plan = lift_then_throw
    assert plan.ok, plan.message
    robot = planar4.robot
    L = np.asarray(robot.lengths_m)
    opts = planar4.options
    e_q, e_qd = interval_error(plan, robot)
    assert e_q <= opts.max_interval_error_q_rad and e_qd <= opts.max_interval_error_qd_rad_s
    assert plan.q.shape[1] == 4 and len(plan.t) - 1 == req.grid + opts.brake_grid
    t_via, t_release = continuous_at_phase_ends(plan, req)
    # the via point: reached, passed at speed (not a stop)
    at = plan.sample_many(np.array([t_via]))
    assert np.hypot(*(fk(at["q"], L)[0] - np.array(VIA_M))) < 1e-4
    assert np.hypot(*ee_velocity(at["q"], at["qd"], L)[0]) > 0.5
    # the release: along 45 deg, fast; then braked to rest
    rel = plan.sample_many(np.array([t_release]))
    v = ee_velocity(rel["q"], rel["qd"], L)[0]
    assert abs(math.degrees(math.atan2(v[1], v[0])) - 45.0) < 1e-3
    assert np.hypot(*v) > 4.0
    assert plan.release_index == sum(ph.grid for ph in req.phases[:2])
    dense = plan.dense()
    assert np.max(np.abs(dense["qd"][-1])) < 1e-6
    assert np.all(dense["q"] >= robot.q_min - 2e-3) and np.all(dense["q"] <= robot.q_max + 2e-3)
    assert np.all(np.abs(dense["qd"]) <= robot.qd_max + 1e-9) and np.all(np.abs(dense["u"]) <= robot.u_max + 1e-9)
    report = plan.metrics["phases"]
    assert [r["end"] for r in report] == ["via", "release"] and report[0]["target_error_m"] < 1e-4


R_SPATIAL = (2**-0.5, 0.0, 2**-0.5)
PANDA_VIA_M = (0.4, 0.0, 0.6)
PANDA_LIFT_THEN_THROW = {
    "payload_kg": 1.0,
    "phases": [
        {"task": "strong", "grid": 6, "duration_s": [0.3, 3.0], "end": {"type": "via", "target_m": list(PANDA_VIA_M)}},
        {"task": "fast", "grid": 8, "duration_s": [0.3, 3.0],
         "end": {"type": "release", "direction": list(R_SPATIAL), "speed_mps": 2.0}},
    ],
}


def test_panda_lifts_to_a_via_point_then_throws():
    """The Panda: 3-D via target, release along (1, 0, 1)/sqrt(2) at 2 m/s (three rows: the two
    normals of r and r'pd = speed), then braked to rest; the URDF dynamics' FK checks the plan."""
    model = shipped_robot("panda")
    planner = Planner(robot=model, options=PlannerOptions(passes=("fatrop",)))
    req = PlanRequest.from_dict(PANDA_LIFT_THEN_THROW).validated(planner.robot)
    assert req.task == "fast" and req.release_direction == R_SPATIAL and len(req.start_q_rad) == 7
    plan = planner.plan(req)
    assert plan.ok, plan.message
    robot = planner.robot
    e_q, e_qd = interval_error(plan, robot)
    assert e_q <= planner.options.max_interval_error_q_rad and e_qd <= planner.options.max_interval_error_qd_rad_s
    fk = model.dynamics().fk
    t_via, t_release = continuous_at_phase_ends(plan, req)

    def ee_vel(q: np.ndarray, qd: np.ndarray, h: float = 1e-6) -> np.ndarray:
        return (np.asarray(fk(q + h * qd)).ravel() - np.asarray(fk(q - h * qd)).ravel()) / (2 * h)

    at = plan.sample_many(np.array([t_via]))
    assert np.linalg.norm(np.asarray(fk(at["q"][0])).ravel() - np.array(PANDA_VIA_M)) < 1e-4
    assert np.linalg.norm(ee_vel(at["q"][0], at["qd"][0])) > 0.3     # passed moving
    rel = plan.sample_many(np.array([t_release]))
    v = ee_vel(rel["q"][0], rel["qd"][0])
    assert np.linalg.norm(v) == pytest.approx(2.0, abs=1e-4)
    assert np.linalg.norm(v / np.linalg.norm(v) - np.array(R_SPATIAL)) < 1e-4
    dense = plan.dense()
    assert np.max(np.abs(dense["qd"][-1])) < 1e-6
    assert np.all(dense["q"] >= robot.q_min - 2e-3) and np.all(dense["q"] <= robot.q_max + 2e-3)
    report = plan.metrics["phases"]
    assert [r["end"] for r in report] == ["via", "release"] and report[1]["release_direction_error_deg"] < 1e-3
    assert plan.metrics["release"]["direction_error_deg"] < 1e-3
