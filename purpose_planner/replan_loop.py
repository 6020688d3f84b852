"""The planner node's re-planning loop (issue 14, item 2), ROS-free: a thread that re-solves the
rest of the task at ``rate_hz`` (:mod:`purpose_planner.replan`) and hands each new segment to
``publish(plan, splice_s, tag)``.

Its inputs, all pushed in by the node:

- :meth:`ReplanLoop.start_session`: a plan the node has just published (the task's request and
  the plan, which starts when the tracker takes it: its start is learnt from the status);
- :meth:`ReplanLoop.on_tracker_status`: the tracker's status (``msgs_json/tracker_status``): the
  measured state at ``stamp_s``, the active trajectory's time (so its start on the states' clock,
  ``stamp_s - trajectory.t_s``), the estimator's payload and external force, and how old it
  already was (since the tracker published it); or ``poll_status``, which the loop's own thread
  calls at each sample for the newest status (the node's polled subscription: no executor in
  between, whose thread a solve in this one starves of the GIL);
- :meth:`ReplanLoop.set_target`: a new target (``/planner/target``).

The segment in force is found by its start: each published segment's splice is remembered, and
the status's active start matching one (within 2 ms) says which one the tracker follows (the
first plan, published with stamp 0, matches any start until a splice does). Figures for the
summary: :meth:`ReplanLoop.stats` (count, rate, solve and sample latency quantiles, failures,
the statuses' age when a sample read them).

A status's age (wall time since the tracker published it) is absorbed by the prediction: the
splice is at least ``lead`` after *now* (the state's stamp plus its age), not after the state, so
an older state still leaves the sample, the transport and the gains their ``lead``; a state older
than ``STATUS_MAX_AGE_LEADS`` x lead is not planned from (``skipped_stale``: the prediction with
the tracking error held would span more than twice the lead).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from purpose_planner.replan import RTI_FALLBACK_VIOLATION, InForce, ReplanOptions, ReplanResult, replan

LOG = logging.getLogger("purpose_planner.replan_loop")
# a tracker status older than this many leads is not planned from (see the module docstring; it
# was a fixed 0.1 s of wall time since the executor's callback, which a solve holding the GIL
# exceeded: 53 of 54 samples skipped at load 17-20)
STATUS_MAX_AGE_LEADS = 1.0
MATCH_TOL_S = 2e-3
# A segment published this long before its splice (the transport, decode and gains of a shrinking
# segment take a few ms) is taken as pending: the loop waits for it or iterates on its knot.
READY_MARGIN_S = 0.01
MAX_KEPT = 4000  # latencies kept for the quantiles

# poll_status() -> (status, age_s since the tracker published it, messages taken) or None: none new
StatusPoll = Callable[[], "tuple[dict[str, Any], float, int] | None"]
# wait_status(timeout_s) -> True when a status is waiting (the polled subscription's wait set)
StatusWait = Callable[[float], bool]
# A sample starts from a status this fresh: older (the tracker publishes at 50 Hz, so up to 20 ms),
# the sample waits up to FRESH_WAIT_S for the next one. Measured (real time, lead 0.15 s): the
# polled status was 11 ms old at the median, 21 ms at p99, all of it in state -> in force.
FRESH_AGE_S = 0.002
FRESH_WAIT_S = 0.025
# splice "time": the least time a sample is left before its splice (a status older than the lead
# less this moves the splice later)
SAMPLE_MIN_S = 0.03
# splice "time": a full re-solve after this many samples in a row whose step was far from
# feasible (a step not used is not iterated on there: the next sample starts again from the plan
# in force, so one bad step is one sample lost, not a reason for a full solve). Measured (strong
# lift, real time, 20 Hz): at 2, 0-3 fallbacks a run, each spliced 0.4 s after its state (the
# in-force p99 0.40-0.44 s in those runs); the steps near the joint-2 speed cap fail 2-3 samples
# in a row and then work again from the plan in force.
FAR_STEPS_BEFORE_FULL = 5


@dataclass
class _Segment:
    plan: Any
    splice_s: float  # 0: the first plan (starts on receipt)
    lam: tuple[np.ndarray, np.ndarray] | None = None
    on_time: bool = True  # published with READY_MARGIN_S to spare before its splice
    used: bool = True     # a usable solution (False: an RTI step not used, kept as the iterate)


SAME_Q_RAD, SAME_U_NM = 1e-4, 0.02   # a re-iterated segment this close to the pending one is not sent


def _close(a: Any, b: Any) -> bool:
    """Two plans on the same knots whose positions and torques differ by less than SAME_*."""
    return (a.q.shape == b.q.shape and float(np.abs(a.q - b.q).max()) < SAME_Q_RAD
            and float(np.abs(a.u - b.u).max()) < SAME_U_NM and abs(a.duration_s - b.duration_s) < 1e-3)


def quantiles(values: Any) -> dict[str, float | None]:
    a = np.asarray(list(values), dtype=float)
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


class ReplanLoop:
    """See the module docstring. ``planner_lock`` serialises the planner with the node's worker."""

    def __init__(self, planner: Any, options: ReplanOptions,
                 publish: Callable[[Any, float, str], None], planner_lock: threading.Lock,
                 use_estimate: bool = True, poll_status: StatusPoll | None = None,
                 wait_status: StatusWait | None = None) -> None:
        self.planner = planner
        self.options = options
        self.publish = publish
        self.lock = planner_lock
        self.use_estimate = use_estimate
        self.poll_status = poll_status
        self.wait_status = wait_status
        self._far_steps = 0   # samples in a row whose real-time iteration was far from feasible
        self._mx = threading.Lock()
        self._request: Any = None
        self._segments: list[_Segment] = []
        self._status: dict[str, Any] | None = None
        self._status_wall = 0.0
        self._target: tuple[float, float] | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self.counters = {"samples": 0, "published": 0, "failed": 0, "skipped_no_state": 0, "skipped_pending": 0,
                         "skipped_stale": 0, "horizon_ended": 0}
        self.solve_s: deque[float] = deque(maxlen=MAX_KEPT)
        self.sample_s: deque[float] = deque(maxlen=MAX_KEPT)
        self.jump_q_rad: deque[float] = deque(maxlen=MAX_KEPT)
        # state stamp -> splice of each published segment (when it is in force if it arrives in time)
        self.splice_after_state_s: deque[float] = deque(maxlen=MAX_KEPT)
        self.first_publish_wall: float | None = None
        self.last_publish_wall: float | None = None
        self.last_status = ""
        self._seq = 0
        # the newest solution (published or not) the next sample iterates on; None: the plan in force
        self._iterate: _Segment | None = None
        self._dual_init = False
        self._full_next = False   # rti: the next sample re-solves fully (a moved target, a far step)
        self.qp_iterations: deque[int] = deque(maxlen=MAX_KEPT)
        self.status_age_s: deque[float] = deque(maxlen=MAX_KEPT)  # at each sample that had a status
        self.statuses_taken: deque[int] = deque(maxlen=MAX_KEPT)  # per poll that found one
        # published (wall) - stamp (states' clock) of each status, less its least: how late the
        # tracker published it (real time only: in simulated time the two clocks run apart)
        self._pub_minus_stamp_min: float | None = None
        self.tracker_lag_s: deque[float] = deque(maxlen=MAX_KEPT)
        self.failures: dict[str, int] = {}   # samples not published, by why (the status's head)
        # the fast task: each published segment's (splice, release) on the states' clock, and the
        # first plan's start there (a re-planned throw's release moves with its duration)
        self.segment_releases: deque[tuple[float, float]] = deque(maxlen=64)
        self.first_start_s: float | None = None

    # -- inputs (executor thread) -----------------------------------------------------------
    def start_session(self, request: Any, plan: Any) -> None:
        with self._mx:
            self._request = request
            self._segments = [_Segment(plan, 0.0)]
            self._target = None
            self._iterate = None
            self._dual_init = self.options.method == "rti"
            self._full_next = False
        self._wake.set()

    def on_tracker_status(self, status: dict[str, Any], age_s: float = 0.0) -> None:
        """The newest tracker status, ``age_s`` after the tracker published it (wall clock)."""
        with self._mx:
            self._status = status
            self._status_wall = time.monotonic() - max(float(age_s), 0.0)
            stamp = status.get("stamp_s")
            if isinstance(stamp, (int, float)):
                d = self._status_wall - float(stamp)
                least = d if self._pub_minus_stamp_min is None else min(d, self._pub_minus_stamp_min)
                self._pub_minus_stamp_min = least
                self.tracker_lag_s.append(d - least)

    def max_status_age_s(self) -> float:
        return STATUS_MAX_AGE_LEADS * self.options.lead_s

    def set_target(self, x_m: float, y_m: float) -> None:
        with self._mx:
            moved = self._target != (float(x_m), float(y_m))
            self._target = (float(x_m), float(y_m))
            self._full_next = self._full_next or (moved and self.options.method == "rti")

    # -- the loop ---------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="planner-replan", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> bool:
        self._stop.set()
        self._wake.set()
        if self._thread is None:
            return True
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def _run(self) -> None:
        period = 1.0 / self.options.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now < next_t:
                self._stop.wait(next_t - now)
                continue
            next_t = max(next_t + period, now)  # a sample longer than the period: the next one at once
            try:
                self.sample()
            except Exception:  # noqa: BLE001 - the loop must survive any solver failure
                LOG.exception("re-plan sample failed")
                self.counters["failed"] += 1

    def _in_force(self, status: dict[str, Any]) -> tuple[_Segment, float] | None:
        traj = status.get("trajectory")
        if status.get("state") != "executing" or not isinstance(traj, dict):
            return None
        start_s = float(status["stamp_s"]) - float(traj["t_s"])
        for seg in reversed(self._segments):
            if seg.splice_s > 0.0 and abs(seg.splice_s - start_s) < MATCH_TOL_S:
                return seg, seg.splice_s
        first = self._segments[0] if self._segments else None
        if first is not None and len(self._segments) >= 1 and first.splice_s == 0.0:
            # the first plan, unless the tracker already follows a later one we do not know
            later = [s for s in self._segments[1:] if s.splice_s <= start_s + MATCH_TOL_S]
            if not later:
                return first, start_s
        return None

    def sample(self) -> ReplanResult | None:
        """One re-plan sample (the loop's body; public for tests)."""
        t0 = time.perf_counter()
        if self.poll_status is not None:
            got = self.poll_status()   # the newest status, taken by this thread now
            if (self.wait_status is not None and self._request is not None
                    and (got is None or got[1] > FRESH_AGE_S) and self.wait_status(FRESH_WAIT_S)):
                # the next status is due within 20 ms: a sample from it splices that much sooner
                got = self.poll_status() or got
            if got is not None:
                self.on_tracker_status(got[0], got[1])
                self.statuses_taken.append(int(got[2]))
        with self._mx:
            request, status, age = self._request, self._status, time.monotonic() - self._status_wall
            target = self._target
            found = self._in_force(status) if (request is not None and status is not None) else None
        if request is None:
            return None
        if status is not None:
            self.status_age_s.append(age)
        if status is not None and age > self.max_status_age_s():
            self.counters["skipped_stale"] += 1
            return None
        if status is None or found is None or status.get("measured") is None:
            self.counters["skipped_no_state"] += 1
            return None
        seg, start_s = found
        if seg is self._segments[0] and self.first_start_s is None:
            self.first_start_s = start_s
        stamp_s = float(status["stamp_s"])
        # splice "knot": a lead after now (the state's stamp + its age; the prediction absorbs the
        # age); "time": a lead after the state (its status is fresh: 0.3 ms p50, 3 ms p99), so the
        # segment is in force exactly a lead after it, unless the status is so old that the sample
        # would be left less than SAMPLE_MIN_S
        if self.options.splice == "time" and self.options.method == "rti":
            lead_s = max(self.options.lead_s, age + SAMPLE_MIN_S)
        else:
            lead_s = self.options.lead_s + age
        options = replace(self.options, lead_s=lead_s, fallback_lead_s=self.options.fallback_lead_s + age)
        with self._mx:
            pending = [s for s in self._segments if s.on_time and s.splice_s > start_s + MATCH_TOL_S
                       and s.splice_s > stamp_s]
        # A segment published in time and still pending: the tracker checks a new segment's start
        # against the trajectory it follows, predicted to the splice. A sample whose splice is
        # still ``lead`` ahead of it iterates on its knot (its result supersedes it at the tracker
        # and starts from the same in-force state); one nearer waits until it is in force (a
        # segment planned from the older one would arrive after the switch and start off it).
        # Splice "time" (real-time iterations): a pending segment that takes over before this
        # sample's splice is what the tracker follows there, so the state is predicted on it
        # instead (the tracking error measured against the one in force now) and the sample is
        # not lost (at 20 Hz with a 45 ms lead the status often predates the last splice).
        at_splice: InForce | None = None
        if pending and stamp_s + lead_s > max(s.splice_s for s in pending):
            if self.options.splice == "time" and self.options.method == "rti" and not self._full_next:
                last = max(pending, key=lambda s: s.splice_s)
                at_splice = InForce(last.plan, last.splice_s, *(last.lam or (None, None)))
                self.counters["on_pending"] = self.counters.get("on_pending", 0) + 1
            else:
                self.counters["skipped_pending"] += 1
                return None
        if self._dual_init:
            # the first plan's multipliers (a one-off plan carries none): two RTI steps at it
            from purpose_planner.replan import initial_multipliers

            with self.lock:
                lx, lg, _ = initial_multipliers(self.planner, request, seg.plan, splice=self.options.splice)
            seg.lam = (lx, lg)
            self._dual_init = False
            self.counters["dual_init"] = self.counters.get("dual_init", 0) + 1
            return None
        self.counters["samples"] += 1
        meas = status["measured"]
        payload = force = None
        est = status.get("estimate")
        if self.use_estimate and isinstance(est, dict):
            payload = float(est["payload_kg"])
            force = (float(est["force_n"][0]), float(est["force_n"][1]))
        lam = seg.lam if seg.lam is not None else (None, None)
        it = self._iterate
        if it is not None and not it.used and it.splice_s < stamp_s + lead_s:
            it = None   # a step not used is iterated on its own knot only, never shifted on (it diverged)
        iterate = None if it is None or it is seg else InForce(it.plan, it.splice_s, *(it.lam or (None, None)))
        with self.lock:
            res = replan(self.planner, request, InForce(seg.plan, start_s, lam[0], lam[1]),
                         stamp_s, np.asarray(meas["q_rad"]), np.asarray(meas["qd_rad_s"]),
                         options, target_m=target, payload_kg=payload, external_force_n=force,
                         iterate=iterate, full=self._full_next, in_force_at_splice=at_splice)
        self.last_status = res.status
        LOG.debug("re-plan: state %.4f start %.4f splice %.4f q %s -> %s (%s, %.3f s)", stamp_s,
                  start_s, res.splice_s, np.round(meas["q_rad"], 4).tolist(),
                  None if res.plan is None else np.round(res.plan.q[0], 4).tolist(), res.status, res.solve_s)
        if res.status == "horizon_ended":
            self.counters["horizon_ended"] += 1
            with self._mx:
                self._request = None  # the rest runs as planned
            return res
        self.solve_s.append(res.solve_s)
        if res.detail:
            self.qp_iterations.append(int(res.detail.get("qp_iterations", 0)))
        new = res.plan if res.ok else res.candidate
        if new is not None and res.lam is not None:
            self._iterate = _Segment(new, res.splice_s, res.lam, used=res.ok)
        if self.options.method == "rti":
            if res.method == "full" and res.ok:
                self._full_next = False
                self.counters["full_fallbacks"] = self.counters.get("full_fallbacks", 0) + 1
            elif not res.ok and res.violation > RTI_FALLBACK_VIOLATION:
                self._far_steps += 1
                if self.options.splice != "time" or self._far_steps >= FAR_STEPS_BEFORE_FULL:
                    self._full_next = True
                    self._far_steps = 0
            if res.ok:
                self._far_steps = 0
        if not res.ok or res.plan is None:
            self.counters["failed"] += 1
            why = res.status.split(":")[0]   # "not used", "limit_violation", "invalid", ...
            self.failures[why] = self.failures.get(why, 0) + 1
            return res
        with self._mx:
            same = [s for s in self._segments if s.on_time and abs(s.splice_s - res.splice_s) < MATCH_TOL_S
                    and s.splice_s > stamp_s]
        if same and _close(same[-1].plan, res.plan):
            # an iteration on a pending knot that changes nothing worth new gains at the tracker
            # (the rt host's worker computes gains for every segment): kept as the iterate only
            self.counters["unchanged"] = self.counters.get("unchanged", 0) + 1
            return res
        self._seq += 1
        tag = f"replan:{self._seq}:{round(res.state_stamp_s * 1e9)}"
        # the state's stamp is the clock the splice is on; the sample took this long after it
        spare = res.splice_s - stamp_s - age - (time.perf_counter() - t0)
        with self._mx:
            published = _Segment(res.plan, res.splice_s, res.lam, on_time=spare > READY_MARGIN_S)
            self._segments.append(published)
            del self._segments[1:-8]  # the first and the newest few
        self._iterate = published
        self.publish(res.plan, res.splice_s, tag)
        self.counters["published"] += 1
        ri = res.plan.release_index
        if ri is not None:
            self.segment_releases.append((res.splice_s, res.splice_s + float(res.plan.t[ri] - res.plan.t[0])))
        self.jump_q_rad.append(res.jump_q_rad)
        self.splice_after_state_s.append(res.splice_s - res.state_stamp_s)
        wall = time.monotonic()
        self.first_publish_wall = self.first_publish_wall or wall
        self.last_publish_wall = wall
        self.sample_s.append(time.perf_counter() - t0)
        return res

    def stats(self) -> dict[str, Any]:
        """``replan`` block figures of the planner side (``msgs_json`` free-form, JSON-safe)."""
        span = (self.last_publish_wall or 0.0) - (self.first_publish_wall or 0.0)
        n = self.counters["published"]
        return {
            "method": self.options.method, "rate_hz_target": self.options.rate_hz, "lead_s": self.options.lead_s,
            "counters": dict(self.counters),
            "rate_hz": (n - 1) / span if n > 1 and span > 0 else None,
            "solve_s": quantiles(self.solve_s), "sample_s": quantiles(self.sample_s),
            "splice_after_state_s": quantiles(self.splice_after_state_s),
            "max_jump_q_rad": max(self.jump_q_rad) if self.jump_q_rad else None,
            "qp_iterations": quantiles(self.qp_iterations),
            "status_age_s": quantiles(self.status_age_s), "max_status_age_s": self.max_status_age_s(),
            "statuses_taken": quantiles(self.statuses_taken), "tracker_lag_s": quantiles(self.tracker_lag_s),
            "last_status": self.last_status, "failures": dict(self.failures),
            "first_start_s": self.first_start_s, "segment_releases_s": [list(r) for r in self.segment_releases],
        }


def options_from(rate_hz: float, lead_s: float, method: str) -> ReplanOptions:
    return replace(ReplanOptions(), rate_hz=float(rate_hz), lead_s=float(lead_s), method=str(method))
