"""The driver's safe state (sea_driver_sim.watchdog): hold (gravity compensation of the one model
plus a modest position hold and damping) against damped zero torque, on the SEA simulator.

ROS-free and deterministic (SeaArmSim), except the last test, which starts the driver process to
check the parameter validation. The figures quoted in docs/sea_driver_sim.md "Safe state" come
from the same set-up (``drift_after_silence``).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from purpose_robot.model import arm_model
from sea_driver_sim.errors import InvalidConfig
from sea_driver_sim.sim import SeaArmSim, SimConfig
from sea_driver_sim.watchdog import (
    HOLD,
    HOLD_DAMPING_NMS_RAD,
    HOLD_STIFFNESS_NM_RAD,
    TRACKING,
    ZERO_TORQUE,
    GravityTorque,
    Watchdog,
    check_safe_mode,
)

REPO = Path(__file__).resolve().parent.parent
PERIOD_S = 1e-3
TIMEOUT_S = 0.05
DRIFT_LIMIT_M = 0.01

# Poses (rad) and payloads (kg). The mid-lift poses are the strong plan's (Planner().plan(
# PlanRequest(task="strong")): 2.961 s) at t = 1.481 s (half-way, payload close in) and at
# t = 1.777 s (60 %, payload out to the side). Fully extended and horizontal the arm cannot hold
# 6 kg at all: g_1 = 72 Nm > the 65 Nm continuous torque of joint 1; it holds 4 kg (55 Nm).
HANGING = (0.0, 0.0, 0.0)
UPRIGHT = (math.pi, 0.0, 0.0)
MID_LIFT = (0.099, 2.0538, 2.3847)
LIFT_60 = (0.9237, 2.21, 1.0972)
HORIZONTAL_WRIST_UP = (math.pi / 2, 0.0, math.pi / 2)  # links 1-2 horizontal, payload 0.65 m out
HORIZONTAL_EXTENDED = (math.pi / 2, 0.0, 0.0)


def ee_m(q: np.ndarray) -> np.ndarray:
    return np.asarray(arm_model().fk(q)).ravel()


def drift_after_silence(q0: tuple[float, float, float], payload_kg: float, safe_mode: str,
                        settle_s: float = 2.0, silent_s: float = 5.0) -> dict[str, Any]:
    """Hold ``q0`` with a tracker-like command (g(q0) + PD) for ``settle_s``, then send nothing
    for ``silent_s``: the largest EE distance from where it was when the commands stopped, the
    joint speed then, and the largest per-tick change of the applied torque while silent."""
    sim = SeaArmSim(SimConfig(payload_kg=payload_kg, q0_rad=q0))
    try:
        g = GravityTorque(payload_kg)
        wd = Watchdog(TIMEOUT_S, 5.0, safe_mode=safe_mode, hold_torque=g)
        qa, kp, kd = np.array(q0), np.array(HOLD_STIFFNESS_NM_RAD), np.array(HOLD_DAMPING_NMS_RAD)
        g0 = np.array(g(q0))
        for _ in range(round(settle_s / PERIOD_S)):
            q, qd, _ = sim.sensor_values()
            wd.feed(sim.t_s, (g0 + kp * (qa - q) - kd * np.array(qd)).tolist())
            sim.step(wd.command(sim.t_s, qd, q))
        q, qd, _ = sim.sensor_values()
        ee0, speed0 = ee_m(np.array(q)), float(np.abs(qd).max())
        drift, step, prev = 0.0, 0.0, None
        modes = set()
        for _ in range(round(silent_s / PERIOD_S)):
            q, qd, _ = sim.sensor_values()
            tau = wd.command(sim.t_s, qd, q)
            modes.add(wd.mode)
            if prev is not None:
                step = max(step, max(abs(a - b) for a, b in zip(tau, prev, strict=True)))
            prev = tau
            sim.step(tau)
            drift = max(drift, float(np.linalg.norm(ee_m(np.array(sim.sensor_values()[0])) - ee0)))
        return {"drift_m": drift, "speed0_rad_s": speed0, "max_step_nm": step, "trips": wd.trips,
                "final_mode": wd.mode, "modes": modes}
    finally:
        sim.close()


@pytest.mark.parametrize("name, q0, payload_kg", [
    ("hanging", HANGING, 6.0),
    ("upright", UPRIGHT, 6.0),
    ("mid_lift", MID_LIFT, 6.0),
    ("lift_60", LIFT_60, 6.0),
    ("horizontal_wrist_up", HORIZONTAL_WRIST_UP, 6.0),
    ("horizontal_extended_4kg", HORIZONTAL_EXTENDED, 4.0),
])
def test_hold_drifts_less_than_1_cm_in_5_s(name, q0, payload_kg):
    r = drift_after_silence(q0, payload_kg, HOLD)
    assert r["speed0_rad_s"] < 0.01, r  # the premise: at rest when the commands stop
    assert r["trips"] == 1 and r["final_mode"] == HOLD and r["modes"] <= {TRACKING, HOLD}, r
    assert r["drift_m"] <= DRIFT_LIMIT_M, r
    assert r["max_step_nm"] < 1.0, r  # at rest the hold torque is the last command: no step


@pytest.mark.parametrize("q0", [MID_LIFT, LIFT_60, HORIZONTAL_WRIST_UP])
def test_zero_torque_mode_still_drops_the_payload(q0):
    r = drift_after_silence(q0, 6.0, ZERO_TORQUE, silent_s=1.0)
    assert r["final_mode"] == ZERO_TORQUE
    assert r["drift_m"] > 0.1, r


def _tracker_run(cut_s: float, safe_mode: str, run_s: float, stale_link: bool = False) -> dict[str, Any]:
    """The tracker executes a 1.5 s quintic from hanging to LIFT_60 (6 kg); at ``cut_s`` its commands
    stop reaching the driver (a dead or hung tracker). With ``stale_link`` the states stop reaching
    the tracker too and come back 0.5 s later (a cut link): the tracker faults on the stale state
    and, in fault, sends nothing, so the driver keeps holding."""
    from purpose_control.evaluation import quintic_reference
    from purpose_control.tracker import Mode, Tracker, TrackerOptions, prepare

    opts = TrackerOptions()
    prepared = prepare(quintic_reference(np.array(LIFT_60), 1.5, 6.0), opts)
    tracker = Tracker(opts)
    sim = SeaArmSim(SimConfig(payload_kg=6.0))
    try:
        wd = Watchdog(TIMEOUT_S, 5.0, safe_mode=safe_mode, hold_torque=GravityTorque(6.0))
        q, qd, _ = sim.sensor_values()
        tracker.tick(sim.t_s, np.array(q), np.array(qd))
        tracker.activate(prepared, sim.t_s)
        taus, modes, ees, tracker_modes = [], [], [], []
        link_back_s = cut_s + 0.5
        for _ in range(round(run_s / PERIOD_S)):
            t = sim.t_s
            q, qd, _ = sim.sensor_values()
            connected = t < cut_s or (stale_link and t >= link_back_s)
            if connected:  # states reach the tracker, its commands reach the driver
                cmd = tracker.tick(t, np.array(q), np.array(qd))
                if cmd.tau_nm is not None:
                    wd.feed(t, cmd.tau_nm.tolist())
            elif stale_link:  # alive, but no state arrives: its staleness timer (sim time as wall)
                tracker.check_stale(t)
            tracker_modes.append(tracker.mode)
            tau = wd.command(t, qd, q)
            taus.append(tau)
            modes.append(wd.mode)
            ees.append(ee_m(np.array(q)))
            sim.step(tau)
        return {"tau": np.array(taus), "modes": modes, "ee": np.array(ees), "tracker_modes": tracker_modes,
                "fault": Mode.FAULT, "trips": wd.trips}
    finally:
        sim.close()


def _first(modes: list[str], mode: str, start: int) -> int:
    return next(i for i in range(start, len(modes)) if modes[i] == mode)


def test_transition_from_a_moving_arm_is_blended_not_stepped():
    cut = round(0.75 / PERIOD_S)  # mid-motion: ~1.3 rad/s on joint 3, last command up to 41 Nm
    hold = _tracker_run(0.75, HOLD, 4.5)
    zero = _tracker_run(0.75, ZERO_TORQUE, 1.0)
    tau, modes = hold["tau"], hold["modes"]
    trip = _first(modes, HOLD, cut)
    assert trip == cut + round(TIMEOUT_S / PERIOD_S)  # the stale last command runs to the timeout
    steps = np.abs(np.diff(tau, axis=0)).max(axis=1)
    tracking_step = steps[:cut - 1].max()
    assert np.abs(tau[trip - 1]).max() > 20.0, tau[trip - 1]  # what the last command was
    blend = round(0.02 / PERIOD_S)  # hold_blend_s
    gap = np.abs(tau[trip - 1] - tau[trip + blend]).max()  # last command -> hold law
    assert gap > 20.0, (tau[trip - 1], tau[trip + blend])
    # Blended: no per-tick step above the gap spread over the blend plus 2 Nm (the hold law itself
    # changes by up to 1.5 Nm a tick while it brakes the arm; measured 4.2 Nm against 2.8 + 2)...
    bound = gap / blend + 2.0
    assert steps[trip - 1:].max() <= bound, (steps[trip - 1:].max(), bound)
    assert tracking_step < 0.5
    # ... where zero torque drops the whole command in one tick.
    zsteps = np.abs(np.diff(zero["tau"], axis=0)).max(axis=1)
    ztrip = _first(zero["modes"], ZERO_TORQUE, cut)
    assert zsteps[ztrip - 1] > 15.0
    # and the arm comes to rest: 3.75 s after the cut the last second moves the EE less than 1 mm
    ee = hold["ee"]
    assert np.ptp(ee[-1000:], axis=0).max() < 1e-3, np.ptp(ee[-1000:], axis=0)


def test_dead_tracker_while_it_holds_its_final_pose_drifts_less_than_1_cm():
    r = _tracker_run(2.5, HOLD, 7.5)  # the trajectory ended at 1.5 s: the tracker holds, then dies
    cut = round(2.5 / PERIOD_S)
    tau, ee = r["tau"], r["ee"]
    assert r["trips"] == 1 and r["modes"][-1] == HOLD
    assert np.abs(np.diff(tau[cut - 1:], axis=0)).max() < 0.5  # hold torque = the tracker's hold
    assert np.linalg.norm(ee[cut:] - ee[cut], axis=1).max() <= DRIFT_LIMIT_M


def test_cut_link_tracker_faults_on_stale_state_and_the_driver_keeps_holding():
    r = _tracker_run(2.0, HOLD, 7.0, stale_link=True)
    cut, back = round(2.0 / PERIOD_S), round(2.5 / PERIOD_S)
    tm, modes, ee = r["tracker_modes"], r["modes"], r["ee"]
    assert tm[cut - 1] == "holding"
    stale = round(0.2 / PERIOD_S)  # stale_state_timeout_s
    assert tm[cut + stale - 3] == "holding" and tm[cut + stale + 2] == r["fault"]
    assert all(m == r["fault"] for m in tm[cut + stale + 2:])  # left only by a new trajectory
    assert modes[cut + round(TIMEOUT_S / PERIOD_S) + 1] == HOLD
    assert all(m == HOLD for m in modes[back:])  # states are back, commands are not: still holding
    assert np.linalg.norm(ee[cut:] - ee[cut], axis=1).max() <= DRIFT_LIMIT_M


# ------------------------------------------------------------------------------- unit level
def test_gravity_torque_is_the_model_and_follows_the_payload():
    payload = [6.0]
    g = GravityTorque(lambda: payload[0])
    model = arm_model().gravity
    q = [0.3, 1.1, -0.4]
    assert np.allclose(g(q), np.asarray(model(q, 6.0)).ravel(), atol=1e-12)
    payload[0] = 2.0
    assert np.allclose(g(q), np.asarray(model(q, 2.0)).ravel(), atol=1e-12)
    assert np.allclose(GravityTorque(0.0)(HANGING), 0.0)


def test_hold_law_blend_and_recapture():
    g = [10.0, 5.0, 1.0]
    wd = Watchdog(0.05, 5.0, safe_mode=HOLD, hold_torque=lambda q: g, hold_stiffness_nm_rad=[100.0, 50.0, 10.0],
                  hold_damping_nms_rad=2.0, blend_s=0.02)
    assert wd.mode == HOLD  # safe mode before the first command
    assert wd.command(0.0, [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]) == g  # holds where it is, no blend
    assert wd.hold_q_rad == [1.0, 1.0, 1.0]
    wd.feed(0.1, [30.0, 5.0, 1.0])
    assert wd.command(0.15, [0.0, 0.0, 0.0], [2.0, 2.0, 2.0]) == [30.0, 5.0, 1.0] and wd.mode == TRACKING
    assert wd.hold_q_rad is None
    first = wd.command(0.151, [1.0, 0.0, 0.0], [2.0, 2.0, 2.0])  # trip: starts from the last command
    assert wd.mode == HOLD and wd.trips == 1 and wd.hold_q_rad == [2.0, 2.0, 2.0]
    assert first == [30.0, 5.0, 1.0]
    mid = wd.command(0.161, [1.0, 0.0, 0.0], [2.0, 2.0, 2.0])  # half-way: (30 + 8) / 2
    assert mid == pytest.approx([19.0, 5.0, 1.0])
    after = wd.command(0.172, [0.0, 0.0, 0.0], [2.1, 2.0, 1.9])
    assert after == pytest.approx([10.0 - 10.0, 5.0, 1.0 + 1.0])  # g + K_p (q_hold - q)
    wd.reset()
    assert wd.mode == HOLD and wd.hold_q_rad is None
    wd.command(1.0, [0.0, 0.0, 0.0], [0.5, 0.5, 0.5])
    assert wd.hold_q_rad == [0.5, 0.5, 0.5]
    with pytest.raises(ValueError, match="q_rad"):
        Watchdog(0.05, 5.0, safe_mode=HOLD, hold_torque=lambda q: g).command(0.0, [0.0, 0.0, 0.0])


def test_zero_torque_mode_is_unchanged():
    wd = Watchdog(0.05, 2.0, safe_mode=ZERO_TORQUE)
    assert wd.command(0.0, [1.0, 0.0, 0.0], [5.0, 5.0, 5.0]) == [-2.0, -0.0, -0.0] and wd.mode == ZERO_TORQUE
    wd.feed(1.0, [1.0, 2.0, 3.0])
    assert wd.command(1.05, [0.0, 0.0, 0.0]) == [1.0, 2.0, 3.0]
    assert wd.command(1.0501, [1.0, 0.0, 0.0]) == [-2.0, -0.0, -0.0] and wd.trips == 1


@pytest.mark.parametrize("kwargs, message", [
    ({"safe_mode": "brake"}, "safe_mode must be one of 'hold', 'zero_torque'"),
    ({"safe_mode": HOLD}, "needs a gravity-torque function"),
    ({"safe_mode": ZERO_TORQUE, "hold_stiffness_nm_rad": -1.0}, "hold_stiffness_nm_rad"),
    ({"safe_mode": ZERO_TORQUE, "hold_damping_nms_rad": [1.0, 2.0]}, "hold_damping_nms_rad"),
    ({"safe_mode": ZERO_TORQUE, "hold_damping_nms_rad": [1.0, math.nan, 2.0]}, "hold_damping_nms_rad"),
    ({"safe_mode": ZERO_TORQUE, "blend_s": -0.1}, "hold_blend_s"),
])
def test_bad_safe_state_configuration_is_refused(kwargs, message):
    with pytest.raises(InvalidConfig, match=message):
        Watchdog(0.05, 5.0, **kwargs)
    assert check_safe_mode("hold") == HOLD


def test_driver_refuses_an_unknown_safe_mode_with_a_clear_error():
    from purpose_ros import localhost

    env = localhost.child_env(102)  # this file's own domain (73 is test_no_orphans')
    env.pop("PURPOSE_PARENT_PID", None)
    proc = subprocess.run([sys.executable, "-m", "sea_driver_sim", "--ros-args", "-p", "safe_mode:=brake"],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "safe_mode must be one of 'hold', 'zero_torque', got 'brake'" in proc.stderr
    assert "Traceback" not in proc.stderr


if os.environ.get("PURPOSE_SAFE_HOLD_TABLE"):  # the docs' table: PURPOSE_SAFE_HOLD_TABLE=1 python -m pytest -s
    def test_print_drift_table():
        rows = [("hanging", HANGING, 6.0), ("upright", UPRIGHT, 6.0), ("mid_lift", MID_LIFT, 6.0),
                ("lift_60", LIFT_60, 6.0), ("horizontal_wrist_up", HORIZONTAL_WRIST_UP, 6.0),
                ("horizontal_extended", HORIZONTAL_EXTENDED, 4.0), ("horizontal_extended", HORIZONTAL_EXTENDED, 6.0)]
        for name, q0, m in rows:
            for mode in (HOLD, ZERO_TORQUE):
                r = drift_after_silence(q0, m, mode)
                print(f"| {name} | {m:.0f} | {mode} | {1e3 * r['drift_m']:.3f} | {r['max_step_nm']:.3f} |")
