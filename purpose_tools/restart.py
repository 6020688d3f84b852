"""``run_stack.py --restart-failed``: restart a dead tracker or planner while the driver holds the arm.

The orchestrator's waits call :meth:`Stack.check_alive`; with ``--restart-failed`` a dead child
whose name has a recovery here is handed to :meth:`Restarter.handle` instead of failing the run:

- The child is started again with the same command (its log ``<name>.<n>.log``, n = 2, 3, ...)
  and keeps its name, so whichever layout ``child_commands`` builds, a child is restarted by its
  name alone.
- ``tracker``: the driver holds the arm meanwhile (its watchdog). Once the new tracker publishes
  its status, the original request is sent again with ``start_q_rad: "current"`` (a new
  request_id, cold): the planner plans from the measured pose, at rest, to the original target,
  and the new tracker executes that plan. ``arm_moving`` / ``no_current_state`` results and a
  rejection by the tracker (the arm moved between planning and activation) are retried every
  ``RETRY_S`` for up to ``REPLAN_TIMEOUT_S``. The handler returns once the new plan executes; the
  interrupted wait (usually "the end of the execution") then goes on.
- ``planner``: once the new planner is ``ready``, the request still without a result is sent
  again, unless the new planner received it already (``/planner/request`` is transient-local:
  a late-joining planner gets the last requests replayed; sending it again would solve it twice).
- Any other child (``driver``, ``recorder``, a host process that holds the driver) is not
  restarted: the arm or the bag is gone, the run fails with exit 1 as without the flag.

Each child is restarted at most ``MAX_RESTARTS`` times; a child dying while another is being
recovered fails the run. Every restart is listed in the summary's ``restarts`` (wall times, s,
from the moment the death was noticed).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from purpose_tools import graph as _graph
from purpose_tools.graph import Child, GraphError

MAX_RESTARTS = 3  # per child name
TRACKER_UP_TIMEOUT_S = 60.0  # the restarted tracker publishes its status
PLANNER_UP_TIMEOUT_S = 240.0  # the restarted planner is ready (its solver build)
LATCHED_GRACE_S = 2.0  # a restarted node gets the transient-local history within this
REPLAN_TIMEOUT_S = 60.0  # the re-plan from "current" may be retried for this long
RETRY_S = 0.5  # between re-plan attempts
RETRY_STATUSES = ("arm_moving", "no_current_state")  # results worth another try (the arm settles)
EXECUTION_START_TIMEOUT_S = 30.0  # the tracker executes the re-plan after its result


class Restarter:
    """Restarts dead children of a :class:`run_stack.Stack` (see the module docstring).

    Args:
        args: run_stack's options (``plan_timeout``).
        monitor: run_stack's monitor node (statuses, results, ``send``).
        req: the run's planning request (its target is the target of every re-plan).
    """

    def __init__(self, args: argparse.Namespace, monitor: Any, req: dict[str, Any]) -> None:
        self.args = args
        self.monitor = monitor
        self.req = req
        self.counts: dict[str, int] = {}
        self.events: list[dict[str, Any]] = []
        self._busy = False
        self._recoveries: dict[str, Callable[[Any, dict[str, Any]], None]] = {
            "tracker": self._recover_tracker,
            "planner": self._recover_planner,
        }

    def restartable(self, name: str) -> bool:
        return name in self._recoveries

    def handle(self, stack: Any, child: Child) -> bool:
        """Restart ``child`` (dead) and recover; False if it is not to be restarted (the caller fails)."""
        if self._busy or not self.restartable(child.name) or self.counts.get(child.name, 1) > MAX_RESTARTS:
            return False
        self._busy = True
        try:
            t_dead = time.monotonic()
            code = child.proc.returncode
            stack.progress.done(f"{child.name} died (exit code {code}); restarting it (--restart-failed); "
                                f"last output:\n{child.tail(8)}")
            event: dict[str, Any] = {"child": child.name, "exit_code": code}
            new = self.restart(stack, child)
            event["log"] = str(new.log_path)
            event["restarted_after_s"] = time.monotonic() - t_dead
            self._recoveries[child.name](stack, event)
            event["recovered_after_s"] = time.monotonic() - t_dead
            self.events.append(event)
            print(f"{child.name} recovered: " + ", ".join(
                f"{k} {v:.2f} s" if isinstance(v, float) else f"{k} {v}" for k, v in event.items()
                if k not in ("child", "log")), file=sys.stderr)
            return True
        finally:
            self._busy = False

    def restart(self, stack: Any, child: Child) -> Child:
        """Start ``child``'s command again under its name (log ``<name>.<n>.log``), replacing it."""
        n = self.counts.get(child.name, 1) + 1
        self.counts[child.name] = n
        if child._log is not None:
            child._log.close()
            child._log = None
        stack.children.remove(child)
        # the SIGKILLed process's shared-memory files (a 1-2 s tool run: not on the restart's path)
        threading.Thread(target=_graph.clean_shm, name="clean_shm", daemon=True).start()
        new = _graph.start_child(f"{child.name}.{n}", child.cmd, stack.env, stack.log_dir)
        new.name = child.name
        stack.children.append(new)
        print(f"restarted {child.name} (pid {new.pid}, log {new.log_path.name})", file=sys.stderr)
        return new

    # -- recoveries --------------------------------------------------------------------------

    def _recover_tracker(self, stack: Any, event: dict[str, Any]) -> None:
        m = self.monitor
        t0 = time.monotonic()
        n_before = len(m.tracker_status)
        stack.wait_for("the restarted tracker's status", lambda: len(m.tracker_status) > n_before,
                       TRACKER_UP_TIMEOUT_S, lambda el: f"restarting the tracker... {el:.1f} s")
        event["tracker_up_after_s"] = time.monotonic() - t0 + event["restarted_after_s"]
        # the transient-local history of /planner/trajectory (older plans) reaches it first
        up = time.monotonic()
        stack.wait_for("the restarted tracker's trajectory history",
                       lambda: _counter(m.tracker_last, "trajectories_received") > 0
                       or time.monotonic() - up > LATCHED_GRACE_S, LATCHED_GRACE_S + 5.0)
        deadline = time.monotonic() + REPLAN_TIMEOUT_S
        attempt = 0
        while True:
            attempt += 1
            rid = f"{self.req['request_id']}-restart{self.counts['tracker']}-{attempt}"
            replan = {**{k: v for k, v in self.req.items() if k != "warm_start"},
                      "request_id": rid, "start_q_rad": "current"}
            received_before = _counter(m.tracker_last, "trajectories_received")
            t_sent = time.monotonic()
            m.send(replan)
            print(f"re-planning from the measured state: {rid}", file=sys.stderr)
            stack.wait_for("the re-plan's result", lambda r=rid: r in m.results, self.args.plan_timeout,
                           lambda el: f"re-planning from the measured state... {el:.1f} s")
            res = m.results[rid]
            if not res["ok"]:
                if res["status"] in RETRY_STATUSES and time.monotonic() < deadline:
                    print(f"re-plan {rid}: {res['status']}: {res['message']}; retrying in {RETRY_S} s",
                          file=sys.stderr)
                    time.sleep(RETRY_S)
                    continue
                raise GraphError(f"re-plan after the tracker restart failed: {res['status']}: {res['message']}")
            event.setdefault("first_replan_ok_after_s", time.monotonic() - t0 + event["restarted_after_s"])
            outcome: list[str] = []

            def executing_or_rejected(before: int = received_before, since: float = t_sent,
                                      outcome: list[str] = outcome) -> bool:
                st = m.tracker_last
                rej = (st or {}).get("last_rejection")
                if isinstance(rej, dict) and isinstance(rej.get("trajectory_id"), int) \
                        and rej["trajectory_id"] > before:
                    outcome.append(f"rejected: {rej.get('reason')}: {rej.get('message')}")
                    return True
                if any(w >= since and s.get("state") == "executing"
                       and _counter(s, "trajectories_received") > before for w, s in list(m.tracker_status)):
                    outcome.append("executing")
                    return True
                return False

            stack.wait_for("the restarted tracker to execute the re-plan", executing_or_rejected,
                           EXECUTION_START_TIMEOUT_S)
            if outcome[0] == "executing":
                event["replan_attempts"] = attempt
                event["replan_request_id"] = rid
                event["executing_after_s"] = time.monotonic() - t0 + event["restarted_after_s"]
                return
            if time.monotonic() >= deadline:
                raise GraphError(f"the restarted tracker {outcome[0]}")
            print(f"re-plan {rid} {outcome[0]}; retrying", file=sys.stderr)
            time.sleep(RETRY_S)

    def _recover_planner(self, stack: Any, event: dict[str, Any]) -> None:
        m = self.monitor
        t0 = time.monotonic()

        def fresh_ready() -> bool:
            st = m.planner_status
            return (st is not None and st.get("state") in ("ready", "busy")
                    and float(st.get("uptime_s", 1e9)) <= time.monotonic() - t0 + 1.0)

        stack.wait_for("the restarted planner to be ready", fresh_ready, PLANNER_UP_TIMEOUT_S,
                       lambda el: f"restarting the planner (solver build)... {el:.1f} s")
        event["planner_up_after_s"] = time.monotonic() - t0 + event["restarted_after_s"]
        pending = [r for r in self._sent_ids() if r not in m.results]
        if not pending:
            return  # nothing was waiting for it
        ready = time.monotonic()
        stack.wait_for("the restarted planner's request history",
                       lambda: _counter(m.planner_status, "received") > 0 or time.monotonic() - ready > LATCHED_GRACE_S,
                       LATCHED_GRACE_S + 5.0)
        if _counter(m.planner_status, "received") > 0:
            event["request"] = "replayed by the transient-local topic"
            return
        for rid in pending:
            m.send(self._request_by_id(rid))
        event["request"] = f"re-sent {', '.join(pending)}"

    def _sent_ids(self) -> list[str]:
        ids = [self.req["request_id"]]
        for e in self.events:
            if "replan_request_id" in e:
                ids.append(e["replan_request_id"])
        return ids

    def _request_by_id(self, rid: str) -> dict[str, Any]:
        if rid == self.req["request_id"]:
            return self.req
        return {**{k: v for k, v in self.req.items() if k != "warm_start"}, "request_id": rid,
                "start_q_rad": "current"}


def _counter(st: dict[str, Any] | None, name: str) -> int:
    counters = (st or {}).get("counters")
    v = counters.get(name) if isinstance(counters, dict) else None
    return int(v) if isinstance(v, int) else 0
