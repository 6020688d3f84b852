"""Parameters declared once and checked always (issue 18): the rules of a table, the nodes'
refusals at start (range, type, unknown names), read-only at run time, run_stack's children
checked against the tables before anything starts, and docs/parameters.md up to date."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from purpose_ros import localhost

localhost.configure()

from purpose_ros.params import InvalidParameter, Param, check_override  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

DOMAIN_ID = 230  # this file's own (Fast DDS admits 0-232)


def test_a_rule_refuses_what_is_outside_it_and_names_the_parameter():
    rate = Param("rate_hz", 50.0, "a rate (Hz)", low=0.1, high=1000.0)
    assert rate.check(0.1) == 0.1 and rate.check(1000.0) == 1000.0  # inclusive
    for bad in (0.0, -1.0, 1000.5, math.nan, math.inf):
        with pytest.raises(InvalidParameter, match="rate_hz"):
            rate.check(bad)
    weights = Param("w", [1.0, 1.0, 1.0], "weights", low=0.0, length=3)
    assert weights.check([0.0, 2.0, 3.0]) == [0.0, 2.0, 3.0]
    with pytest.raises(InvalidParameter, match="3 values"):
        weights.check([1.0, 2.0])
    with pytest.raises(InvalidParameter, match=">= 0"):
        weights.check([1.0, -2.0, 3.0])
    mode = Param("mode", "a", "a mode", choices=("a", "b"))
    with pytest.raises(InvalidParameter, match="one of 'a', 'b'"):
        mode.check("c")


def test_an_override_is_parsed_as_rclpy_types_it():
    from purpose_control.node import PARAMETERS as TRACKER

    assert check_override(TRACKER, "payload_kg", "6.0") == 6.0
    with pytest.raises(InvalidParameter, match="expects float"):  # rclpy refuses an int for a double
        check_override(TRACKER, "payload_kg", "6")
    with pytest.raises(InvalidParameter, match=r"in \[0, 20\]"):
        check_override(TRACKER, "payload_kg", "25.0")
    with pytest.raises(InvalidParameter, match="finite"):
        check_override(TRACKER, "payload_kg", ".nan")
    with pytest.raises(InvalidParameter, match="did you mean 'payload_kg'"):
        check_override(TRACKER, "payload_kgg", "6.0", "tracker")
    with pytest.raises(InvalidParameter, match="3 values"):
        check_override(TRACKER, "q_position", "[1.0, 2.0]")
    assert check_override(TRACKER, "delay_compensation", "false") is False
    assert check_override(TRACKER, "use_sim_time", "true") is True  # rclpy's own


@pytest.mark.parametrize("argv", [
    [], ["--sim-time"], ["--lockstep"], ["--separate-loops"], ["--sim-time", "--separate-loops"],
    ["--task", "fast", "--payload", "2.5"], ["--replan", "--replan-rate", "10", "--replan-lead", "0.6"],
    ["--command-delay", "2", "--no-delay-compensation"], ["--rt-priority", "0"], ["--substeps", "10"],
    ["--compiled-planner"], ["--start", "0.1", "0.2", "0.3"], ["--markers"], ["--markers", "--separate-loops"],
])
def test_every_parameter_run_stack_passes_is_in_its_nodes_table(argv):
    from purpose_tools import stack as run_stack

    args = run_stack.parse_args(argv)
    run_stack.check_child_parameters(run_stack.child_commands(args, run_stack.build_request(args, "t")))


def test_run_stack_refuses_a_child_parameter_the_node_does_not_have():
    from purpose_tools import stack as run_stack

    args = run_stack.parse_args([])
    cmds = run_stack.child_commands(args, run_stack.build_request(args, "t"))
    good = dict(cmds)
    cmds["rt_host"] = cmds["rt_host"] + ["-p", "tracker:status_rate_hz:=0.0"]
    with pytest.raises(InvalidParameter, match="status_rate_hz"):
        run_stack.check_child_parameters(cmds)
    cmds = dict(good, rt_host=good["rt_host"] + ["-p", "substepz:=5"])  # global: neither node has it
    with pytest.raises(InvalidParameter, match="substepz"):
        run_stack.check_child_parameters(cmds)
    cmds = dict(good, rt_host=good["rt_host"] + ["-p", "substeps:=5"])  # global, the driver's: fine
    run_stack.check_child_parameters(cmds)
    cmds = dict(good, planner=good["planner"] + ["-p", "replan_method:=fast"])
    with pytest.raises(InvalidParameter, match="'full', 'rti'"):
        run_stack.check_child_parameters(cmds)


@pytest.fixture
def context():
    import rclpy
    from rclpy.context import Context

    ctxs = []

    def make(*overrides: str):
        ctx = Context()
        args = ["--ros-args"] + [x for o in overrides for x in ("-p", o)]
        rclpy.init(args=args, context=ctx, domain_id=DOMAIN_ID)
        ctxs.append(ctx)
        return ctx

    yield make
    for ctx in ctxs:
        rclpy.shutdown(context=ctx)


def test_the_tracker_refuses_a_bad_value_and_an_unknown_name_at_start(context):
    from purpose_control.node import TrackerNode

    for override, message in (("stale_state_timeout_s:=-1.0", "stale_state_timeout_s must be in"),
                              ("payload_kg:=.nan", "payload_kg must be in"),
                              ("payload_kgg:=6.0", "unknown parameter.*'payload_kgg'")):
        with pytest.raises(InvalidParameter, match=message):
            TrackerNode(context=context(override))


def test_a_running_node_refuses_a_live_change_of_a_start_only_parameter(context):
    from rclpy.parameter import Parameter

    from sea_driver_sim.node import SeaDriverNode

    node = SeaDriverNode(context=context())
    try:
        before = node.get_parameter("diagnostics_rate_hz").value
        [result] = node.set_parameters([Parameter("diagnostics_rate_hz", value=10.0)])
        assert not result.successful and "read-only" in result.reason
        assert node.get_parameter("diagnostics_rate_hz").value == before
        described = node.describe_parameter("substeps")
        assert described.read_only and described.integer_range[0].from_value == 1
        assert "in [1, 100]" in described.additional_constraints
    finally:
        node.sim.close()
        node.destroy_node()


def test_the_driver_refuses_an_unknown_name_alone_but_not_in_the_rt_host(context):
    from sea_driver_sim.node import SeaDriverNode

    with pytest.raises(InvalidParameter, match="did you mean 'substeps'"):
        SeaDriverNode(context=context("substepz:=5"))
    node = SeaDriverNode(in_process_controller=True, context=context("estimate_payload:=false"))  # the tracker's
    node.sim.close()
    node.destroy_node()


def test_the_parameter_document_is_generated_from_the_tables():
    from purpose_tools import parameter_docs

    assert parameter_docs.main(["--check"]) == 0
    text = parameter_docs.render(parameter_docs.node_tables())
    assert "| `status_rate_hz` | `50.0` | in [0.1, 1000] | yes |" in text
