"""Publishing off the 1 kHz thread: the loop hands messages over, a thread of its own sends them.

In the rt host (``purpose_control.rt_host``) every 1 kHz message goes to observers only (the
recorder, run_stack's monitor): the tracker gets its state by a call and the driver its command
the same way. Sending them costs the loop thread far more than computing them: a reliable Fast
DDS write over shared memory took 20 us with no reader and about 45 us more per reader in another
process (measured on the 2-core VM, docs/graph.md "Where the CPU goes"). rclpy releases the GIL
inside the write, so a second thread can do it on the other core while the loop computes the
next tick; the loop only appends to a deque. This is ros2_control's answer too
(``realtime_tools::RealtimePublisher``: the control loop never blocks on the middleware).

The rt host uses it in simulated time, where the loop's throughput is the real-time factor.
Paced at 2x with the recorder, side by side under the same load (2026-12-18): the loop thread
took 0.55-0.61 core with it against 0.74-0.90 core sending itself (the process 0.81-0.90 against
0.75-0.80 core: the hand-over costs a little in all). Both reached 2.00x at SCHED_FIFO; what
made earlier runs fall to 1.2-1.7x was the paced loop running at normal priority. Not in real
time: there the loop has the slack to send, and the GIL going back and forth with the sending
thread made more tick starts late (0.22 / 0.45 % against 0.07 / 0.21 %, side by side).

Nothing is dropped and the order is kept: when the backlog reaches ``max_backlog`` (the sending
thread starved) the loop sends the backlog and the message itself, slower but complete, and
counts them in ``direct``. ``close``
sends whatever is still queued before it returns, so the last state and the last diagnostics
reach the recorder before the publishers are destroyed.

ROS-free: it queues callables, so it is unit-tested without a graph.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from typing import Any

from sea_driver_sim.realtime import set_realtime_priority

MAX_BACKLOG_DEFAULT = 4000  # messages: 1 s of the rt host's four 1 kHz-ish streams at 1x


class LoopPublisher:
    """One sending thread for the messages a real-time loop hands over.

    Args:
        name: thread name (``ps`` and py-spy show it).
        priority: SCHED_FIFO priority of the sending thread (0 = normal scheduling). Below the
            loop's, above everything else: if it were preempted while holding the GIL, the loop
            would wait for it.
        max_backlog: queued messages above which :meth:`send` runs the call itself.
    """

    def __init__(self, name: str = "loop_publisher", priority: int = 0,
                 max_backlog: int = MAX_BACKLOG_DEFAULT) -> None:
        if max_backlog < 1:
            raise ValueError(f"max_backlog must be >= 1, got {max_backlog}")
        self.max_backlog = int(max_backlog)
        self.priority = int(priority)
        self.sent = 0          # calls run by the sending thread
        self.direct = 0        # calls the loop ran itself (backlog full or closed)
        self.errors = 0        # calls that raised (logged by the caller through last_error)
        self.last_error: str | None = None
        self.priority_outcome = ""
        self._queue: deque[tuple[Callable[[Any], Any], Any]] = deque()
        # held for each take-and-send, so that a loop sending the backlog itself keeps the order
        self._order = threading.Lock()
        self._wake = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    # --------------------------------------------------------------- loop thread
    def send(self, fn: Callable[[Any], Any], arg: Any) -> None:
        """Have ``fn(arg)`` run by the sending thread, in order (call :meth:`flush` after a tick's
        messages). Runs it now instead when the backlog is full or the publisher is closed."""
        if self._closed or len(self._queue) >= self.max_backlog:
            with self._order:
                self._drain_here()
                self.direct += 1
                self._call(fn, arg)
            return
        self._queue.append((fn, arg))

    def flush(self) -> None:
        """Wake the sending thread (once per tick: an Event.set costs the loop about 1 us)."""
        if self._queue:
            self._wake.set()

    @property
    def backlog(self) -> int:
        return len(self._queue)

    @property
    def thread_id(self) -> int | None:
        """Native id of the sending thread (it sets its own priority)."""
        return self._thread.native_id

    # --------------------------------------------------------------- sending thread
    def _call(self, fn: Callable[[Any], Any], arg: Any) -> None:
        try:
            fn(arg)
        except Exception as exc:  # noqa: BLE001 - one bad message must not stop the stream
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"

    def _run(self) -> None:
        self.priority_outcome = set_realtime_priority(self.priority)
        queue, wake = self._queue, self._wake
        order = self._order
        while True:
            wake.wait()
            wake.clear()
            while queue:
                with order:
                    if not queue:
                        break
                    fn, arg = queue.popleft()
                    self._call(fn, arg)
                    self.sent += 1
            if self._closed:
                return

    def _drain_here(self) -> None:
        """Send the backlog from the calling thread (``_order`` held)."""
        while self._queue:
            fn, arg = self._queue.popleft()
            self.direct += 1
            self._call(fn, arg)

    def close(self, timeout_s: float = 5.0) -> bool:
        """Send what is queued, stop the thread; later sends run directly.

        Returns:
            False if the thread did not finish within ``timeout_s`` (what is queued is sent here
            all the same).
        """
        self._closed = True
        self._wake.set()
        self._thread.join(timeout_s)
        with self._order:  # appended between the thread's last look and _closed, or left by it
            self._drain_here()
        return not self._thread.is_alive()
