"""Scenarios of issue 14, item 4 (``run_stack.py --scenario NAME``): what happens to the arm when,
and the figures of each run, computed from arrays. Pure: no ROS, no processes (unit-tested in
tests/test_scenarios.py); run_stack.py publishes the events and collects the arrays.

Every event is due at a *reference time*: seconds since the start of the plan's execution on the
driver's clock (the tracker status's ``stamp_s - trajectory.t_s``). The events reach the graph by
the topics a real world would use: ``/planner/target`` (the target moves), ``/sim/external_push``
(a force for a while), ``/sim/external_wrench`` (a held force), ``/sim/payload`` (the load on the
simulated arm).

- ``moving-target``: 1.0 s into the strong lift the target moves from (0, 0.86) to (0.10, 0.80) m.
- ``push``: 30 N along +x on the end effector for 0.2 s at 1.5 s.
- ``heavy-payload``: 7.5 kg on the simulated arm (from the execution's start) while 6 kg is planned.
- ``pull``: a steady 20 N sideways (+x) pull on the end effector during the lift (from its start,
  held to the end of the run).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# EE positions (m) of the moving target
MOVING_TARGET_FROM_M = (0.0, 0.86)
MOVING_TARGET_TO_M = (0.10, 0.80)
MOVING_TARGET_AT_S = 1.0
PUSH_FORCE_N = (30.0, 0.0)
PUSH_AT_S = 1.5
PUSH_DURATION_S = 0.2
PLANNED_PAYLOAD_KG = 6.0
HEAVY_PAYLOAD_KG = 7.5
PULL_FORCE_N = (20.0, 0.0)
BACK_WITHIN_M = 0.01  # push: "back within 1 cm" of the plan


@dataclass(frozen=True)
class Event:
    """One input to the graph at a reference time.

    Attributes:
        t_s: reference time (s since the execution's start).
        topic: the topic it is published on.
        kind: ``target`` (x, y m), ``push`` (fx, fy N, duration s), ``wrench`` (fx, fy N held),
            ``payload`` (kg).
        values: the numbers of the kind above.
    """

    t_s: float
    topic: str
    kind: str
    values: tuple[float, ...]

    def push_json(self) -> str:
        """The ``/sim/external_push`` message (schema msgs_json/sim_push)."""
        if self.kind != "push":
            raise ValueError(f"not a push: {self}")
        return json.dumps({"force_n": [self.values[0], self.values[1]], "duration_s": self.values[2]})

    def to_dict(self) -> dict[str, Any]:
        return {"t_s": self.t_s, "topic": self.topic, "kind": self.kind, "values": list(self.values)}


@dataclass(frozen=True)
class Scenario:
    """A scenario: the request's task, target and payload, its events, the final target."""

    name: str
    description: str
    events: tuple[Event, ...]
    task: str = "strong"
    target_m: tuple[float, float] = MOVING_TARGET_FROM_M
    payload_kg: float = PLANNED_PAYLOAD_KG
    final_target_m: tuple[float, float] = MOVING_TARGET_FROM_M
    metrics: tuple[str, ...] = field(default_factory=tuple)

    def request_overrides(self) -> dict[str, Any]:
        return {"task": self.task, "payload_kg": self.payload_kg}

    @property
    def expected_force_n(self) -> tuple[float, ...] | None:
        """The external force held on the EE from the execution's start (a ``wrench`` event at
        0 s: ``pull``), the one a first plan can be made for (``run_stack --force``); None if none."""
        return next((ev.values for ev in self.events if ev.kind == "wrench" and ev.t_s == 0.0), None)


SCENARIOS: dict[str, Scenario] = {
    "moving-target": Scenario(
        "moving-target", "1.0 s into the strong lift the target moves from (0, 0.86) to (0.10, 0.80) m",
        (Event(MOVING_TARGET_AT_S, "/planner/target", "target", MOVING_TARGET_TO_M),),
        final_target_m=MOVING_TARGET_TO_M),
    "push": Scenario(
        "push", "30 N along +x on the end effector for 0.2 s at 1.5 s",
        (Event(PUSH_AT_S, "/sim/external_push", "push", (*PUSH_FORCE_N, PUSH_DURATION_S)),),
        metrics=("push",)),
    "heavy-payload": Scenario(
        "heavy-payload", "7.5 kg on the simulated arm while 6 kg is planned",
        (Event(0.0, "/sim/payload", "payload", (HEAVY_PAYLOAD_KG,)),), metrics=("payload",)),
    "pull": Scenario(
        "pull", "a steady 20 N sideways (+x) pull on the end effector during the lift",
        (Event(0.0, "/sim/external_wrench", "wrench", PULL_FORCE_N),), metrics=("pull",)),
}
NAMES = tuple(SCENARIOS)


class Schedule:
    """The events of a scenario in time order; :meth:`due` hands out each one once."""

    def __init__(self, events: Sequence[Event]) -> None:
        self.pending = sorted(events, key=lambda e: e.t_s)
        self.fired: list[tuple[Event, float]] = []  # (event, the reference time it was sent at)

    def due(self, t_ref_s: float) -> list[Event]:
        """The events due at reference time ``t_ref_s`` and not yet handed out."""
        out = []
        while self.pending and self.pending[0].t_s <= t_ref_s:
            ev = self.pending.pop(0)
            self.fired.append((ev, t_ref_s))
            out.append(ev)
        return out

    @property
    def done(self) -> bool:
        return not self.pending


def cdr_string(raw: bytes) -> str:
    """The text of a serialised ``std_msgs/String`` (CDR as taken raw: 4-byte encapsulation
    header, uint32 length with the terminating NUL, the bytes).

    Raises:
        ValueError: not a little- or big-endian CDR string of that length.
    """
    if len(raw) < 8 or raw[0] != 0 or raw[1] not in (0, 1):
        raise ValueError("not a CDR encapsulation header")
    n = int.from_bytes(raw[4:8], "little" if raw[1] == 1 else "big")
    if n < 1 or 8 + n > len(raw):
        raise ValueError(f"CDR string length {n} beyond the {len(raw)} bytes")
    return raw[8:8 + n - 1].decode("utf-8")


def predicted_stamp_s(last_stamp_s: float, last_wall_s: float, wall_now_s: float, rate: float,
                      max_ahead_s: float = 0.05) -> float:
    """The driver's clock now, extrapolated from the last status (stamp at wall time) at ``rate``
    (the real-time factor), at most ``max_ahead_s`` ahead of the stamp (a stalled graph does not
    run ahead)."""
    return last_stamp_s + min(max(wall_now_s - last_wall_s, 0.0) * rate, max_ahead_s)


# --------------------------------------------------------------------------------------------
# Figures from arrays
# --------------------------------------------------------------------------------------------


@dataclass
class RunRecord:
    """What run_stack recorded of a scenario run, as plain data.

    Attributes:
        sent: the events as sent (``Event.to_dict()`` plus ``sent_at_s``, reference time).
        diag_history: (stamp s, applied fx N, fy N, simulated payload kg) of every driver diagnostics.
        statuses: the tracker statuses (msgs_json tracker_status) in order.
        segments: re-planned segments: ``splice_s`` (driver's clock), ``tag``, ``t_s`` (from the
            splice) and ``q`` (n, 3) of every 10th point.
        joints: /joint_states arrays (t_s, q, qd, effort) on the driver's clock.
        ref: the first plan (t_s from 0, q, ...).
        t0_s: the execution's start on the driver's clock.
    """

    sent: list[dict[str, Any]]
    diag_history: list[tuple[float, float, float, float]]
    statuses: list[dict[str, Any]]
    segments: list[dict[str, Any]]
    joints: dict[str, np.ndarray]
    ref: dict[str, np.ndarray]
    t0_s: float


def ee_position_m(q: np.ndarray, lengths_m: np.ndarray) -> np.ndarray:
    """p(q) of eq. (1), q (..., n) -> (..., 2) m (``graph.planar_ee_position_m``)."""
    from purpose_tools.graph import planar_ee_position_m

    return planar_ee_position_m(q, lengths_m)


def final_error_m(p_final: Sequence[float], target_m: Sequence[float]) -> float:
    return float(np.hypot(p_final[0] - target_m[0], p_final[1] - target_m[1]))


def deviation_from_plan(t_s: np.ndarray, p_meas: np.ndarray, plan_t_s: np.ndarray, plan_p: np.ndarray) -> np.ndarray:
    """|measured EE - planned EE at the same reference time| (m); after the plan's end its last
    point. ``t_s`` is reference time."""
    px = np.interp(t_s, plan_t_s, plan_p[:, 0])
    py = np.interp(t_s, plan_t_s, plan_p[:, 1])
    return np.hypot(p_meas[:, 0] - px, p_meas[:, 1] - py)


def reference_in_force(t_s: np.ndarray, plan_t_s: np.ndarray, plan_q: np.ndarray,
                       segments: Sequence[tuple[float, np.ndarray, np.ndarray]],
                       spliced_at_s: Sequence[float], tol_s: float = 2e-3) -> np.ndarray:
    """The reference q the tracker followed at each reference time ``t_s``: the first plan, then
    from each splice in ``spliced_at_s`` the segment (``(splice_s, t_s from it, q)``) spliced there;
    after a reference's end its last point."""
    def interp(t: np.ndarray, tt: np.ndarray, qq: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(t, tt, qq[:, j]) for j in range(qq.shape[1])], axis=1)

    q = interp(t_s, plan_t_s, plan_q)
    for at in sorted(spliced_at_s):
        seg = next((sg for sg in segments if abs(sg[0] - at) < tol_s), None)
        if seg is None:
            continue
        m = t_s >= at
        q[m] = interp(t_s[m] - seg[0], seg[1], seg[2])
    return q


def _time_back(ta: np.ndarray, da: np.ndarray, t_from: float, within_m: float) -> float | None:
    outside = np.nonzero(da > within_m)[0]
    if len(outside) == 0:
        return 0.0
    if outside[-1] + 1 < len(ta):
        return float(ta[outside[-1] + 1] - t_from)
    return None


def push_metrics(t_s: np.ndarray, dev_m: np.ndarray, push_at_s: float,
                 within_m: float = BACK_WITHIN_M) -> dict[str, Any]:
    """Largest deviation from the plan from the push on, when it was, and the time (after the push
    started) from which the deviation stays within ``within_m`` (None: it never does; 0: it never
    left), and within 1 mm."""
    after = t_s >= push_at_s
    if not np.any(after):
        return {"max_deviation_m": None, "max_deviation_at_s": None, "back_within_m": within_m,
                "time_back_within_s": None, "time_back_within_1mm_s": None}
    ta, da = t_s[after], dev_m[after]
    i = int(np.argmax(da))
    return {"max_deviation_m": float(da[i]), "max_deviation_at_s": float(ta[i]), "back_within_m": within_m,
            "time_back_within_s": _time_back(ta, da, push_at_s, within_m),
            "time_back_within_1mm_s": _time_back(ta, da, push_at_s, 1e-3)}


RANGE_TOL_RAD = 1e-3  # the upright pose sits on joints 2-3's range bound: encoder steps (1e-4) are not excursions


def limit_excursions(q: np.ndarray, qd: np.ndarray, q_min: np.ndarray, q_max: np.ndarray,
                     qd_max: np.ndarray, envelope_excess_nm: np.ndarray | None = None,
                     range_tol_rad: float = RANGE_TOL_RAD) -> dict[str, Any]:
    """Samples and largest excess per joint outside the joint range (rad; samples counted beyond
    ``range_tol_rad``), over the speed caps (rad/s) and, given, above the torque-speed envelope
    (Nm, ``envelope_excess`` > 0)."""
    over_q = np.maximum(np.maximum(q - q_max, q_min - q), 0.0)
    over_qd = np.maximum(np.abs(qd) - qd_max, 0.0)
    out: dict[str, Any] = {
        "range_samples": int(np.sum(np.any(over_q > range_tol_rad, axis=1))),
        "range_max_rad": over_q.max(axis=0).tolist() if len(q) else [0.0, 0.0, 0.0],
        "speed_samples": int(np.sum(np.any(over_qd > 0, axis=1))),
        "speed_max_rad_s": over_qd.max(axis=0).tolist() if len(qd) else [0.0, 0.0, 0.0],
    }
    if envelope_excess_nm is not None:
        ex = np.maximum(np.asarray(envelope_excess_nm, float), 0.0)
        out["envelope_samples"] = int(np.sum(np.any(ex > 0, axis=1)))
        out["envelope_max_nm"] = ex.max(axis=0).tolist() if len(ex) else [0.0, 0.0, 0.0]
    return out


def samples_at(t_s: np.ndarray, values: np.ndarray, at_s: Sequence[float]) -> list[dict[str, Any]]:
    """``values`` (n,) or (n, k) at the sample nearest each of ``at_s`` (within the data's span)."""
    out: list[dict[str, Any]] = []
    if len(t_s) == 0:
        return out
    for a in at_s:
        if a < t_s[0] - 1e-9 or a > t_s[-1] + 1e-9:
            continue
        i = int(np.argmin(np.abs(t_s - a)))
        v = values[i]
        out.append({"t_s": float(t_s[i]), "value": v.tolist() if isinstance(v, np.ndarray) else float(v)})
    return out


def force_direction(payload_kg: float, external_force_n: Sequence[float], gravity_mps2: float = 9.81) -> list[float]:
    """The strong cost's force direction: the unit vector of gravity on the payload plus the
    external force (the planner's ``_parameters``), and its angle from straight down, deg."""
    f = np.array([0.0, -payload_kg * gravity_mps2]) + np.asarray(external_force_n, float)
    n = float(np.hypot(*f))
    return (f / n).tolist() if n > 1e-9 else [0.0, -1.0]


def angle_from_down_deg(direction: Sequence[float]) -> float:
    """Angle of a direction from straight down (0, -1), deg, positive towards +x."""
    return math.degrees(math.atan2(direction[0], -direction[1]))


def segments_in_force(status_starts: Sequence[tuple[float, float]], splices: Sequence[float],
                      tol_s: float = 2e-3) -> list[float]:
    """The splice stamps of the segments that took over, from the tracker's statuses (stamp, start
    of the active trajectory) matched to the published splices: each start within ``tol_s`` of a
    splice, once, in order."""
    seen: list[float] = []
    for _, start in status_starts:
        for s in splices:
            if abs(s - start) < tol_s and (not seen or abs(seen[-1] - s) >= tol_s):
                if s not in seen:
                    seen.append(s)
                break
    return seen


def applied_at(ev: dict[str, Any], history: Sequence[tuple[float, float, float, float]],
               t0_s: float) -> float | None:
    """Reference time of the first driver diagnostics that shows a sent event applied."""
    for st, fx, fy, pl in history:
        if st - t0_s < ev["sent_at_s"] - 0.05:
            continue
        v = ev["values"]
        if ev["kind"] == "payload" and abs(pl - v[0]) < 1e-6:
            return st - t0_s
        if ev["kind"] in ("push", "wrench") and abs(fx - v[0]) < 1e-6 and abs(fy - v[1]) < 1e-6:
            return st - t0_s
    return None


def estimate_series(statuses: Sequence[dict[str, Any]], t0_s: float) -> dict[str, np.ndarray]:
    """The tracker's estimate over the run (its statuses, 50 Hz): reference time, force, payload."""
    rows = []
    for st in statuses:
        est = st.get("estimate")
        if isinstance(est, dict) and isinstance(est.get("stamp_s"), int | float):
            rows.append((float(est["stamp_s"]) - t0_s, *map(float, est["force_n"]), float(est["payload_kg"])))
    a = np.array(rows, dtype=float).reshape(-1, 4)
    return {"t_s": a[:, 0], "force_n": a[:, 1:3], "payload_kg": a[:, 3]}


def active_starts(statuses: Sequence[dict[str, Any]]) -> list[tuple[float, float]]:
    """(stamp, start of the active trajectory) of every executing tracker status, s."""
    out = []
    for st in statuses:
        stamp, traj = st.get("stamp_s"), st.get("trajectory")
        ref_t = traj.get("t_s") if isinstance(traj, dict) else None
        if (isinstance(stamp, int | float) and isinstance(ref_t, int | float) and not isinstance(ref_t, bool)
                and st.get("state") == "executing"):
            out.append((float(stamp), float(stamp) - float(ref_t)))
    return out


def figures(scenario: Scenario, rec: RunRecord, robot: Any) -> dict[str, Any]:
    """The scenario's figures (issue 14, item 4) from what a run recorded (see the module docstring)."""
    from purpose_robot.envelope import envelope_excess

    joints, ref, t0_s = rec.joints, rec.ref, rec.t0_s
    sent = [{**e, "applied_at_s": applied_at(e, rec.diag_history, t0_s)} for e in rec.sent]
    after = joints["t_s"] >= t0_s
    t = joints["t_s"][after] - t0_s
    q, qd, eff = joints["q"][after], joints["qd"][after], joints["effort"][after]
    p = ee_position_m(q, robot.lengths_m)
    p_plan = ee_position_m(ref["q"], robot.lengths_m)
    dev = deviation_from_plan(t, p, ref["t_s"], p_plan)
    excess = envelope_excess(robot, eff, qd, np.zeros(3))
    est = estimate_series(rec.statuses, t0_s)
    spliced = segments_in_force(active_starts(rec.statuses), [s["splice_s"] for s in rec.segments])
    out: dict[str, Any] = {
        "description": scenario.description,
        "events": sent,
        "peak_abs_torque_nm": np.abs(eff).max(axis=0).tolist() if len(eff) else None,
        "max_deviation_from_plan_m": float(dev.max()) if len(dev) else None,
        "limit_excursions": limit_excursions(q, qd, robot.q_min, robot.q_max, robot.qd_max, excess),
        "segments_spliced_at_s": [s - t0_s for s in spliced],
        "final_q_rad": q[-1].tolist() if len(q) else None,
        "planned_final_q_rad": ref["q"][-1].tolist(),
    }
    if "push" in scenario.metrics:
        at = scenario.events[0].t_s
        out["push"] = push_metrics(t, dev, at)   # from the first plan
        # ... and from the reference the tracker followed (re-planned segments from their splices)
        segs = [(sg["splice_s"] - t0_s, np.asarray(sg["t_s"]), np.asarray(sg["q"], dtype=float).reshape(-1, 3))
                for sg in rec.segments]
        q_ref = reference_in_force(t, ref["t_s"], ref["q"], segs, [x - t0_s for x in spliced])
        dev_ref = np.linalg.norm(p - ee_position_m(q_ref, robot.lengths_m), axis=1)
        out["push_from_reference_in_force"] = push_metrics(t, dev_ref, at)
    if "payload" in scenario.metrics and len(est["t_s"]):
        grid = [0.25, 0.5, 1.0, 1.5, 2.0, 3.0, float(est["t_s"][-1])]
        out["payload_estimate_kg"] = {"samples": samples_at(est["t_s"], est["payload_kg"], grid),
                                      "final": float(est["payload_kg"][-1]),
                                      "applied": HEAVY_PAYLOAD_KG, "planned": scenario.payload_kg}
    if "pull" in scenario.metrics and len(est["t_s"]):
        in_lift = (est["t_s"] >= 0.2) & (est["t_s"] <= float(ref["t_s"][-1]))
        f_mean = est["force_n"][in_lift].mean(axis=0) if np.any(in_lift) else est["force_n"][-1]
        pl = float(est["payload_kg"][-1])
        d_meas = force_direction(pl, f_mean)
        d_grav = force_direction(scenario.payload_kg, (0.0, 0.0))
        out["pull"] = {
            "applied_force_n": list(PULL_FORCE_N),
            "estimated_force_mean_n": f_mean.tolist(),
            "force_direction_measured": d_meas,
            "force_direction_deg_from_down": angle_from_down_deg(d_meas),
            "force_direction_gravity_only": d_grav,
            # (a time outside the recorded states, e.g. their start lost by a starved monitor: none)
            "poses_rad": {f"{a:.1f}": smp["value"]
                          for a in (0.5, 1.0, 1.5, 2.0, 2.5, 3.0) for smp in samples_at(t, q, [a])},
        }
    return out


def data_arrays(scenario: Scenario, rec: RunRecord) -> dict[str, Any]:
    """The run's arrays for the figures (``--scenario-data``; reference time: s since the
    execution's start; segment i as ``seg<i>_t_s``, ``seg<i>_q``)."""
    joints, ref, t0_s = rec.joints, rec.ref, rec.t0_s
    hist = np.array(list(rec.diag_history), dtype=float).reshape(-1, 4)
    est = estimate_series(rec.statuses, t0_s)
    after = joints["t_s"] >= t0_s - 0.2
    seg_arrays: dict[str, Any] = {}
    for i, seg in enumerate(rec.segments):
        seg_arrays[f"seg{i}_t_s"] = np.asarray(seg["t_s"]) + seg["splice_s"] - t0_s
        seg_arrays[f"seg{i}_q"] = np.asarray(seg["q"], dtype=float).reshape(-1, 3)
    spliced = segments_in_force(active_starts(rec.statuses), [s["splice_s"] for s in rec.segments])
    arrays: dict[str, Any] = dict(
        scenario=scenario.name, t_s=joints["t_s"][after] - t0_s, q=joints["q"][after],
        qd=joints["qd"][after], effort=joints["effort"][after], plan_t_s=ref["t_s"], plan_q=ref["q"],
        applied_t_s=hist[:, 0] - t0_s, applied_force_n=hist[:, 1:3], applied_payload_kg=hist[:, 3],
        est_t_s=est["t_s"], est_force_n=est["force_n"], est_payload_kg=est["payload_kg"],
        n_segments=len(rec.segments), spliced_at_s=np.array([s - t0_s for s in spliced]),
        segment_splices_s=np.array([s["splice_s"] - t0_s for s in rec.segments]),
        final_target_m=np.array(scenario.final_target_m), events=json.dumps(rec.sent))
    return {**arrays, **seg_arrays}
