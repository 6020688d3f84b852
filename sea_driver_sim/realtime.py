"""Wall-clock 1 kHz loop that runs every due tick (rclpy timers skip ticks after a stall).

Tick k is due at ``t0 + k * period_s``. The loop sleeps to the next deadline, then runs every
tick that is due, catching up after a stall; a tick that starts more than one period after its
deadline counts as a deadline miss. If the loop falls more than ``max_lag_s`` behind, it drops
the backlog (every dropped tick counts as missed) and restarts its schedule from now, so a long
stall (a debugger, a suspended VM) does not make it run flat out for seconds.

The clock and sleep functions are injectable, so the schedule is unit-tested without waiting.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from sea_driver_sim.errors import InvalidConfig

# Default real-time factor of the paced simulated-time mode (driver ``sim_speed``, run_stack
# ``--sim-time``): measured on the 2-core VM to keep tracking as good as lockstep (docs/graph.md).
SIM_SPEED_DEFAULT = 2.0
# ... and the largest command delay (1 ms ticks) the paced driver lets build up before it holds a
# step for the tracker (driver ``sim_max_delay_ticks``).
SIM_MAX_DELAY_TICKS_DEFAULT = 4
# Default SCHED_FIFO priority of the driver's real-time loop when run by run_stack --realtime.
REALTIME_PRIORITY_DEFAULT = 10


@dataclass
class TickStats:
    """What the loop measured.

    Attributes:
        ticks: ticks run.
        deadline_misses: ticks started more than one period late, plus dropped ticks.
        dropped: ticks skipped by a resynchronisation after a lag above ``max_lag_s``.
        resyncs: how many times the schedule was restarted.
        lateness_s: per tick, start time minus deadline (only if recording).
        period_s: per tick, time since the previous tick's start (only if recording).
    """

    ticks: int = 0
    deadline_misses: int = 0
    dropped: int = 0
    resyncs: int = 0
    lateness_s: list[float] = field(default_factory=list)
    period_s: list[float] = field(default_factory=list)


def set_realtime_priority(priority: int) -> str:
    """Put the calling thread under SCHED_FIFO at ``priority`` (1..99); 0 leaves it alone.

    Returns a readable outcome (the loop keeps running without it if the OS refuses, e.g.
    without CAP_SYS_NICE): the caller logs a refusal as a warning, never fails on it.
    ``SCHED_RESET_ON_FORK`` is set too, so processes started from the thread (a worker pool)
    run under normal scheduling and cannot starve the loop.
    """
    if priority <= 0:
        return "normal scheduling"
    try:
        policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
        os.sched_setscheduler(0, policy, os.sched_param(int(priority)))
    except (AttributeError, OSError, ValueError) as exc:
        return f"SCHED_FIFO {priority} refused ({exc}); normal scheduling"
    return f"SCHED_FIFO priority {priority}"


def raise_python_threads(priority: int, skip: Iterable[int] = ()) -> str:
    """Put this process's other Python threads (the executor, a worker pool's feeder and result
    threads, watchers; by ``threading.enumerate``) under SCHED_FIFO ``priority``, but for the
    native thread ids in ``skip``; 0 leaves them alone.

    A real-time loop in Python shares the GIL with them: one preempted by another process while
    it held the GIL kept the loop waiting for milliseconds (re-planning sends the rt host a
    segment and its gains several times a second). At SCHED_FIFO below the loop they are not
    preempted by normal processes, and the switch interval bounds what the loop waits.
    ``SCHED_RESET_ON_FORK``: threads and processes they start (the gain worker) run normally.

    Returns:
        a readable outcome (the caller logs a refusal as a warning and carries on).
    """
    import threading

    if priority <= 0:
        return "normal scheduling"
    skipped = set(skip)
    policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
    raised, refused = [], []
    for thread in threading.enumerate():
        tid = thread.native_id
        if tid is None or tid in skipped or not thread.is_alive():
            continue
        try:
            os.sched_setscheduler(tid, policy, os.sched_param(int(priority)))
            raised.append(thread.name)
        except (AttributeError, OSError, ValueError) as exc:
            refused.append(f"{thread.name}: {exc}")
    if refused:
        return f"SCHED_FIFO {priority} refused for Python threads ({'; '.join(refused)}); raised {raised}"
    return f"SCHED_FIFO {priority} for {len(raised)} Python threads ({', '.join(raised)})"


class RealtimeTicker:
    """Runs ``tick_fn()`` once per period against a monotonic clock.

    Args:
        period_s: tick period (s, > 0).
        max_lag_s: backlog above which the schedule restarts (s, >= period_s).
        record: keep per-tick lateness and period (for benches; memory grows with run time).
        clock: monotonic time source in s.
        sleep: sleep function in s.

    Raises:
        InvalidConfig: bad period or lag.
    """

    def __init__(self, period_s: float, max_lag_s: float = 0.1, record: bool = False,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep):
        if not period_s > 0.0:
            raise InvalidConfig(f"period_s must be > 0, got {period_s!r}")
        if not max_lag_s >= period_s:
            raise InvalidConfig(f"max_lag_s must be >= period_s, got {max_lag_s!r}")
        self.period_s = float(period_s)
        self.max_lag_s = float(max_lag_s)
        self.record = record
        self.clock = clock
        self.sleep = sleep
        self.stats = TickStats()
        self.last_late_s = 0.0  # lateness of the tick running now (s), for the tick function to record

    def run(self, tick_fn: Callable[[], None], should_stop: Callable[[], bool],
            max_ticks: int | None = None) -> TickStats:
        """Tick until ``should_stop()`` is true (checked before every tick) or ``max_ticks`` ran."""
        st = self.stats
        period = self.period_s
        t0 = self.clock()
        k = 1  # index of the next tick to run (tick 0 is the start state)
        last_start: float | None = None
        while not should_stop() and (max_ticks is None or st.ticks < max_ticks):
            due = t0 + k * period
            now = self.clock()
            if now < due:
                self.sleep(due - now)
                continue
            late = now - due
            if late > self.max_lag_s:
                skipped = int(late // period)
                st.dropped += skipped
                st.deadline_misses += skipped
                st.resyncs += 1
                t0 = now - k * period  # this tick is due now
                late = 0.0
            elif late > period:
                st.deadline_misses += 1
            self.last_late_s = late
            tick_fn()
            st.ticks += 1
            if self.record:
                st.lateness_s.append(late)
                if last_start is not None:
                    st.period_s.append(now - last_start)
            last_start = now
            k += 1
        return st
