"""Stages with their own purpose (issue 16 item 1): requests with ``phases`` solved as one
optimisation. Bad phase files and requests are refused naming the field; the reference example
(lift 2 kg strongly to a pose at rest, then throw it fast at 45 deg and brake) and a via-point
problem are planned, and checked on the dense plan with this file's own kinematics: the state and
torque continuous across the phase boundaries, every phase's end condition met, the limits held,
the interval error within the tolerance of the other tasks, one trajectory for the tracker."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from purpose_planner import __main__ as cli
from purpose_planner.errors import InfeasibleTarget, InvalidRequest
from purpose_planner.phases import EXAMPLES, load_request
from purpose_planner.planner import Planner, interval_error
from purpose_planner.tasks import PlannerOptions, PlanRequest
from purpose_robot.description import REFERENCE_ROBOT
from purpose_robot.envelope import envelope_excess

EXAMPLE = EXAMPLES / "lift_then_throw.json"
L = np.asarray(REFERENCE_ROBOT.lengths_m)
# A via-point problem: strong through a point (any speed), then strong to rest above it.
VIA_REQUEST = {
    "payload_kg": 2.0,
    "phases": [
        {"task": "strong", "grid": 8, "duration_s": [0.3, 2.5], "end": {"type": "via", "target_m": [0.6, 0.2]}},
        {"task": "strong", "grid": 8, "duration_s": [0.3, 2.5], "end": {"type": "rest", "target_m": [0.2, 0.75]}},
    ],
}


def fk(q: np.ndarray) -> np.ndarray:
    """EE position of joint angles (n, 3), this file's own: p = sum L_i (sin a_i, -cos a_i)."""
    a = np.cumsum(np.atleast_2d(q), axis=1)
    return np.stack([(L * np.sin(a)).sum(axis=1), -(L * np.cos(a)).sum(axis=1)], axis=1)


def ee_velocity(q: np.ndarray, qd: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """EE velocity by central differences of fk along qd."""
    return (fk(q + h * qd) - fk(q - h * qd)) / (2 * h)


@pytest.fixture(scope="module")
def planner() -> Planner:
    return Planner()


@pytest.fixture(scope="module")
def example(planner):
    req = PlanRequest.from_dict(load_request(EXAMPLE)).validated()
    return req, planner.plan(req)


@pytest.fixture(scope="module")
def via(planner):
    req = PlanRequest.from_dict(json.loads(json.dumps(VIA_REQUEST))).validated()
    return req, planner.plan(req)


def boundaries(req: PlanRequest, plan) -> list[float]:
    ends = np.cumsum([ph.grid for ph in req.phases])
    return [float(plan.t[k]) for k in ends]


# --- bad input -----------------------------------------------------------------------------

def phase(**kw):
    base = {"task": "strong", "grid": 6, "end": {"type": "rest", "target_m": [0.3, 0.3]}}
    base.update(kw)
    return base


@pytest.mark.parametrize("doc, error, text", [
    ({"phases": []}, InvalidRequest, "phases: expected a list of 1 to 6"),
    ({"phases": [phase()] * 7}, InvalidRequest, "phases: expected a list of 1 to 6"),
    ({"phases": "strong"}, InvalidRequest, "phases: expected a list"),
    ({"phases": [phase(task="jump")]}, InvalidRequest, "phases[0].task: expected one of"),
    ({"phases": [phase(colour=1)]}, InvalidRequest, "phases[0].colour: unknown field"),
    ({"phases": [{"task": "strong"}]}, InvalidRequest, "phases[0].end: missing"),
    ({"phases": [phase(end={"type": "hover"})]}, InvalidRequest, "phases[0].end.type: expected one of"),
    ({"phases": [phase(end={"type": "rest"})]}, InvalidRequest, "phases[0].end.target_m: a 'rest' end needs"),
    ({"phases": [phase(end={"type": "rest", "target_m": [0.3]})]}, InvalidRequest, "phases[0].end.target_m: expected"),
    ({"phases": [phase(end={"type": "release", "angle_deg": 45}), phase()]}, InvalidRequest,
     "phases[0].end: a release ends the last phase only"),
    ({"phases": [phase(end={"type": "via", "target_m": [0.3, 0.3]})]}, InvalidRequest,
     "phases[0].end: the last phase ends at rest or with a release"),
    ({"phases": [phase(end={"type": "release"})]}, InvalidRequest, "phases[0].end.angle_deg: a release needs"),
    ({"phases": [phase(end={"type": "release", "angle_deg": 200})]}, InvalidRequest, "outside [-180, 180]"),
    ({"phases": [phase(end={"type": "release", "angle_deg": 45, "speed_mps": 6})]}, InvalidRequest,
     "phases[0].end.speed_mps: 6.0 m/s is outside"),
    ({"phases": [phase(end={"type": "rest", "target_m": [0.3, 0.3], "angle_deg": 3})]}, InvalidRequest,
     "angle_deg and speed_mps belong to a release end"),
    ({"phases": [phase(end={"type": "rest", "target_m": [0.0, 0.9]})]}, InfeasibleTarget, "beyond the arm's reach"),
    ({"phases": [phase(end={"type": "rest", "target_m": [0.0, 0.86]})]}, InfeasibleTarget, "is at full reach"),
    ({"phases": [phase(grid=1)]}, InvalidRequest, "phases[0].grid: expected an integer in [2, 40]"),
    ({"phases": [phase(grid=2.5)]}, InvalidRequest, "phases[0].grid: expected an integer"),
    ({"phases": [phase(grid=40), phase(grid=40), phase(grid=40)]}, InvalidRequest, "120 intervals in all"),
    ({"phases": [phase(duration_s=[2.0, 1.0])]}, InvalidRequest, "phases[0].duration_s: expected [min, max]"),
    ({"phases": [phase(duration_s=[0.3, math.inf])]}, InvalidRequest, "phases[0].duration_s[1]: must be finite"),
    ({"phases": [phase(weights={"R_pf": -1})]}, InvalidRequest, "phases[0].weights.R_pf: must be >= 0"),
    ({"phases": [phase(weights={"R_x": 1})]}, InvalidRequest, "phases[0].weights:"),
    ({"phases": [phase(initial_guess={"colour": 1})]}, InvalidRequest, "phases[0].initial_guess.colour: unknown"),
    ({"phases": [phase(initial_guess={"duration_s": 99.0})]}, InvalidRequest,
     "phases[0].initial_guess.duration_s: 99.0 s is outside"),
    ({"phases": [1]}, InvalidRequest, "phases[0]: expected an object"),
    ({"phases": [phase()], "grid": 20}, InvalidRequest, "grid: not used with phases"),
    ({"phases": [phase()], "weights": {"R_pf": 1}}, InvalidRequest, "weights: not used with phases"),
    ({"phases": [phase()], "force_margin_m": 0.05}, InvalidRequest, "force_margin_m: not used with phases"),
    ({"phases": [phase()], "task": "fast"}, InvalidRequest, "task: with phases it is derived"),
    ({"phases": [phase()], "direction_mode": "toward_target"}, InvalidRequest, "no phase has a motion-direction"),
])
def test_bad_phases_are_refused_naming_the_field(doc, error, text):
    with pytest.raises(error) as exc:
        PlanRequest.from_dict(doc).validated()
    assert text in str(exc.value)


@pytest.mark.parametrize("content, text", [
    (None, "cannot read it"),
    ("{not json", "not JSON"),
    ('{"task": "strong"}', 'expected a request object with "phases"'),
    ('[{"task": "strong", "end": {"type": "release", "angle_deg": 45}}, {"end": {"type": "rest"}}]',
     "phases[0].end: a release ends the last phase only"),
])
def test_bad_phase_files_exit_2_with_a_clear_message(tmp_path, capsys, content, text):
    path = tmp_path / "phases.json"
    if content is not None:
        path.write_text(content)
    assert cli.main(["plan", "--phases", str(path)]) == cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert text in err and "Traceback" not in err


def test_cli_phases_excludes_task_and_task_is_required_without_it(capsys):
    assert cli.main(["plan", "--phases", str(EXAMPLE), "--task", "fast"]) == cli.EXIT_BAD_INPUT
    assert "--task and --grid are not used with --phases" in capsys.readouterr().err
    assert cli.main(["plan"]) == cli.EXIT_BAD_INPUT
    assert "--task is required" in capsys.readouterr().err


def test_example_is_a_valid_request_for_the_schema_and_the_node():
    """The planner node decodes requests against planning_request.schema.json and parses them with
    PlanRequest.from_dict: the example passes both, with its derived task, grid and no target."""
    from msgs_json import MessageError
    from purpose_planner.node import _default_parse_request, decode_request

    doc = {"request_id": "lift-throw", **json.loads(EXAMPLE.read_text())}
    decoded = decode_request(json.dumps(doc))
    req = _default_parse_request({k: v for k, v in decoded.items() if k != "request_id"})
    assert req.phases is not None and len(req.phases) == 2
    assert (req.task, req.grid) == ("fast", sum(ph["grid"] for ph in doc["phases"]))
    bad = json.loads(json.dumps(doc))
    bad["phases"][0]["end"]["type"] = "hover"
    with pytest.raises(MessageError):
        decode_request(json.dumps(bad))


# --- the reference example ---------------------------------------------------------------

def test_example_is_ok_and_within_the_tolerances_of_the_other_tasks(example):
    req, plan = example
    assert plan.ok, plan.message
    opts = PlannerOptions()
    eq, eqd = interval_error(plan, REFERENCE_ROBOT)
    assert eq <= opts.max_interval_error_q_rad and eqd <= opts.max_interval_error_qd_rad_s
    # one transcription: lift (12), throw (20) and the fast task's braking (brake_grid)
    assert len(plan.t) - 1 == req.grid + opts.brake_grid
    assert plan.release_index == req.grid


def test_example_is_continuous_across_the_phase_boundaries(example):
    """Left and right limits at each boundary from the two intervals' own polynomials agree."""
    req, plan = example
    for tb in boundaries(req, plan)[:-1]:
        left = plan.sample_many(np.array([tb - 1e-9]))
        right = plan.sample_many(np.array([tb + 1e-9]))
        for key, tol in (("q", 1e-6), ("qd", 1e-5), ("u", 1e-4)):
            assert np.max(np.abs(left[key] - right[key])) < tol, (tb, key)


def test_example_meets_each_phase_end_condition_on_the_dense_plan(example):
    req, plan = example
    lift, throw = req.phases
    t_lift, t_release = boundaries(req, plan)
    dense = plan.dense()
    for tb, ph in ((t_lift, lift), (t_release, throw)):
        lo, hi = ph.duration_s
        assert lo - 1e-9 <= tb - (0.0 if ph is lift else t_lift) <= hi + 1e-9
    # the lift ends at its target at rest
    at = plan.sample_many(np.array([t_lift]))
    assert np.hypot(*(fk(at["q"])[0] - np.array(lift.end.target_m))) < 1e-4
    assert np.max(np.abs(at["qd"])) < 1e-6
    # the throw releases along 45 deg, fast (the reference fast task reaches 4.76 m/s from hanging)
    rel = plan.sample_many(np.array([t_release]))
    v = ee_velocity(rel["q"], rel["qd"])[0]
    assert abs(math.degrees(math.atan2(v[1], v[0])) - 45.0) < 1e-3
    assert np.hypot(*v) > 4.0
    assert np.hypot(*v) == pytest.approx(plan.metrics["release"]["speed_mps"], rel=1e-4)
    # the whole plan ends at rest, and the strong lift is slow next to the throw
    assert np.max(np.abs(dense["qd"][-1])) < 1e-6
    speed = np.hypot(*ee_velocity(dense["q"], dense["qd"]).T)
    assert speed[dense["t"] <= t_lift].max() < 0.5 * speed.max()


def test_example_dense_plan_is_within_the_limits(example):
    _, plan = example
    dense = plan.dense()
    r = REFERENCE_ROBOT
    assert np.all(dense["q"] >= r.q_min - 2e-3) and np.all(dense["q"] <= r.q_max + 2e-3)
    assert np.all(np.abs(dense["qd"]) <= r.qd_max + 1e-9)
    assert np.all(np.abs(dense["u"]) <= r.u_max + 1e-9)
    k = np.array([a.spring_stiffness_nm_rad for a in r.actuators])
    w = dense["qd"] + plan.torque_rate_many(dense["t"]) / k
    assert np.all(envelope_excess(r, dense["u"], w, dense["qdd"]) <= 1e-6)


def test_the_tracker_gets_the_whole_motion_as_one_trajectory(example):
    from purpose_control.reference import Reference
    from purpose_planner.node import to_joint_trajectory, trajectory_arrays

    _, plan = example
    ref = Reference.from_joint_trajectory(to_joint_trajectory(trajectory_arrays(plan)))
    dense = plan.dense()
    assert ref.t_s[-1] == pytest.approx(plan.duration_s, abs=1.5e-3)
    np.testing.assert_allclose(ref.q, dense["q"], atol=1e-9)


# --- a via point -------------------------------------------------------------------------

def test_via_point_is_passed_moving_and_the_plan_is_continuous(via):
    req, plan = via
    assert plan.ok, plan.message
    t_via, t_end = boundaries(req, plan)
    at = plan.sample_many(np.array([t_via]))
    assert np.hypot(*(fk(at["q"])[0] - np.array(req.phases[0].end.target_m))) < 1e-4
    assert np.hypot(*ee_velocity(at["q"], at["qd"])[0]) > 0.05      # not a stop: a via point
    left, right = plan.sample_many(np.array([t_via - 1e-9])), plan.sample_many(np.array([t_via + 1e-9]))
    for key, tol in (("q", 1e-6), ("qd", 1e-5), ("u", 1e-4)):
        assert np.max(np.abs(left[key] - right[key])) < tol, key
    end = plan.sample_many(np.array([t_end]))
    assert np.hypot(*(fk(end["q"])[0] - np.array(req.phases[1].end.target_m))) < 1e-4
    assert np.max(np.abs(end["qd"])) < 1e-6
    report = plan.metrics["phases"]
    assert [r["end"] for r in report] == ["via", "rest"]
    assert all(r["target_error_m"] < 1e-4 for r in report)


def test_example_file_runs_from_the_cli(tmp_path, capsys, monkeypatch, planner, example):
    """``plan --phases FILE`` writes a schema-valid plan (on the fixture's planner: its NLP is built)."""
    import purpose_planner.planner as planner_mod

    del example
    monkeypatch.setattr(planner_mod, "Planner", lambda *a, **kw: planner)
    out = tmp_path / "plan.json"
    assert cli.main(["plan", "--phases", str(EXAMPLE), "--out", str(out)]) == cli.EXIT_OK
    text = capsys.readouterr().out
    assert "phase 0 (strong, rest)" in text and "phase 1 (fast, release)" in text
    doc = json.loads(Path(out).read_text())
    assert doc["task"] == "fast" and len(doc["metrics"]["phases"]) == 2


def test_phase_plans_and_requests_are_never_warm_started(planner, example):
    """The node keeps its last ok plan per (task, grid, degree): the example's plan (fast, 32) has
    the shape of a fast grid-32 plan but not its phases, so it must not warm-start one."""
    req, plan = example
    assert "phases" in planner._warm_start_unusable(None, PlanRequest(task="fast", grid=32).validated(), plan)
    assert "phases" in planner._warm_start_unusable(None, req, plan)


def test_the_node_service_serves_a_phases_request_with_the_real_planner(planner, example):
    """The planner node's ROS-free service (schema check, parse, solve, schema-valid result, one
    trajectory) with the real planner (its NLP already built by the fixture) and the example."""
    from purpose_planner.node import PlannerService, _default_parse_request

    _, plan = example
    results, trajs, replans = [], [], []
    svc = PlannerService(planner, results.append, lambda rid, a: trajs.append((rid, a)), _default_parse_request,
                         on_plan=lambda r, p: replans.append(r), replan_default=True)
    doc = {"request_id": "lift-throw", **json.loads(EXAMPLE.read_text())}
    refused = svc.submit(json.dumps({**doc, "replan": True}))     # the re-planning loop knows 3 tasks
    assert refused is not None and refused["status"] == "invalid_request"
    assert "replan: not available with phases" in refused["message"]
    assert svc.submit(json.dumps(doc)) is None
    res = svc.process_one()
    assert replans == []        # the node re-plans by default here, but not a phases plan
    assert res["ok"] and res["task"] == "fast", res
    assert [ph["end"] for ph in res["metrics"]["phases"]] == ["rest", "release"]
    assert res["metrics"]["release"]["speed_mps"] == pytest.approx(plan.metrics["release"]["speed_mps"], rel=1e-6)
    (rid, arrays), = trajs
    assert rid == "lift-throw"
    assert arrays["t_s"][-1] == pytest.approx(plan.duration_s, abs=1.5e-3)


def test_a_phases_request_survives_its_dict_round_trip():
    """plan.request is PlanRequest.to_dict(): it reads back as the same request (the phases' Table I
    weights written out explicitly)."""
    req = PlanRequest.from_dict(load_request(EXAMPLE)).validated()
    back = PlanRequest.from_dict(req.to_dict()).validated()
    assert back.to_dict() == req.to_dict()
    assert [ph.task_weights for ph in back.phases] == [ph.task_weights for ph in req.phases]
    assert (back.task, back.grid, back.target_m, back.payload) == (req.task, req.grid, req.target_m, req.payload)


def test_a_release_at_a_given_speed_and_angle(planner):
    """A release end with speed_mps: the EE leaves at exactly that speed along angle_deg (this
    file's kinematics on the plan), then the braking brings the arm to rest."""
    req = PlanRequest.from_dict({"payload_kg": 2.0, "phases": [
        {"task": "fast", "grid": 12, "duration_s": [0.3, 3.0],
         "end": {"type": "release", "angle_deg": 60.0, "speed_mps": 3.0}}]}).validated()
    plan = planner.plan(req)
    assert plan.ok, plan.message
    at = plan.sample_many(np.array([plan.t[plan.release_index]]))
    v = ee_velocity(at["q"], at["qd"])[0]
    assert np.hypot(*v) == pytest.approx(3.0, abs=1e-4)
    assert math.degrees(math.atan2(v[1], v[0])) == pytest.approx(60.0, abs=1e-3)
    assert np.max(np.abs(plan.qd[-1])) < 1e-6
