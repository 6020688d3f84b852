"""The project's JSON message schemas: what they accept, and errors that name the field."""

from __future__ import annotations

import json

import pytest

import msgs_json

VALID_REQUEST = {
    "request_id": "r1", "task": "strong", "payload_kg": 6.0, "start_q_rad": [0.0, 0.0, 0.0],
    "target_m": [0.0, 0.86], "grid": 20, "external_force_n": [0.0, 0.0],
    "weights": {"R_t": 5.0, "R_u": [5.0, 5.0, 5.0], "R_v": 1e6, "R_pf": 50.0, "R_pv": 50.0},
    "max_duration_s": 6.0,
}


def test_schemas_are_draft_2020_12_and_check():
    for name in ("planning_request", "planning_result", "node_status"):
        schema = json.loads((msgs_json.SCHEMA_DIR / f"{name}.schema.json").read_text())
        assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        msgs_json._validator(name)  # raises if the schema itself is invalid (check_schema)


def test_full_request_round_trips():
    text = msgs_json.encode("planning_request", VALID_REQUEST)
    assert msgs_json.decode("planning_request", text) == VALID_REQUEST


def test_minimal_request_is_only_an_id():
    assert msgs_json.decode("planning_request", '{"request_id": "x"}') == {"request_id": "x"}


@pytest.mark.parametrize(
    ("patch", "field"),
    [
        ({"task": "jump"}, "$.task"),
        ({"payload_kg": -1.0}, "$.payload_kg"),
        ({"payload_kg": "6"}, "$.payload_kg"),
        ({"grid": 1000}, "$.grid"),
        ({"grid": 2}, "$.grid"),
        ({"grid": 20.5}, "$.grid"),
        ({"start_q_rad": []}, "$.start_q_rad"),
        ({"target_m": [0.0, "a"]}, "$.target_m[1]"),
        ({"weights": {"R_u": []}}, "$.weights.R_u"),
        ({"target_m": [0.0, 0.1, 0.2, 0.3]}, "$.target_m"),
        ({"weights": {"R_x": 1.0}}, "$.weights"),
        ({"colour": "red"}, "$"),
        ({"max_duration_s": 0.0}, "$.max_duration_s"),
    ],
)
def test_bad_request_names_the_field(patch, field):
    bad = {**VALID_REQUEST, **patch}
    with pytest.raises(msgs_json.MessageError) as info:
        msgs_json.decode("planning_request", json.dumps(bad))
    assert info.value.field == field


@pytest.mark.parametrize(("fields", "name"), [
    ({"start_q_rad": [0.0, 0.0]}, "start_q_rad"),
    ({"target_m": [0.0, 0.8, 0.1]}, "target_m"),
    ({"weights": {"R_u": [1.0, 2.0]}}, "R_u"),
])
def test_sizes_the_schema_leaves_to_the_robot_are_refused_by_the_planner(fields, name):
    """The schema takes 1-64 joints and 2-3 task-space values (any robot, issue 15); the planner
    node's parser sizes them by its robot (here the reference arm) and names the field."""
    from purpose_planner.errors import InvalidRequest
    from purpose_planner.node import _default_parse_request

    msgs_json.validate("planning_request", {"request_id": "x", **fields})  # valid as JSON
    with pytest.raises(InvalidRequest, match=name):
        _default_parse_request(fields)


def test_missing_request_id_is_refused():
    with pytest.raises(msgs_json.MessageError, match="request_id"):
        msgs_json.decode("planning_request", '{"task": "fast"}')


def test_nan_and_malformed_json_are_refused():
    with pytest.raises(msgs_json.MessageError, match="non-finite"):
        msgs_json.decode("planning_request", '{"request_id": "a", "payload_kg": NaN}')
    with pytest.raises(msgs_json.MessageError, match="not valid JSON"):
        msgs_json.decode("planning_request", '{"request_id": ')
    with pytest.raises(msgs_json.MessageError, match=r"\$\.target_m\[1\]: non-finite") as err:
        msgs_json.encode("planning_request", {"request_id": "a", "target_m": [0.0, float("inf")]})
    assert err.value.field == "$.target_m[1]"


def test_result_and_status_schemas():
    result = {"request_id": "r1", "status": "ok", "ok": True, "message": "ok", "solve_time_s": 1.5,
              "metrics": {"duration_s": 3.2, "peak_abs_torque_nm": [27.0, 10.0, 3.0], "rms_torque_nm": 11.0,
                          "ee_final_position_m": [0.0, 0.86], "ee_final_velocity_mps": [0.0, 0.0],
                          "extra": {"anything": [1, 2]}}}
    assert msgs_json.decode("planning_result", msgs_json.encode("planning_result", result)) == result
    with pytest.raises(msgs_json.MessageError) as info:
        msgs_json.validate("planning_result", {**result, "status": "Not OK"})
    assert info.value.field == "$.status"
    with pytest.raises(msgs_json.MessageError) as info:
        msgs_json.validate("planning_result", {**result, "metrics": {"peak_abs_torque_nm": []}})
    assert info.value.field == "$.metrics.peak_abs_torque_nm"
    with pytest.raises(msgs_json.MessageError) as info:  # task space: 2 (planar) or 3 (spatial)
        msgs_json.validate("planning_result", {**result, "metrics": {"ee_final_position_m": [0.0, 0.1, 0.2, 0.3]}})
    assert info.value.field == "$.metrics.ee_final_position_m"
    spatial = {**result, "metrics": {"peak_abs_torque_nm": [1.0] * 7, "ee_final_position_m": [0.5, 0.0, 0.4]}}
    msgs_json.validate("planning_result", spatial)  # a 7-joint spatial arm's result
    status = {"node": "planner", "state": "ready", "stamp_s": 1.0, "queue_length": 0, "queue_depth": 4,
              "current_request_id": None, "counters": {"received": 3}}
    assert msgs_json.validate("node_status", status) is status
    with pytest.raises(msgs_json.MessageError) as info:
        msgs_json.validate("node_status", {**status, "state": "sleeping"})
    assert info.value.field == "$.state"
