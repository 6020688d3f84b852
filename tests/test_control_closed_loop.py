"""Closed loop in-process (no ROS): the real strong plan on the simulated SEA arm, payload +10 %.

The tracker's model carries the plan's payload (6 kg); the simulator carries 6.6 kg and has the
series-elastic actuators (PD + DOB torque loops, back-EMF torque limits, friction, encoder
quantisation) that neither the planner nor the tracker model. The same run is repeated with
feedforward only and with PD only (see :mod:`purpose_control.evaluation`).

Measured on this machine (docs/purpose_control.md), RMS joint error j1/j2/j3 and EE error:

    TV-LQR   0.05 / 0.11 / 0.39 deg, RMS EE 1.5 mm, max EE 6.8 mm, final EE 0.03 mm
    FF only  105.8 / 61.8 / 66.5 deg, RMS EE 1135 mm, final EE 1698 mm (the arm falls away)
    PD only  1.02 / 1.94 / 3.01 deg, RMS EE 15.5 mm, max EE 34.6 mm, final EE 0.02 mm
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
    r = runs["tvlqr"]
    assert r.final_ee_err_m < 0.01  # the 1 cm (measured 0.03 mm)
    assert np.degrees(r.final_q_err_rad).max() < 0.2
    assert np.degrees(r.rms_q_err_rad).max() < 1.0  # measured 0.39 deg (joint 3)
    assert np.degrees(r.max_q_err_rad).max() < 4.0  # measured 1.9 deg
    assert r.rms_ee_err_m < 0.005  # measured 1.5 mm
    assert np.all(np.abs(r.tau_nm) <= REFERENCE_ROBOT.u_max)


def test_tvlqr_beats_feedforward_only_and_pd_only(runs: dict[str, Any]) -> None:
    tv, ff, pd = runs["tvlqr"], runs["ff"], runs["pd"]
    for other in (ff, pd):
        assert tv.rms_ee_err_m < other.rms_ee_err_m
        assert tv.max_ee_err_m < other.max_ee_err_m
        assert tv.rms_q_err_rad.mean() < other.rms_q_err_rad.mean()
    assert ff.final_ee_err_m > 0.1  # without feedback the 10 % heavier arm falls away
    assert tv.rms_ee_err_m < 0.5 * pd.rms_ee_err_m  # measured 1.5 mm vs 15.5 mm
    assert tv.max_ee_err_m < 0.5 * pd.max_ee_err_m
