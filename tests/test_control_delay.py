"""The loop's designed command delay: the tracker predicts the state across it.

The graph applies the command answering the state of tick k from tick k + 1 on
(``COMMAND_DELAY_TICKS``). On the rigid model with its exact payload, the eq. (9) law answering
for tick k as if there were no delay loses accuracy (1 tick) or rings (2 ticks); predicting the
state at k + d with the gain schedule's discrete model and the commands in flight restores the
zero-delay accuracy.
"""

from __future__ import annotations

import numpy as np
import pytest

from purpose_control.evaluation import RigidArmPlant, RunResult, quintic_reference, run
from purpose_control.tracker import Tracker, TrackerOptions, prepare
from purpose_robot.description import COMMAND_DELAY_TICKS

PAYLOAD_KG = 6.0


@pytest.fixture(scope="module")
def reference():  # type: ignore[no-untyped-def]
    return quintic_reference(np.array([1.2, 0.9, 0.6]), 1.5, PAYLOAD_KG)


def _run(reference, delay: int, compensate: bool) -> RunResult:  # type: ignore[no-untyped-def]
    opts = TrackerOptions(payload_kg=PAYLOAD_KG, command_delay_ticks=delay, delay_compensation=compensate)
    return run(RigidArmPlant(PAYLOAD_KG, reference.q[0]), prepare(reference, opts), opts, hold_s=0.3)


def test_the_designed_delay_is_one_tick() -> None:
    assert COMMAND_DELAY_TICKS == 1
    assert TrackerOptions().command_delay_ticks == COMMAND_DELAY_TICKS
    assert TrackerOptions().delay_compensation


def test_prediction_restores_zero_delay_accuracy(reference) -> None:  # type: ignore[no-untyped-def]
    ideal = _run(reference, 0, False)
    late = _run(reference, 1, False)
    predicted = _run(reference, 1, True)
    # measured: 0.067 mm RMS without delay, 0.20 mm with one tick unanswered, 0.0675 predicted
    assert late.rms_ee_err_m > 2.0 * ideal.rms_ee_err_m
    assert predicted.rms_ee_err_m < 1.1 * ideal.rms_ee_err_m
    assert predicted.max_ee_err_m < 1.1 * ideal.max_ee_err_m


def test_two_ticks_ring_without_prediction(reference) -> None:  # type: ignore[no-untyped-def]
    late = _run(reference, 2, False)
    predicted = _run(reference, 2, True)
    # measured: joint 3 RMS 1.8 deg without prediction (ringing), 2 mdeg with it
    assert late.rms_q_err_rad[2] > 50.0 * predicted.rms_q_err_rad[2]
    assert predicted.rms_ee_err_m < 1e-4


def test_prediction_uses_the_commands_in_flight(reference) -> None:  # type: ignore[no-untyped-def]
    """On the reference with the reference's torque in flight the prediction is the reference
    itself, so the answer is the next tick's feedforward; a different command in flight moves
    it by K_{k+1} B_k (u_sent - u_ff,k)."""
    opts = TrackerOptions(payload_kg=PAYLOAD_KG, command_delay_ticks=1, stale_state_timeout_s=1e9)
    prepared = prepare(reference, opts)
    r, g = prepared.reference, prepared.gains
    tr = Tracker(opts)
    tr.tick(0.0, r.q[0], r.qd[0])
    tr.activate(prepared, 0.0)
    k = 300
    tr._in_flight = [r.u_ff[k].copy()]  # the command acting over step k
    cmd = tr.tick(k * 1e-3, r.q[k], r.qd[k])
    assert cmd.tau_nm is not None
    np.testing.assert_allclose(cmd.tau_nm, r.u_ff[k + 1], atol=1e-9)
    du = np.array([1.0, -2.0, 0.5])
    tr._in_flight = [r.u_ff[k + 1] + du]
    cmd = tr.tick((k + 1) * 1e-3, r.q[k + 1], r.qd[k + 1])
    assert cmd.tau_nm is not None
    expected = r.u_ff[k + 2] + g.feedback[k + 2] @ (g.b_d[k + 1] @ du)
    np.testing.assert_allclose(cmd.tau_nm, expected, atol=1e-9)
