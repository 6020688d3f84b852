"""The rt host's sending thread: order kept, nothing dropped (backlog, errors, close), and the
in-process tracker follows the driver's clock without a /clock subscription."""

from __future__ import annotations

import threading
import time

import pytest

from purpose_ros.loop_publisher import LoopPublisher

DOMAIN_ID = 231  # this file's own (Fast DDS admits 0-232): no other test file uses it


def test_every_message_is_sent_once_in_order_by_the_thread():
    got: list[tuple[int, str]] = []
    out = LoopPublisher("t_order")
    for k in range(5000):
        out.send(lambda v: got.append((v, threading.current_thread().name)), k)
        if k % 3 == 0:
            out.flush()
    assert out.close()
    assert [v for v, _ in got] == list(range(5000))
    sent_by_thread = sum(1 for _, name in got if name == "t_order")
    assert sent_by_thread == out.sent and out.sent + out.direct == 5000 and out.errors == 0


def test_a_full_backlog_is_sent_by_the_caller_not_dropped():
    gate = threading.Event()
    got: list[int] = []
    out = LoopPublisher("t_backlog", max_backlog=10)
    out.send(lambda _: gate.wait(5.0), None)  # the thread blocks in its first call
    out.flush()
    time.sleep(0.05)
    for k in range(10):
        out.send(got.append, k)
    assert out.backlog == 10 and out.direct == 0
    # the next send finds the backlog full: its caller waits for the call in progress (the order),
    # then sends the backlog and its own message itself
    sender = threading.Thread(target=lambda: [out.send(got.append, k) for k in range(10, 30)])
    sender.start()
    time.sleep(0.05)
    assert got == []  # nothing overtook the blocked call
    gate.set()
    sender.join(5.0)
    out.flush()
    assert out.close()
    assert got == list(range(30)) and out.direct >= 11


def test_a_failing_call_is_counted_and_the_stream_goes_on():
    got: list[int] = []

    def publish(v: int) -> None:
        if v == 3:
            raise RuntimeError("publisher's context is not valid")
        got.append(v)

    out = LoopPublisher("t_errors")
    for k in range(6):
        out.send(publish, k)
    out.flush()
    assert out.close()
    assert got == [0, 1, 2, 4, 5] and out.errors == 1 and "RuntimeError" in (out.last_error or "")


def test_sends_after_close_run_at_once():
    got: list[int] = []
    out = LoopPublisher("t_closed")
    assert out.close()
    out.send(got.append, 7)
    assert got == [7] and out.direct == 1


def test_bad_backlog_is_refused():
    with pytest.raises(ValueError, match="max_backlog"):
        LoopPublisher("t_bad", max_backlog=0)


def test_in_process_tracker_takes_sim_time_from_the_driver_not_from_clock():
    import rclpy
    from rclpy.context import Context

    from purpose_control import node as tracker_node

    ctx = Context()
    rclpy.init(args=["--ros-args", "-p", "use_sim_time:=true"], context=ctx, domain_id=DOMAIN_ID)
    try:
        tracker = tracker_node.TrackerNode(in_process=True, context=ctx)
        try:
            topics = [s.topic_name for s in tracker.subscriptions]
            assert "/clock" not in topics and "/planner/trajectory" in topics
            tracker.follow_clock(12_345_000_000)
            assert tracker.get_clock().now().nanoseconds == 12_345_000_000
        finally:
            tracker.shutdown()
            tracker.destroy_node()
        separate = tracker_node.TrackerNode(in_process=False, context=ctx)  # its own process follows /clock
        try:
            assert "/clock" in [s.topic_name for s in separate.subscriptions]
        finally:
            separate.shutdown()
            separate.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_the_controllers_statuses_never_share_a_tick_with_the_drivers_diagnostics():
    """The two JSON texts in one tick made the next tick start late under load: the driver runs the
    controller's status work (``post_tick``) on every tick but the diagnostics' ones."""
    import rclpy
    from rclpy.context import Context

    from sea_driver_sim.node import SeaDriverNode

    ctx = Context()
    rclpy.init(args=["--ros-args", "-p", "diagnostics_rate_hz:=100.0"], context=ctx, domain_id=DOMAIN_ID)
    try:
        driver = SeaDriverNode(in_process_controller=True, context=ctx)
        try:
            diag_ticks: list[int] = []
            status_ticks: list[int] = []
            driver.controller = lambda stamp_ns, q, qd, tau: None
            driver.post_tick = lambda: status_ticks.append(driver.sim.steps)
            driver._publish_diagnostics = lambda diag: diag_ticks.append(driver.sim.steps)  # type: ignore[method-assign]
            for _ in range(60):
                driver._tick()
            assert len(diag_ticks) == 6  # 100 Hz of 1 kHz
            assert not set(diag_ticks) & set(status_ticks)
            assert sorted(diag_ticks + status_ticks) == list(range(1, 61))
        finally:
            driver.sim.close()
            driver.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
