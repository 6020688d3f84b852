"""Watchdog, command/reset parsing, the real-time tick schedule and the diagnostics report."""

from __future__ import annotations

import json
import math

import pytest

import msgs_json
from sea_driver_sim.commands import parse_reset, parse_torque_command
from sea_driver_sim.errors import InvalidCommand, InvalidConfig, InvalidReset
from sea_driver_sim.realtime import RealtimeTicker
from sea_driver_sim.report import COUNTER_NAMES, diagnostics
from sea_driver_sim.sim import SeaArmSim, SimConfig
from sea_driver_sim.watchdog import TRACKING, ZERO_TORQUE, Watchdog


# ----------------------------------------------------------------------------- watchdog
def test_watchdog_starts_in_zero_torque_with_damping():
    wd = Watchdog(timeout_s=0.05, damping_nms_rad=5.0)
    assert wd.command(0.0, [1.0, -2.0, 0.0]) == [-5.0, 10.0, -0.0]
    assert wd.mode == ZERO_TORQUE and wd.trips == 0


def test_watchdog_times_out_and_resumes():
    wd = Watchdog(timeout_s=0.05, damping_nms_rad=2.0)
    wd.feed(1.000, [1.0, 2.0, 3.0])
    assert wd.command(1.050, [0.0, 0.0, 0.0]) == [1.0, 2.0, 3.0]   # exactly at the timeout: fresh
    assert wd.mode == TRACKING
    assert wd.command(1.0501, [1.0, 0.0, 0.0]) == [-2.0, -0.0, -0.0]
    assert wd.mode == ZERO_TORQUE and wd.trips == 1
    wd.command(1.2, [0.0, 0.0, 0.0])
    assert wd.trips == 1                                            # one trip per stale period
    wd.feed(1.3, [4.0, 5.0, 6.0])
    assert wd.command(1.31, [0.0, 0.0, 0.0]) == [4.0, 5.0, 6.0] and wd.mode == TRACKING
    wd.reset()
    assert wd.command(1.31, [0.0, 0.0, 0.0]) == [0.0, 0.0, 0.0] and wd.mode == ZERO_TORQUE


@pytest.mark.parametrize("timeout, damping", [(0.0, 1.0), (-1.0, 1.0), (math.nan, 1.0), (0.05, -1.0)])
def test_watchdog_rejects_bad_parameters(timeout, damping):
    with pytest.raises(InvalidConfig):
        Watchdog(timeout, damping)


# ----------------------------------------------------------------------------- commands
def test_torque_command_reordered_by_name():
    assert parse_torque_command(["joint3", "joint1", "joint2"], [3.0, 1.0, 2.0]) == [1.0, 2.0, 3.0]
    assert parse_torque_command([], [1.0, 2.0, 3.0]) == [1.0, 2.0, 3.0]


@pytest.mark.parametrize("names, efforts", [
    (["joint1", "joint2", "joint3"], [math.nan, 0.0, 0.0]),
    (["joint1", "joint2", "joint3"], [0.0, math.inf, 0.0]),
    (["joint1", "joint2", "joint3"], [0.0, 0.0]),
    (["joint1", "joint2"], [0.0, 0.0, 0.0]),
    (["joint1", "joint2", "elbow"], [0.0, 0.0, 0.0]),
    (["joint1", "joint1", "joint2"], [0.0, 0.0, 0.0]),
    ([], [0.0, 0.0, 0.0, 0.0]),
])
def test_bad_torque_commands_raise(names, efforts):
    with pytest.raises(InvalidCommand):
        parse_torque_command(names, efforts)


def test_reset_parsing():
    assert parse_reset('{"q_rad": [0.1, 0.2, 0.3], "payload_kg": 6}') == ((0.1, 0.2, 0.3), 6.0)
    assert parse_reset('{"q_rad": [0, 0, 0]}') == ((0.0, 0.0, 0.0), None)


@pytest.mark.parametrize("text", [
    "not json", "[1, 2, 3]", '{"payload_kg": 2}', '{"q_rad": [0, 0]}', '{"q_rad": [0, NaN, 0]}',
    '{"q_rad": [0, 0, 0], "payload_kg": -1}', '{"q_rad": [0, 0, 0], "payload_kg": "6"}',
    '{"q_rad": [0, 0, 0], "mass": 1}', '{"q_rad": [true, 0, 0]}',
])
def test_bad_resets_raise(text):
    with pytest.raises(InvalidReset):
        parse_reset(text)


# ----------------------------------------------------------------------------- realtime
class FakeClock:
    """Monotonic time that only moves when the loop sleeps or a tick 'costs' time."""

    def __init__(self) -> None:
        self.t = 100.0
        self.sleeps: list[float] = []

    def now(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.sleeps.append(dt)
        self.t += dt


def test_ticker_runs_on_schedule_without_misses():
    clk = FakeClock()
    ticker = RealtimeTicker(1e-3, record=True, clock=clk.now, sleep=clk.sleep)
    times: list[float] = []
    st = ticker.run(lambda: times.append(clk.t), lambda: False, max_ticks=50)
    assert st.ticks == 50 and st.deadline_misses == 0
    assert times == pytest.approx([100.0 + 1e-3 * (k + 1) for k in range(50)])
    assert max(st.period_s) == pytest.approx(1e-3) and min(st.period_s) == pytest.approx(1e-3)


def test_ticker_catches_up_every_due_tick_after_a_stall():
    clk = FakeClock()
    ticker = RealtimeTicker(1e-3, max_lag_s=0.1, record=True, clock=clk.now, sleep=clk.sleep)
    count = [0]

    def tick() -> None:
        count[0] += 1
        if count[0] == 10:
            clk.t += 0.0205  # a 20.5 ms stall inside tick 10

    st = ticker.run(tick, lambda: False, max_ticks=60)
    assert st.ticks == 60 and st.dropped == 0
    # Ticks 11..30 start late by more than a period (20 of them); tick 31 is 0.5 ms late.
    assert st.deadline_misses == 19
    assert clk.t == pytest.approx(100.0 + 60e-3)   # back on the original schedule


def test_ticker_resyncs_after_a_long_stall():
    clk = FakeClock()
    ticker = RealtimeTicker(1e-3, max_lag_s=0.05, clock=clk.now, sleep=clk.sleep)
    count = [0]

    def tick() -> None:
        count[0] += 1
        if count[0] == 5:
            clk.t += 0.5

    st = ticker.run(tick, lambda: False, max_ticks=20)
    assert st.resyncs == 1 and st.dropped >= 490 and st.deadline_misses >= st.dropped
    assert st.ticks == 20


def test_ticker_stops_when_asked():
    clk = FakeClock()
    ticker = RealtimeTicker(1e-3, clock=clk.now, sleep=clk.sleep)
    st = ticker.run(lambda: None, lambda: ticker.stats.ticks >= 7)
    assert st.ticks == 7


# ----------------------------------------------------------------------------- report
def test_diagnostics_report_matches_schema_and_round_trips():
    with SeaArmSim(SimConfig(payload_kg=2.0, q0_rad=(0.3, 0.3, 0.3))) as sim:
        for _ in range(20):
            sim.step([1.0, 2.0, 3.0])
        m = sim.measure()
        counters = {k: i for i, k in enumerate(COUNTER_NAMES)}
        report = diagnostics(m, stamp_s=12.5, mode="tracking", clock_mode="sim", lockstep=True,
                             payload_kg=sim.payload_kg, counters=counters, last_rejection=None)
    text = msgs_json.encode("sea_diagnostics", report)
    back = msgs_json.decode("sea_diagnostics", text)
    assert back["motor_q_rad"] == pytest.approx(m.motor_q_rad.tolist())
    assert back["counters"]["deadline_misses"] == counters["deadline_misses"]
    bad = json.loads(text)
    bad["mode"] = "dancing"
    with pytest.raises(msgs_json.MessageError):
        msgs_json.validate("sea_diagnostics", bad)


def test_python_threads_are_raised_below_the_loop_and_their_children_run_normally():
    """The rt host's other Python threads go to SCHED_FIFO (they share the GIL with the loop);
    a skipped one and the threads they start later keep normal scheduling (reset on fork)."""
    import os
    import threading

    from sea_driver_sim.realtime import raise_python_threads

    assert raise_python_threads(0) == "normal scheduling"
    go, started = threading.Event(), threading.Event()
    policies: dict[str, int] = {}

    def worker() -> None:
        started.set()
        go.wait(5.0)
        child = threading.Thread(target=lambda: policies.update(child=os.sched_getscheduler(0)))
        child.start()
        child.join()

    t = threading.Thread(target=worker, name="to_raise")
    skipped = threading.Thread(target=lambda: go.wait(5.0), name="to_skip")
    t.start()
    skipped.start()
    started.wait(5.0)
    before = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    try:
        # (every thread but ``t`` skipped: other tests' threads in this process stay as they are)
        outcome = raise_python_threads(3, skip=[th.native_id for th in threading.enumerate() if th is not t])
        if "refused" in outcome:  # no CAP_SYS_NICE here: the refusal is reported, nothing raised
            assert os.sched_getscheduler(t.native_id) == os.SCHED_OTHER
            return
        assert "to_raise" in outcome and "to_skip" not in outcome and "MainThread" not in outcome
        policy = os.sched_getscheduler(t.native_id)
        assert policy & ~getattr(os, "SCHED_RESET_ON_FORK", 0) == os.SCHED_FIFO
        assert os.sched_getparam(t.native_id).sched_priority == 3
        assert os.sched_getscheduler(skipped.native_id) == os.SCHED_OTHER
        assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before
    finally:
        go.set()
        t.join()
        skipped.join()
    assert policies["child"] == os.SCHED_OTHER
