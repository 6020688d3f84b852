"""Closed loop in-process (no ROS): the real strong plan on the simulated SEA arm, payload +10 %.

The tracker's model carries the plan's payload (6 kg); the simulator carries 6.6 kg and has the
series-elastic actuators (PD + DOB torque loops, back-EMF torque limits, friction, encoder
quantisation) that neither the planner nor the tracker model. The same run is repeated with
feedforward only and with PD only (see :mod:`purpose_control.evaluation`).

Measured on this machine (2026-12-18, the bounds below are these times a stated margin), RMS
joint error j1/j2/j3 and EE error:

    TV-LQR   0.04 / 0.08 / 0.14 deg, RMS EE 0.9 mm, max EE 1.4 mm, final EE 0.003 mm, 0 clipped ticks
    FF only  103.7 / 59.8 / 71.8 deg, RMS EE 1113 mm, final EE 1710 mm (the arm falls away)
    PD only  0.90 / 1.58 / 2.59 deg, RMS EE 12.8 mm, max EE 28.5 mm, final EE 1.1 mm, 375 clipped
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from purpose_control import evaluation
from purpose_control.reference import Reference, validate_reference
from purpose_control.tracker import TrackerOptions
from purpose_robot.description import REFERENCE_ROBOT

PAYLOAD_ERROR = 1.10


@pytest.fixture(scope="module")
def strong_plan() -> Any:
    from purpose_planner.planner import Planner, PlanRequest

    plan = Planner().plan(PlanRequest(task="strong"))
    assert plan.t.shape[0] > 2, plan.message
    return plan


@pytest.fixture(scope="module")
def runs(strong_plan: Any) -> dict[str, evaluation.RunResult]:
    from sea_driver_sim.sim import SeaArmSim, SimConfig

    ref = Reference.from_plan(strong_plan)
    options = TrackerOptions(payload_kg=strong_plan.payload_kg)
    out = {}
    for name, prepared in evaluation.variants(ref, options).items():
        config = SimConfig(payload_kg=PAYLOAD_ERROR * strong_plan.payload_kg, q0_rad=(0.0, 0.0, 0.0))
        with SeaArmSim(config) as sim:
            out[name] = evaluation.run(sim, prepared, options, hold_s=0.5, name=name)
    print("\n" + evaluation.RunResult.HEADER)
    for r in out.values():
        print(r.row())
    return out


def test_the_strong_plan_passes_validation(strong_plan: Any) -> None:
    assert strong_plan.payload_kg == 6.0
    validate_reference(Reference.from_plan(strong_plan), q_now_rad=np.zeros(3))


def test_tvlqr_tracks_the_strong_plan_with_payload_and_actuator_mismatch(runs: dict[str, Any]) -> None:
    # Bounds: the value measured on this machine (in the comment) times a margin of 3-10x.
    r = runs["tvlqr"]
    assert r.final_ee_err_m < 3e-5  # measured 3.1e-6 m (the link encoders' half count is ~5e-6 m), 10x
    assert np.degrees(np.abs(r.final_q_err_rad)).max() < 0.01  # measured 0.0014 deg, 7x
    assert np.degrees(r.rms_q_err_rad).max() < 0.5  # measured 0.14 deg (joint 3), 3.5x
    assert np.degrees(r.max_q_err_rad).max() < 1.0  # measured 0.29 deg (joint 3), 3.5x
    assert r.rms_ee_err_m < 0.003  # measured 0.87 mm, 3.4x
    assert r.max_ee_err_m < 0.005  # measured 1.45 mm, 3.4x
    # a feasible plan: the law stays inside the limits by itself, no tick is clipped (the peak
    # command is 46 % of the continuous torque, joint 3)
    assert r.saturated_ticks == 0, r.saturated_ticks
    assert np.all(np.abs(r.tau_nm) < REFERENCE_ROBOT.u_max)


def test_pd_only_is_clipped_on_the_same_plan(runs: dict[str, Any]) -> None:
    # the clipping is real: the weaker controller's error makes it ask for more than the limits
    pd = runs["pd"]
    assert pd.saturated_ticks > 30, pd.saturated_ticks  # measured 375
    assert np.isclose(np.abs(pd.tau_nm), REFERENCE_ROBOT.u_max).any()


def test_tvlqr_beats_feedforward_only_and_pd_only(runs: dict[str, Any]) -> None:
    tv, ff, pd = runs["tvlqr"], runs["ff"], runs["pd"]
    for other in (ff, pd):
        assert tv.rms_ee_err_m < other.rms_ee_err_m
        assert tv.max_ee_err_m < other.max_ee_err_m
        assert tv.rms_q_err_rad.mean() < other.rms_q_err_rad.mean()
    assert ff.final_ee_err_m > 0.5  # without feedback the 10 % heavier arm falls away (measured 1.71 m)
    assert tv.rms_ee_err_m < 0.2 * pd.rms_ee_err_m  # measured 0.87 mm vs 12.8 mm (0.07), 3x
    assert tv.max_ee_err_m < 0.15 * pd.max_ee_err_m  # measured 1.45 mm vs 28.5 mm (0.05), 3x
