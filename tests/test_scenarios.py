"""Issue 14 item 4's scenarios without a graph: the event schedules, the figures from arrays
(purpose_tools/scenarios.py), run_stack's --scenario options and summary fields, and the re-plan
core's guess for a target moved off full reach (purpose_planner.replan)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from purpose_robot.description import REFERENCE_ROBOT  # noqa: E402
from purpose_tools import scenarios as sc  # noqa: E402
from purpose_tools import stack as run_stack  # noqa: E402


def test_the_four_scenarios_are_the_issues() -> None:
    assert set(sc.NAMES) == {"moving-target", "push", "heavy-payload", "pull"}
    mt = sc.SCENARIOS["moving-target"]
    (ev,) = mt.events
    assert (ev.t_s, ev.topic, ev.values) == (1.0, "/planner/target", (0.10, 0.80))
    assert mt.target_m == (0.0, 0.86) and mt.final_target_m == (0.10, 0.80)
    (push,) = sc.SCENARIOS["push"].events
    assert (push.t_s, push.topic) == (1.5, "/sim/external_push")
    assert json.loads(push.push_json()) == {"force_n": [30.0, 0.0], "duration_s": 0.2}
    (pl,) = sc.SCENARIOS["heavy-payload"].events
    assert pl.topic == "/sim/payload" and pl.values == (7.5,) and sc.SCENARIOS["heavy-payload"].payload_kg == 6.0
    (pull,) = sc.SCENARIOS["pull"].events
    assert pull.topic == "/sim/external_wrench" and pull.values == (20.0, 0.0) and pull.t_s == 0.0
    with pytest.raises(ValueError):
        pl.push_json()


def test_a_schedule_hands_out_each_event_once_in_time_order() -> None:
    evs = [sc.Event(1.5, "/a", "push", (1, 0, 0.2)), sc.Event(0.0, "/b", "payload", (7.5,)),
           sc.Event(1.0, "/c", "target", (0.1, 0.8))]
    s = sc.Schedule(evs)
    assert [e.topic for e in s.due(-0.1)] == []
    assert [e.topic for e in s.due(0.0)] == ["/b"]
    assert [e.topic for e in s.due(0.99)] == []
    assert [e.topic for e in s.due(2.0)] == ["/c", "/a"]   # both due, the earlier first
    assert s.done and s.due(5.0) == []
    assert [t for _, t in s.fired] == [0.0, 2.0, 2.0]


def test_the_clock_is_extrapolated_from_the_last_status_but_not_far() -> None:
    assert sc.predicted_stamp_s(10.0, 100.0, 100.01, 1.0) == pytest.approx(10.01)
    assert sc.predicted_stamp_s(10.0, 100.0, 100.01, 2.0) == pytest.approx(10.02)
    assert sc.predicted_stamp_s(10.0, 100.0, 101.0, 1.0) == pytest.approx(10.05)   # a stalled graph
    assert sc.predicted_stamp_s(10.0, 100.0, 99.0, 1.0) == 10.0


def test_deviation_and_the_time_back_within_1_cm() -> None:
    t = np.linspace(0.0, 3.0, 3001)
    plan_p = np.stack([np.zeros_like(t), np.linspace(-0.86, 0.86, len(t))], axis=1)
    bump = np.where((t > 1.5) & (t < 2.0), 0.03 * np.sin(np.pi * (t - 1.5) / 0.5), 0.0)
    meas = plan_p + np.stack([bump, np.zeros_like(t)], axis=1)
    dev = sc.deviation_from_plan(t, meas, t, plan_p)
    m = sc.push_metrics(t, dev, 1.5)
    assert m["max_deviation_m"] == pytest.approx(0.03, abs=1e-5)
    assert m["max_deviation_at_s"] == pytest.approx(1.75, abs=2e-3)
    # 0.03 sin(pi x / 0.5) <= 0.01 from x = 0.5 - asin(1/3) / (2 pi)
    assert m["time_back_within_s"] == pytest.approx(0.5 - np.arcsin(1 / 3) * 0.5 / np.pi, abs=2e-3)
    # never back: the deviation ends outside
    stuck = sc.push_metrics(t, np.where(t > 1.6, 0.02, 0.0), 1.5)
    assert stuck["time_back_within_s"] is None and stuck["max_deviation_m"] == 0.02
    assert sc.push_metrics(t, np.zeros_like(t), 1.5)["time_back_within_s"] == 0.0
    assert m["time_back_within_1mm_s"] > m["time_back_within_s"]
    # after the plan's end the plan's last point counts
    late = sc.deviation_from_plan(np.array([5.0]), np.array([[0.0, 0.80]]), t, plan_p)
    assert late[0] == pytest.approx(0.06)


def test_the_reference_in_force_switches_at_each_splice() -> None:
    t = np.arange(0.0, 3.0, 0.001)
    plan_t = np.linspace(0.0, 2.0, 201)
    plan_q = np.zeros((201, 3))
    seg_a = (1.0, np.linspace(0.0, 1.0, 11), np.ones((11, 3)))          # spliced at 1.0
    seg_b = (1.5, np.linspace(0.0, 1.0, 11), 2.0 * np.ones((11, 3)))    # published, never took over
    q = sc.reference_in_force(t, plan_t, plan_q, [seg_a, seg_b], [1.0])
    assert np.all(q[t < 1.0] == 0.0) and np.all(q[t >= 1.0] == 1.0)
    q2 = sc.reference_in_force(t, plan_t, plan_q, [seg_a, seg_b], [1.0, 1.5])
    assert np.all(q2[(t >= 1.0) & (t < 1.5)] == 1.0) and np.all(q2[t >= 1.5] == 2.0)


def test_limit_excursions_count_samples_and_the_largest_excess() -> None:
    r = REFERENCE_ROBOT
    q = np.tile((r.q_min + r.q_max) / 2, (5, 1))
    qd = np.zeros((5, 3))
    q[2, 1] = r.q_max[1] + 0.01
    qd[3, 2] = -(r.qd_max[2] + 0.5)
    ex = np.zeros((5, 3))
    ex[4, 0] = 2.0
    m = sc.limit_excursions(q, qd, r.q_min, r.q_max, r.qd_max, ex)
    assert m["range_samples"] == 1 and m["range_max_rad"][1] == pytest.approx(0.01)
    assert m["speed_samples"] == 1 and m["speed_max_rad_s"][2] == pytest.approx(0.5)
    assert m["envelope_samples"] == 1 and m["envelope_max_nm"] == [2.0, 0.0, 0.0]
    clean = sc.limit_excursions(q[:2], qd[:2], r.q_min, r.q_max, r.qd_max, ex[:2])
    assert clean["range_samples"] == clean["speed_samples"] == clean["envelope_samples"] == 0
    q[2, 1] = r.q_max[1] + 2e-4     # an encoder step past the bound the upright pose sits on: not counted
    assert sc.limit_excursions(q, qd, r.q_min, r.q_max, r.qd_max)["range_samples"] == 0


def test_samples_force_direction_and_segments_in_force() -> None:
    t = np.arange(0.0, 2.0, 0.02)
    got = sc.samples_at(t, 6.0 + t, [0.5, 1.0, 5.0])
    assert [g["t_s"] for g in got] == pytest.approx([0.5, 1.0]) and got[1]["value"] == pytest.approx(7.0)
    d = sc.force_direction(6.0, (20.0, 0.0))
    assert float(np.hypot(d[0], d[1])) == pytest.approx(1.0) and d[0] > 0 and d[1] < 0
    assert sc.angle_from_down_deg(d) == pytest.approx(np.degrees(np.arctan2(20.0, 6.0 * 9.81)))
    assert sc.force_direction(6.0, (0.0, 0.0)) == [0.0, -1.0]
    # statuses: the first plan (start 10.0), then segments spliced at 11.8 and 12.3; 12.0 never took over
    starts = [(10.5, 10.0), (11.9, 11.8), (12.0, 11.8), (12.4, 12.3)]
    assert sc.segments_in_force(starts, [11.8, 12.0, 12.3]) == [11.8, 12.3]


def test_final_error_and_ee_position() -> None:
    p = sc.ee_position_m(np.array([np.pi, 0.0, 0.0]), REFERENCE_ROBOT.lengths_m)
    assert p == pytest.approx([0.0, REFERENCE_ROBOT.reach_m], abs=1e-12)
    assert sc.final_error_m((0.0, 0.86), (0.10, 0.80)) == pytest.approx(np.hypot(0.1, 0.06))


def test_run_stack_scenario_options() -> None:
    args = run_stack.parse_args(["--scenario", "heavy-payload", "--replan"])
    req = run_stack.build_request(args, "r1")
    assert req["task"] == "strong" and req["payload_kg"] == 6.0 and "target_m" not in req
    cmds = run_stack.child_commands(args, req)
    # planner, tracker and the driver's configured payload are the planned 6 kg (the sim gets 7.5 by /sim/payload)
    assert "sea_driver_sim:payload_kg:=6.0" in cmds["rt_host"] and "tracker:payload_kg:=6.0" in cmds["rt_host"]
    for bad in (["--scenario", "push", "--task", "fast"], ["--scenario", "push", "--payload", "3"],
                ["--scenario", "pull", "--target", "0", "0.8"], ["--scenario-data", "x.npz"],
                ["--scenario", "nope"]):
        with pytest.raises(SystemExit):
            run_stack.parse_args(bad)


def test_the_outcome_is_judged_against_the_final_target() -> None:
    assert run_stack.outcome_failure({"measured_final_ee_error_m": 0.0, "final_ee_error_m": 0.117}, 0.02)
    assert run_stack.outcome_failure({"measured_final_ee_error_m": 0.117, "final_ee_error_m": 0.001}, 0.02) is None
    assert run_stack.outcome_failure({"measured_final_ee_error_m": 0.03}, 0.02)


def test_a_strong_pose_at_a_target_inside_the_reach() -> None:
    from purpose_planner.manipulability import fk_np
    from purpose_planner.replan import strong_pose_at

    r = REFERENCE_ROBOT
    q = strong_pose_at(r, np.array([0.10, 0.80]), np.array([np.pi, 0.0, 0.0]), np.array([0.0, -1.0]))
    assert q is not None
    assert fk_np(q, r.lengths_m)[0] == pytest.approx([0.10, 0.80], abs=1e-6)
    assert np.all(q >= r.q_min) and np.all(q <= r.q_max)
    assert strong_pose_at(r, np.array([2.0, 0.0]), np.array([np.pi, 0.0, 0.0]), np.array([0.0, -1.0])) is None


def test_a_target_moved_off_full_reach_is_re_planned_at_the_first_sample() -> None:
    """From the extended upright plan, a re-plan to (0.10, 0.80) converged in 0 of 6 samples from the
    shifted plan alone (the end-point constraint is singular at full reach); with the guess's end
    bent to a pose at the new target it converges at the first sample and ends there."""
    from purpose_planner import replan as rp
    from purpose_planner.manipulability import fk_np
    from purpose_planner.planner import Planner, PlanRequest

    planner = Planner()
    req = PlanRequest(task="strong")
    plan = planner.plan(req)
    assert plan.ok
    rp.warm_up(planner, req, "full")
    # full reach and inside, both built (the re-plans' structures: the force in the dynamics)
    assert len({k for k in planner._cache if k[0] == "strong" and k[-1] == "external_force"}) == 2
    q, qd, _, _ = plan.sample(plan.t[0] + 1.0)
    res = rp.replan(planner, req, rp.InForce(plan, 0.0), 1.0, q, qd, rp.ReplanOptions(method="full", lead_s=0.8),
                    target_m=(0.10, 0.80))
    assert res.ok, res.status
    assert res.plan is not None
    assert fk_np(res.plan.q[-1], REFERENCE_ROBOT.lengths_m)[0] == pytest.approx([0.10, 0.80], abs=1e-4)
    assert np.abs(res.plan.qd[-1]).max() < 1e-6


def test_the_replan_loop_waits_for_a_pending_segment_to_take_over() -> None:
    """A segment planned from a pending one started where that one would be, but the tracker
    checks it against the one it follows: rejected (moving-target, 0.3-2.3 rad off). The loop now
    plans nothing while a segment it published is pending, and again from what is in force."""
    import threading

    from purpose_planner.planner import Planner, PlanRequest
    from purpose_planner.replan import ReplanOptions
    from purpose_planner.replan_loop import ReplanLoop

    planner = Planner()
    req = PlanRequest(task="strong")
    plan = planner.plan(req)
    assert plan.ok

    def status(p: object, start: float, t: float) -> dict[str, object]:
        q, qd, _, _ = p.sample(p.t[0] + t - start)  # type: ignore[attr-defined]
        return {"stamp_s": t, "state": "executing", "trajectory": {"t_s": t - start},
                "measured": {"q_rad": q.tolist(), "qd_rad_s": qd.tolist()}, "estimate": None}

    published: list[tuple[object, float]] = []
    loop = ReplanLoop(planner, ReplanOptions(method="full", lead_s=0.5),
                      lambda p, s, tag: published.append((p, s)), threading.Lock())
    loop.start_session(req, plan)
    loop.on_tracker_status(status(plan, 0.0, 0.5))
    res = loop.sample()
    assert res is not None and res.ok and len(published) == 1
    seg, splice = published[0]
    assert 1.0 - 1e-9 <= splice < 1.0 + plan.duration_s / 20 + 1e-9   # the first knot >= state + lead
    # (published with the margin to spare on a fast machine; here the solve's wall time may eat it)
    loop._segments[-1].on_time = True
    # still on the first plan before the splice: nothing planned (it would be off by the pending one)
    loop.on_tracker_status(status(plan, 0.0, 0.7))
    assert loop.sample() is None and loop.counters["skipped_pending"] == 1 and len(published) == 1
    # the segment took over: planned from it
    loop.on_tracker_status(status(seg, splice, 1.1))
    res = loop.sample()
    assert res is not None and res.ok and len(published) == 2
    np.testing.assert_allclose(published[1][0].q[0], seg.sample(seg.t[0] + published[1][1] - splice)[0],  # type: ignore[attr-defined]
                               atol=1e-9)
    # a segment that never took over (its splice passed, the tracker still on the older): planned past
    loop.on_tracker_status(status(seg, splice, published[1][1] + 0.1))
    res = loop.sample()
    assert res is not None and res.ok and len(published) == 3


def _record(kind: str) -> sc.RunRecord:
    """A synthetic run: the measured arm follows a smooth lift exactly, 10 ms after its start the
    event is applied; a re-planned segment (the plan's own tail) spliced in at 1.2 s."""
    t0 = 100.0
    T = 3.0
    t_ref = np.arange(0.0, T + 1e-9, 0.001)
    s = 0.5 - 0.5 * np.cos(np.pi * t_ref / T)
    q_ref = np.stack([np.pi * s, 0.3 * np.sin(np.pi * s), -0.3 * np.sin(np.pi * s)], axis=1)
    t_meas = np.arange(-0.5, T + 1.0, 0.001)
    q_meas = np.stack([np.interp(t_meas, t_ref, q_ref[:, j]) for j in range(3)], axis=1)
    if kind == "push":   # 20 mrad on joint 1 for 0.3 s from 1.5 s
        q_meas[:, 0] += np.where((t_meas >= 1.5) & (t_meas < 1.8), 0.02, 0.0)
    qd = np.gradient(q_meas, t_meas, axis=0)
    joints = {"t_s": t_meas + t0, "q": q_meas, "qd": qd, "effort": np.ones_like(q_meas)}
    ev = {"push": sc.SCENARIOS["push"], "payload": sc.SCENARIOS["heavy-payload"], "pull": sc.SCENARIOS["pull"]}[kind]
    sent = [{**ev.events[0].to_dict(), "sent_at_s": ev.events[0].t_s}]
    at = ev.events[0].t_s + 0.01
    diag = []
    for tt in np.arange(-0.5, T + 1.0, 0.01):
        on = tt >= at and (kind != "push" or tt < at + 0.2)
        fx = (30.0 if kind == "push" else 20.0 if kind == "pull" else 0.0) if on else 0.0
        diag.append((t0 + tt, fx, 0.0, 7.5 if (kind == "payload" and on) else 6.0))
    statuses = []
    for tt in np.arange(0.0, T + 1.0, 0.02):
        start = t0 + 1.2 if tt >= 1.2 else t0
        statuses.append({"stamp_s": t0 + tt, "state": "executing" if tt <= T else "holding",
                         "trajectory": {"t_s": t0 + tt - start},
                         "estimate": {"stamp_s": t0 + tt, "force_n": [20.0 if kind == "pull" else 0.0, 0.0],
                                      "payload_kg": 6.0 + (1.4 * min(tt, 1.0) if kind == "payload" else 0.0)}})
    k = 1200
    seg = {"splice_s": t0 + 1.2, "tag": "replan:1:0", "t_s": list(t_ref[k::10] - t_ref[k]), "q": q_ref[k::10].tolist()}
    return sc.RunRecord(sent=sent, diag_history=diag, statuses=statuses, segments=[seg], joints=joints,
                        ref={"t_s": t_ref, "q": q_ref}, t0_s=t0)


def test_the_figures_of_a_run_from_its_record(tmp_path: Path) -> None:
    r = REFERENCE_ROBOT
    rec = _record("push")
    f = sc.figures(sc.SCENARIOS["push"], rec, r)
    (ev,) = f["events"]
    assert ev["applied_at_s"] == pytest.approx(1.51, abs=1e-6)
    assert f["segments_spliced_at_s"] == pytest.approx([1.2])
    assert f["peak_abs_torque_nm"] == [1.0, 1.0, 1.0]
    # 20 mrad on joint 1 moves the EE by 20 mrad x its distance from the base, at most 0.86 m
    pm = f["push"]
    assert 0.0 < pm["max_deviation_m"] <= 0.02 * 0.86 + 1e-9 and 1.5 <= pm["max_deviation_at_s"] < 1.8
    assert pm["time_back_within_1mm_s"] == pytest.approx(0.3, abs=2e-3)
    # the segment is the plan's own tail: the reference in force is the plan throughout
    assert f["push_from_reference_in_force"]["max_deviation_m"] == pytest.approx(pm["max_deviation_m"], abs=1e-4)
    heavy = sc.figures(sc.SCENARIOS["heavy-payload"], _record("payload"), r)
    pe = heavy["payload_estimate_kg"]
    assert pe["final"] == pytest.approx(7.4) and pe["applied"] == 7.5 and pe["planned"] == 6.0
    assert [x["t_s"] for x in pe["samples"][:3]] == pytest.approx([0.25, 0.5, 1.0], abs=0.011)
    assert all(x["value"] == pytest.approx(6.0 + 1.4 * min(x["t_s"], 1.0)) for x in pe["samples"])
    assert heavy["events"][0]["applied_at_s"] == pytest.approx(0.01, abs=1e-6)
    pull = sc.figures(sc.SCENARIOS["pull"], _record("pull"), r)["pull"]
    assert pull["estimated_force_mean_n"] == pytest.approx([20.0, 0.0])
    assert pull["force_direction_deg_from_down"] == pytest.approx(np.degrees(np.arctan2(20.0, 6.0 * 9.81)))
    assert pull["force_direction_gravity_only"] == [0.0, -1.0] and "1.0" in pull["poses_rad"]
    # the arrays for the figures survive an .npz round trip
    arrays = sc.data_arrays(sc.SCENARIOS["push"], rec)
    np.savez_compressed(tmp_path / "r.npz", **arrays)
    with np.load(tmp_path / "r.npz") as z:
        assert int(z["n_segments"]) == 1 and z["seg0_t_s"][0] == pytest.approx(1.2)
        assert z["spliced_at_s"].tolist() == pytest.approx([1.2]) and z["t_s"][0] == pytest.approx(-0.2)
        assert json.loads(str(z["events"]))[0]["kind"] == "push"


def test_a_cdr_string_is_read_as_taken_raw() -> None:
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    for text in ("", "x", '{"state": "executing", "stamp_s": 1.5}', "\u00e9" * 5):
        assert sc.cdr_string(serialize_message(String(data=text))) == text
    with pytest.raises(ValueError):
        sc.cdr_string(b"\x00\x01\x00\x00\xff\x00\x00\x00ab")   # a length beyond the bytes


EVENTS_DOMAIN_ID = 210  # this file's own: the scenario thread on loopback DDS, in this process


def test_the_scenario_thread_sends_at_the_start_without_the_monitors_executor() -> None:
    """The events' timing must not wait for run_stack's executor (behind the 1 kHz streams and the
    plan it ran a status 1.0 s late at load 9.5; docs/replanning.md, "Events on time"): nothing
    spins the monitor here, the thread takes the statuses from its own reader, sends the pull as
    soon as the first executing status is taken and the push at its time on the tracker's clock."""
    import threading
    import time

    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from std_msgs.msg import String

    scenario = sc.Scenario("t", "a pull at the start, a push at 0.3 s", (
        sc.Event(0.0, "/sim/external_wrench", "wrench", (20.0, 0.0)),
        sc.Event(0.3, "/sim/external_push", "push", (5.0, 0.0, 0.1))))
    rclpy.init(domain_id=EVENTS_DOMAIN_ID)
    spinner = None
    try:
        monitor = run_stack.make_monitor(rclpy)()
        monitor.make_scenario_publishers()
        world = rclpy.create_node("fake_world")  # the tracker's statuses, the driver's inputs
        got: list[tuple[str, float]] = []
        world.create_subscription(monitor.scenario_pubs["/sim/external_wrench"][1],
                                  "/sim/external_wrench", lambda m: got.append(("wrench", time.time())), 10)
        world.create_subscription(String, "/sim/external_push", lambda m: got.append(("push", time.time())), 10)
        pub = world.create_publisher(String, "/tracker/status", 50)
        ex = SingleThreadedExecutor()
        ex.add_node(world)  # (the monitor is in no executor)

        def spin() -> None:
            try:
                ex.spin()
            except ExternalShutdownException:
                pass

        spinner = threading.Thread(target=spin, daemon=True)
        spinner.start()
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and not (
                pub.get_subscription_count() > 0
                and all(p.get_subscription_count() > 0 for p, _ in monitor.scenario_pubs.values()
                        if p.topic_name.startswith("/sim/"))):
            time.sleep(0.01)
        events = run_stack.ScenarioEvents(monitor, scenario, rate=1.0)
        clock0 = time.monotonic() - 40.0  # the tracker's clock: 40 s in, rate 1
        start_stamp, start_wall = None, None
        end = time.monotonic() + 1.2
        while time.monotonic() < end:   # statuses at 50 Hz: idle for 0.2 s, then executing
            stamp = time.monotonic() - clock0
            st: dict = {"state": "idle", "stamp_s": stamp}
            if time.monotonic() > end - 1.0:
                if start_stamp is None:
                    start_stamp, start_wall = stamp - 0.004, time.time()  # the start 4 ms before
                st = {"state": "executing", "stamp_s": stamp, "trajectory": {"t_s": stamp - start_stamp}}
            pub.publish(String(data=json.dumps(st)))
            time.sleep(0.02)
        events.stop()
        assert events.t0_s == pytest.approx(start_stamp, abs=1e-9)
        assert [k for k, _ in got] == ["wrench", "push"], got
        assert start_wall is not None
        wrench_after, push_after = got[0][1] - start_wall, got[1][1] - start_wall
        # measured: 2-4 ms and 0.30 s (+1-3 ms) at load 5; bounds with margin for a loaded machine
        assert 0.0 <= wrench_after < 0.1, wrench_after
        assert 0.29 <= push_after < 0.4, push_after
        sent = {e["kind"]: e for e in events.sent}
        assert 0.0 <= sent["wrench"]["sent_at_s"] < 0.1 and 0.3 <= sent["push"]["sent_at_s"] < 0.35, sent
        assert events.statuses_taken >= 10 and monitor.tracker_status == []   # the executor never ran
    finally:
        rclpy.shutdown()
        if spinner is not None:
            spinner.join(timeout=5.0)
