"""Parameters declared once and checked always (issue 18): the rules of a table, the nodes'
refusals at start (range, type, unknown names), each node's typed options object equal to its
table, live sets applied or refused in process (tests/test_param_live.py does it over ROS on a
running node), run_stack's children checked against the tables before anything starts, and
docs/parameters.md up to date."""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass, fields
from pathlib import Path

import pytest

from purpose_ros import localhost

localhost.configure()

from purpose_ros.params import (  # noqa: E402
    InvalidParameter,
    Param,
    build,
    check_override,
    options_of,
    refuse_start,
    watch_live,
)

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
    with pytest.raises(InvalidParameter, match=">= 0"):  # (the count is the robot's: checked at start)
        check_override(TRACKER, "q_position", "[1.0, -2.0]")
    assert check_override(TRACKER, "delay_compensation", "false") is False
    assert check_override(TRACKER, "use_sim_time", "true") is True  # rclpy's own


@pytest.mark.parametrize("argv", [
    [], ["--sim-time"], ["--lockstep"], ["--separate-loops"], ["--sim-time", "--separate-loops"],
    ["--task", "fast", "--payload", "2.5"], ["--replan", "--replan-rate", "10", "--replan-lead", "0.6"],
    ["--command-delay", "2", "--no-delay-compensation"], ["--rt-priority", "0"], ["--substeps", "10"],
    ["--compiled-planner"], ["--start", "0.1", "0.2", "0.3"], ["--markers"], ["--markers", "--separate-loops"],
    ["--planner-route", "near_optimal"], ["--planner-route", "near_optimal", "--replan"],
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
        [result] = node.set_parameters([Parameter("substeps", value=20)])
        assert not result.successful and result.reason == "read-only: restart the node to change substeps"
        assert node.get_parameter("substeps").value == 10 and node.params.substeps == 10
        assert node.config.substeps == 10
        described = node.describe_parameter("substeps")
        assert described.integer_range[0].from_value == 1
        assert "in [1, 100]" in described.additional_constraints
        assert "read-only" in described.additional_constraints
        assert "live" in node.describe_parameter("diagnostics_rate_hz").additional_constraints
    finally:
        node.sim.close()
        node.destroy_node()


def test_a_live_set_on_the_driver_takes_effect_and_a_refused_one_keeps_the_old_value(context):
    from rclpy.parameter import Parameter

    from sea_driver_sim.node import SeaDriverNode

    node = SeaDriverNode(context=context())
    try:
        assert node._diag_every == 10  # 100 Hz of 1 kHz
        [ok] = node.set_parameters([Parameter("diagnostics_rate_hz", value=10.0)])
        assert ok.successful, ok.reason
        assert node._diag_every == 100 and node.params.diagnostics_rate_hz == 10.0
        [ok] = node.set_parameters([Parameter("diagnostics_rate_hz", value=20)])  # an int: ros2 param set's 20
        assert ok.successful, ok.reason
        assert node._diag_every == 50 and node.get_parameter("diagnostics_rate_hz").value == 20.0
        for bad, words in ((0.0, "Min: 0.1"), (5000.0, "Max: 1000.0"), (math.nan, "out of range"),
                           ("fast", "Wrong parameter type")):
            [r] = node.set_parameters([Parameter("diagnostics_rate_hz", value=bad)])
            assert not r.successful and words in r.reason, (bad, r.reason)
            assert node._diag_every == 50 and node.get_parameter("diagnostics_rate_hz").value == 20.0
        # atomically with a read-only one: nothing of it is applied
        r = node.set_parameters_atomically([Parameter("diagnostics_rate_hz", value=50.0),
                                            Parameter("payload_kg", value=2.0)])
        assert not r.successful and "payload_kg" in r.reason
        assert node._diag_every == 50 and node.params.payload_kg == 0.0
        # log verbosity: live, one of the five severities
        [r] = node.set_parameters([Parameter("log_level", value="debug")])
        assert r.successful and node.get_logger().get_effective_level() == 10  # rclpy's DEBUG
        [r] = node.set_parameters([Parameter("log_level", value="verbose")])
        assert not r.successful and "one of 'debug', 'info', 'warn', 'error', 'fatal'" in r.reason
        assert node.get_logger().get_effective_level() == 10
    finally:
        node.get_logger().set_level(20)  # rclpy's loggers are per name, process-wide
        node.sim.close()
        node.destroy_node()


def test_a_live_set_on_the_marker_node_changes_its_rate_and_its_drawing(context):
    from rclpy.parameter import Parameter

    from purpose_viz.node import VizNode

    node = VizNode(context=context())
    try:
        assert node.timer.timer_period_ns == round(1e9 / 30.0)
        [a, b] = node.set_parameters([Parameter("rate_hz", value=10.0), Parameter("line_width_m", value=0.05)])
        assert a.successful and b.successful, (a.reason, b.reason)
        assert node.timer.timer_period_ns == 100_000_000
        assert node.style.line_width_m == 0.05
        [r] = node.set_parameters([Parameter("ellipse_points", value=4)])  # below 8
        assert not r.successful and "Min: 8" in r.reason and node.style.ellipse_points == 64
        import logging

        [r] = node.set_parameters([Parameter("log_level", value="error")])
        assert r.successful and logging.getLogger("purpose_viz").getEffectiveLevel() == logging.ERROR
        assert node.get_logger().get_effective_level() == 40
        node.set_parameters([Parameter("log_level", value="info")])  # (the logger outlives the node)
        assert logging.getLogger("purpose_viz").getEffectiveLevel() == logging.INFO
    finally:
        node.destroy_node()


def test_a_live_set_on_the_planner_changes_its_status_period_and_the_defaults_for_new_requests(context):
    from rclpy.parameter import Parameter

    from purpose_planner.node import PlannerNode, _default_parse_request

    node = PlannerNode(lambda compiled, cache: object(), _default_parse_request,
                       context=context("warm_up_tasks:=['']"))  # no solver: nothing is planned here
    try:
        assert node._status_timer.timer_period_ns == 500_000_000
        results = node.set_parameters([Parameter("status_period_s", value=0.1),
                                       Parameter("current_state_max_speed_rad_s", value=0.2),
                                       Parameter("current_state_timeout_s", value=2),  # an int: taken as 2.0
                                       Parameter("queue_depth", value=3)])
        assert [r.successful for r in results] == [True, True, True, False], [r.reason for r in results]
        assert results[3].reason == "read-only: restart the node to change queue_depth"
        assert node._status_timer.timer_period_ns == 100_000_000
        assert node.service.max_start_speed_rad_s == 0.2 and node._current_timeout_s == 2.0
        assert node.params.queue_depth == node.service.queue_depth == 4
    finally:
        assert node.shutdown_service()
        node.destroy_node()


@dataclass(frozen=True)
class _Live:
    rate_hz: float = 1.0
    gains: tuple[float, ...] = (1.0, 1.0, 1.0)
    mode: str = "a"
    depth: int = 3


_LIVE_TABLE = (Param("rate_hz", 1.0, "a rate (Hz)", low=0.5, high=10.0, read_only=False),
               Param("gains", [1.0, 1.0, 1.0], "gains", low=0.0, length=3, read_only=False),
               Param("mode", "a", "a mode", choices=("a", "b"), read_only=False),
               Param("depth", 3, "a depth", low=0, high=9))


def test_the_live_set_checks_lists_and_choices_and_hands_old_and_new_options(context):
    import rclpy
    from rclpy.parameter import Parameter

    from purpose_ros.params import declare_all

    node = rclpy.create_node("live_probe", context=context())
    try:
        state = {"now": build(_Live, declare_all(node, _LIVE_TABLE), _LIVE_TABLE)}
        seen = []

        def apply(old, new):
            seen.append((old, new))
            state["now"] = new

        watch_live(node, _LIVE_TABLE, _Live, lambda: state["now"], apply)
        [r] = node.set_parameters([Parameter("gains", value=[1.0, 2.0])])
        assert not r.successful and "gains needs 3 values" in r.reason
        [r] = node.set_parameters([Parameter("gains", value=[1.0, -2.0, 3.0])])
        assert not r.successful and ">= 0" in r.reason
        [r] = node.set_parameters([Parameter("gains", value=[1.0, math.nan, 3.0])])
        assert not r.successful and "finite" in r.reason
        [r] = node.set_parameters([Parameter("mode", value="c")])
        assert not r.successful and "one of 'a', 'b'" in r.reason
        [r] = node.set_parameters([Parameter("depth", value=4)])
        assert not r.successful and r.reason == "read-only: restart the node to change depth"
        assert seen == []
        [r] = node.set_parameters([Parameter("gains", value=[1.0, 2.0, 3.0])])
        assert r.successful, r.reason
        assert seen == [(_Live(), _Live(gains=(1.0, 2.0, 3.0)))]
        assert state["now"].gains == (1.0, 2.0, 3.0) and isinstance(state["now"].gains, tuple)
    finally:
        node.destroy_node()


def test_the_tracker_retunes_its_estimator_live(context):
    """A live set of the estimator's filter constants gives the estimates of an estimator built
    with them (same states in, same force and payload out)."""
    from rclpy.parameter import Parameter

    from purpose_control.estimation import EstimatorOptions, ExternalForceEstimator
    from purpose_control.node import TrackerNode

    node = TrackerNode(in_process=True, context=context())
    try:
        r = node.set_parameters_atomically([Parameter("estimator_gain_per_s", value=5.0),
                                            Parameter("estimator_payload_time_constant_s", value=0.2)])
        assert r.successful, r.reason
        fresh = ExternalForceEstimator(EstimatorOptions(payload_kg=6.0, observer_gain_per_s=5.0,
                                                        payload_time_constant_s=0.2))
        default = ExternalForceEstimator(EstimatorOptions(payload_kg=6.0))
        q, qd = [2.0, 1.0, 0.5], [0.0, 0.0, 0.0]
        for k in range(200):  # a torque offset: a force the observers follow at their own pace
            tau = [40.0 + 3.0, 20.0, 5.0] if k > 20 else [40.0, 20.0, 5.0]
            for est in (node.estimator, fresh, default):
                est.update(k * 5e-3, q, qd, tau)
        assert node.estimator.force_n == pytest.approx(fresh.force_n, rel=1e-12, abs=1e-12)
        assert node.estimator.payload_kg == pytest.approx(fresh.payload_kg, rel=1e-12)
        assert abs(node.estimator.force_n[0] - default.force_n[0]) > 1e-3  # the retune mattered
        assert node._status_period_s == pytest.approx(0.02)  # untouched
        r = node.set_parameters_atomically([Parameter("estimated_wrench_rate_hz", value=20.0),
                                            Parameter("late_period_s", value=0.003),
                                            Parameter("stale_check_rate_hz", value=100.0)])
        assert r.successful, r.reason
        assert node._wrench_every_ns == 50_000_000 and node.late_period_s == 0.003
        assert node._state_wait_s == pytest.approx(0.01)
        [r] = node.set_parameters([Parameter("estimated_wrench_rate_hz", value=0.0)])  # 0: not published
        assert r.successful and node._wrench_every_ns == -1
        [r] = node.set_parameters([Parameter("stale_state_timeout_s", value=1.0)])
        assert r.reason == "read-only: restart the node to change stale_state_timeout_s"
        assert node.options.stale_state_timeout_s == 0.2
    finally:
        node.stop()
        node.shutdown()
        node.destroy_node()


def _expected_field_type(default):
    """What the options field of a parameter with this default must be (independent of params.py)."""
    if isinstance(default, list):
        return tuple[{float: float, int: int, str: str, bool: bool}[type(default[0])], ...]
    return {bool: bool, int: int, float: float, str: str}[type(default)]


def test_each_nodes_options_dataclass_is_its_parameter_table():
    from purpose_tools import parameter_docs

    nodes = parameter_docs.node_options()
    assert [n for n, *_ in nodes] == ["sea_driver_sim", "tracker", "planner", "purpose_viz"]
    for name, _, params, cls in nodes:
        hints = typing.get_type_hints(cls)
        assert [f.name for f in fields(cls)] == [p.name for p in params], name
        for f, p in zip(fields(cls), params, strict=True):
            assert hints[f.name] == _expected_field_type(p.default), (name, f.name)
            want = tuple(p.default) if isinstance(p.default, list) else p.default
            assert f.default == want and type(f.default) is type(want), (name, f.name, f.default, p.default)
            assert p.description in cls.__doc__, (name, f.name)  # documented with its unit
        assert cls.__dataclass_params__.frozen, name


def test_options_of_refuses_a_dataclass_that_drifted_from_its_table():
    table = (Param("rate_hz", 1.0, "a rate (Hz)"), Param("n", 2, "a count"))

    @options_of(table)
    @dataclass(frozen=True)
    class Good:
        rate_hz: float = 1.0
        n: int = 2

    assert "rate_hz (float): a rate (Hz)" in Good.__doc__
    assert build(Good, {"rate_hz": 3, "n": 4}, table) == Good(rate_hz=3.0, n=4)
    drifts = (({"rate_hz": (float, 1.0)}, "fields"),  # a field missing
              ({"n": (int, 2), "rate_hz": (float, 1.0)}, "fields"),  # another order
              ({"rate_hz": (int, 1), "n": (int, 2)}, "int"),  # another type
              ({"rate_hz": (float, 2.0), "n": (int, 2)}, "2.0"),  # another default
              ({"rate_hz": (float, 1.0), "n": (float, 2.0)}, "float"))
    for body, words in drifts:
        ns = {"__annotations__": {k: t for k, (t, _) in body.items()}, **{k: v for k, (_, v) in body.items()}}
        cls = dataclass(frozen=True)(type("Drifted", (), ns))
        with pytest.raises(TypeError, match=words):
            options_of(table)(cls)
    with pytest.raises(TypeError, match="frozen"):
        options_of(table)(dataclass(type("Loose", (), {"__annotations__": {"rate_hz": float, "n": int},
                                                        "rate_hz": 1.0, "n": 2})))


def test_a_refused_start_is_one_line_and_exit_code_2(capsys):
    code = refuse_start("tracker", InvalidParameter("parameter tracker:payload_kg must be in [0, 20], got 25.0"),
                        shutdown=False)
    err = capsys.readouterr().err
    assert code == 2
    assert err == "tracker: invalid parameter: parameter tracker:payload_kg must be in [0, 20], got 25.0\n"


def test_a_log_level_given_at_start_is_applied(context):
    from sea_driver_sim.node import SeaDriverNode

    node = SeaDriverNode(context=context("log_level:=warn"))
    try:
        assert node.params.log_level == "warn" and node.get_logger().get_effective_level() == 30
    finally:
        node.get_logger().set_level(20)  # rclpy's loggers are per name, process-wide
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
    assert "| `status_rate_hz` | `50.0` | in [0.1, 1000] | **yes** |" in text
    assert "| `payload_kg` | `6.0` | in [0, 20] | no |" in text
