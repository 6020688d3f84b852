"""The planner node's re-planning loop (ROS-free) and run_stack's --replan (issue 14, item 2)."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest

from purpose_planner.replan import ReplanOptions  # noqa: E402
from purpose_planner.replan_loop import ReplanLoop  # noqa: E402
from purpose_tools import stack as run_stack  # noqa: E402


def test_the_default_graph_has_no_replan_parameters() -> None:
    args = run_stack.parse_args([])
    cmds = run_stack.child_commands(args, {"task": "strong"})
    assert not any("replan" in a or "drop_late" in a for cmd in cmds.values() for a in cmd)


def test_replan_flag_reaches_the_planner_and_the_tracker() -> None:
    args = run_stack.parse_args(["--replan", "--replan-rate", "10", "--replan-lead", "0.3", "--replan-method", "rti"])
    cmds = run_stack.child_commands(args, {"task": "strong"})
    planner = cmds["planner"]
    assert "replan:=true" in planner and "replan_rate_hz:=10.0" in planner and "replan_lead_s:=0.3" in planner
    assert "replan_method:=rti" in planner
    assert "tracker:drop_late_trajectories:=true" in cmds["rt_host"]


def test_replan_block_has_the_fields_the_scenarios_use() -> None:
    tracker = {"splice": {"count": 3, "dropped_late": 2, "max_jump_q_rad": 0.002, "max_jump_u_nm": 0.1,
                          "ready_latency_s": {"n": 5, "p50": 0.4, "p99": 0.6, "max": 0.6}}}
    b = run_stack.replan_block({"rate_hz": 2.5}, tracker, 5)
    assert b["count"] == 3 and b["dropped"] == 2 and b["rate_hz"] == 2.5
    assert b["latency_s"]["p50"] == 0.4 and b["latency_s"]["p99"] == 0.6
    assert b["max_splice_jump_rad"] == 0.002


@pytest.fixture(scope="module")
def planned() -> tuple[Any, Any, Any]:
    from purpose_planner.planner import Planner, PlanRequest

    planner = Planner()
    req = PlanRequest(task="strong")
    plan = planner.plan(req)
    assert plan.ok
    return planner, req, plan


def status_at(plan: Any, start_s: float, t_s: float, state: str = "executing") -> dict[str, Any]:
    q, qd, _, _ = plan.sample(plan.t[0] + t_s - start_s)
    return {"stamp_s": t_s, "state": state, "trajectory": {"t_s": t_s - start_s},
            "measured": {"q_rad": q.tolist(), "qd_rad_s": qd.tolist()}, "estimate": None}


def knot_after(plan: Any, t_rel: float) -> float:
    t = plan.t - plan.t[0]
    return float(t[np.nonzero(t >= t_rel - 1e-9)[0][0]])


def test_a_sample_publishes_a_segment_at_the_splice_and_the_next_follows_it(planned: tuple) -> None:
    planner, req, plan = planned
    published: list[tuple[Any, float, str]] = []
    loop = ReplanLoop(planner, ReplanOptions(method="full", lead_s=0.2),
                      lambda p, s, tag: published.append((p, s, tag)), threading.Lock())
    start = 100.0
    loop.start_session(req, plan)
    assert loop.sample() is None and loop.counters["skipped_no_state"] == 1  # no status yet
    loop.on_tracker_status(status_at(plan, start, start + 0.5))
    res = loop.sample()
    assert res is not None and res.ok, None if res is None else res.status
    assert len(published) == 1
    seg, splice, tag = published[0]
    # the splice: the plan's first knot at least the lead after the state
    assert splice == pytest.approx(start + knot_after(plan, 0.7))
    assert tag.startswith("replan:1:") and int(tag.rsplit(":", 1)[1]) == round((start + 0.5) * 1e9)
    np.testing.assert_allclose(seg.q[0], plan.sample(plan.t[0] + splice - start)[0], atol=1e-9)
    # the tracker now follows the segment (its start = the splice): the next sample plans from it
    loop.on_tracker_status(status_at(seg, splice, splice + 0.1))
    res2 = loop.sample()
    assert res2 is not None and res2.ok, None if res2 is None else res2.status
    s2 = published[1][1]
    assert s2 == pytest.approx(splice + knot_after(seg, 0.3))
    np.testing.assert_allclose(published[1][0].q[0], seg.sample(seg.t[0] + s2 - splice)[0], atol=1e-9)
    assert loop.stats()["counters"]["published"] == 2


def test_the_rti_loop_finds_multipliers_iterates_on_a_pending_knot_and_waits_near_it(planned: tuple) -> None:
    """rti: the first sample finds the first plan's multipliers; a sample with the pending
    segment's splice still a lead ahead iterates on that knot (same splice, supersedes it), one
    nearer waits; once it is in force the next sample splices on a knot of it."""
    planner, req, plan = planned
    published: list[tuple[Any, float, str]] = []
    lead = 0.4  # > a sample's wall time here (a segment published later than that is not pending)
    loop = ReplanLoop(planner, ReplanOptions(splice="knot", method="rti", lead_s=lead),
                      lambda p, s, tag: published.append((p, s, tag)), threading.Lock())
    loop.start_session(req, plan)
    loop.on_tracker_status(status_at(plan, 0.0, 0.3))
    assert loop.sample() is None and loop.counters["dual_init"] == 1
    loop.on_tracker_status(status_at(plan, 0.0, 0.3))
    res = loop.sample()
    assert res is not None and res.ok, None if res is None else res.status
    splice = published[-1][1]
    assert splice == pytest.approx(knot_after(plan, 0.3 + lead))
    # still a lead ahead: the same knot again, from the pending segment
    loop.on_tracker_status(status_at(plan, 0.0, splice - lead - 0.01))
    res = loop.sample()
    assert res is not None and res.ok and published[-1][1] == pytest.approx(splice), res
    assert res.detail["qp_iterations"] > 0
    # nearer than the lead: wait
    n = len(published)
    loop.on_tracker_status(status_at(plan, 0.0, splice - lead / 2))
    assert loop.sample() is None and len(published) == n and loop.counters["skipped_pending"] == 1
    # in force: a knot of the new segment
    seg = published[-1][0]
    loop.on_tracker_status(status_at(seg, splice, splice + 0.01))
    res = loop.sample()
    assert res is not None and res.ok, None if res is None else res.status
    assert published[-1][1] == pytest.approx(splice + knot_after(seg, 0.01 + lead))
    assert loop.stats()["qp_iterations"]["p50"] is not None


def test_no_sample_while_the_tracker_holds(planned: tuple) -> None:
    planner, req, plan = planned
    loop = ReplanLoop(planner, ReplanOptions(method="full"), lambda *a: None, threading.Lock())
    loop.start_session(req, plan)
    loop.on_tracker_status(status_at(plan, 0.0, 1.0, state="holding"))
    assert loop.sample() is None and loop.counters["samples"] == 0


def test_a_new_target_is_planned_to(planned: tuple) -> None:
    from purpose_robot.model import forward_kinematics

    planner, req, plan = planned
    published: list[Any] = []
    loop = ReplanLoop(planner, ReplanOptions(method="full", lead_s=0.2), lambda p, s, tag: published.append(p),
                      threading.Lock())
    loop.start_session(req, plan)
    loop.set_target(0.02, 0.84)
    # (the warm pass converges in about half the samples of bench/bench_replan_solvers.py; this
    # one, 1.0 s into the lift, it does)
    loop.on_tracker_status(status_at(plan, 0.0, 1.0))
    res = loop.sample()
    assert res is not None and res.ok, None if res is None else res.status
    end = np.asarray(forward_kinematics(published[0].q[-1])).ravel()[:2]
    np.testing.assert_allclose(end, [0.02, 0.84], atol=1e-4)


def test_rti_re_solves_fully_once_after_a_moved_target(planned: tuple) -> None:
    """One real-time step does not remove the defects of a guess bent to a moved target (5-56
    measured): the sample after set_target is a full solve spliced the fallback lead ahead, and
    ends at the new target; the next sample is a real-time iteration again."""
    from purpose_robot.model import forward_kinematics

    planner, req, plan = planned
    published: list[tuple[Any, float, str]] = []
    opts = ReplanOptions(splice="knot", method="rti", lead_s=0.3)
    loop = ReplanLoop(planner, opts, lambda p, s, tag: published.append((p, s, tag)), threading.Lock())
    loop.start_session(req, plan)
    loop.on_tracker_status(status_at(plan, 0.0, 0.5))
    assert loop.sample() is None and loop.counters["dual_init"] == 1
    loop.set_target(0.02, 0.84)
    loop.on_tracker_status(status_at(plan, 0.0, 0.5))
    res = loop.sample()
    assert res is not None and res.ok and res.method == "full", None if res is None else res.status
    assert published[-1][1] >= 0.5 + opts.fallback_lead_s - 1e-9
    end = np.asarray(forward_kinematics(published[-1][0].q[-1])).ravel()[:2]
    np.testing.assert_allclose(end, [0.02, 0.84], atol=1e-4)
    assert loop.counters["full_fallbacks"] == 1
    # the next: a real-time iteration on the pending knot (still a lead ahead)
    loop.on_tracker_status(status_at(plan, 0.0, 0.6))
    res = loop.sample()
    assert res is not None and res.method == "rti", None if res is None else res.status


def test_the_status_is_polled_by_the_loop_and_its_age_moves_the_splice(planned: tuple) -> None:
    """The loop takes the newest status itself (``poll_status``, no executor in between) and plans
    from a state older than the old fixed 0.1 s, the splice a lead after *now* (stamp + age); a
    state older than the lead is not planned from."""
    planner, req, plan = planned
    published: list[tuple[Any, float, str]] = []
    lead, start = 0.3, 50.0
    polls: list[tuple[dict[str, Any], float, int] | None] = []
    loop = ReplanLoop(planner, ReplanOptions(method="full", lead_s=lead),
                      lambda p, s, tag: published.append((p, s, tag)), threading.Lock(),
                      poll_status=lambda: polls.pop(0) if polls else None)
    loop.start_session(req, plan)
    polls.append((status_at(plan, start, start + 0.5), lead + 0.05, 7))  # older than the lead
    assert loop.sample() is None and loop.counters["skipped_stale"] == 1 and not published
    assert loop.counters["samples"] == 0
    age = 0.2   # the old rule skipped it (> 0.1 s)
    polls.append((status_at(plan, start, start + 0.6), age, 3))
    res = loop.sample()
    assert res is not None and res.ok, None if res is None else res.status
    assert len(published) == 1 and not polls
    # the splice: the first knot at least lead after the state's stamp + its age
    assert published[0][1] == pytest.approx(start + knot_after(plan, 0.6 + age + lead))
    assert published[0][1] > start + 0.6 + age + lead - 1e-9
    stats = loop.stats()
    assert stats["status_age_s"]["max"] == pytest.approx(lead + 0.05, abs=0.05)
    assert stats["statuses_taken"]["max"] == 7
    # no new status: the one held ages on the wall clock (0.2 s old when taken, 0.15 s later > lead)
    time.sleep(0.15)
    assert loop.sample() is None and loop.counters["skipped_stale"] == 2 and len(published) == 1


def test_a_sample_waits_for_the_next_status_when_the_newest_is_old(planned: tuple) -> None:
    """The tracker publishes its status at 50 Hz: a sample whose newest status is older than
    FRESH_AGE_S waits (up to FRESH_WAIT_S) for the next one and starts from it; a fresh one is
    taken at once."""
    from purpose_planner.replan_loop import FRESH_AGE_S, FRESH_WAIT_S

    planner, req, plan = planned
    start = 50.0
    polls = [(status_at(plan, start, start + 0.30), 0.015, 2), (status_at(plan, start, start + 0.32), 3e-4, 1)]
    waits: list[float] = []

    def wait(timeout_s: float) -> bool:
        waits.append(timeout_s)
        return True

    loop = ReplanLoop(planner, ReplanOptions(method="full", lead_s=0.2), lambda *a: None, threading.Lock(),
                      poll_status=lambda: polls.pop(0) if polls else None, wait_status=wait)
    loop.start_session(req, plan)
    loop.sample()
    assert waits == [FRESH_WAIT_S] and not polls
    assert loop._status is not None and loop._status["stamp_s"] == pytest.approx(start + 0.32)
    assert loop.status_age_s[-1] < FRESH_AGE_S
    # fresh already: no wait
    polls[:] = [(status_at(plan, start, start + 0.40), 1e-3, 1)]
    loop.sample()
    assert waits == [FRESH_WAIT_S] and loop._status["stamp_s"] == pytest.approx(start + 0.40)


def test_a_sample_before_the_pending_splice_plans_from_the_pending_segment(planned: tuple) -> None:
    """Splice "time": a status that predates the splice of the segment the loop published last
    (the tracker still follows the older one) gives a segment a lead after it, predicted on the
    pending one (which the tracker follows by then), not a skipped sample."""
    from purpose_planner.replan import warm_up

    planner, req, plan = planned
    warm_up(planner, req, "rti")   # (as the node does: a sample's first build would make it late)
    published: list[tuple[Any, float, str]] = []
    lead = 0.3   # (a segment published with less than 10 ms to spare is not pending: room for a slow CI)
    loop = ReplanLoop(planner, ReplanOptions(method="rti", lead_s=lead),
                      lambda p, s, tag: published.append((p, s, tag)), threading.Lock())
    loop.start_session(req, plan)
    loop.on_tracker_status(status_at(plan, 0.0, 0.3))
    assert loop.sample() is None and loop.counters["dual_init"] == 1
    first = None
    for t in (0.3, 0.4, 0.5, 0.6):        # (a step may be not used: the next sample)
        loop.on_tracker_status(status_at(plan, 0.0, t))
        first = loop.sample()
        if first is not None and first.ok:
            break
    assert first is not None and first.ok, None if first is None else first.status
    a, splice_a = published[-1][0], published[-1][1]
    assert splice_a == pytest.approx(first.state_stamp_s + lead)
    second = None
    for dt in (0.01, 0.05, 0.1):
        t = splice_a - dt                   # before A's splice: the tracker still on the first plan
        loop.on_tracker_status(status_at(plan, 0.0, t))
        second = loop.sample()
        if second is not None and second.ok:
            break
    assert loop.counters["skipped_pending"] == 0 and loop.counters["on_pending"] >= 1
    assert second is not None and second.ok, None if second is None else second.status
    b, splice_b = published[-1][0], published[-1][1]
    assert splice_b == pytest.approx(t + lead) and splice_b > splice_a
    # its start is A's reference there (no tracking error: the state is the first plan's own)
    q_a = a.sample(a.t[0] + splice_b - splice_a)[0]
    assert np.abs(b.q[0] - q_a).max() < 1e-6
