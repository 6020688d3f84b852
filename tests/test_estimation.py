"""The external-force and payload estimator (purpose_control.estimation) against the simulator's
applied force and payload (sea_driver_sim.sim world inputs), ROS-free.

The arm is the SEA simulator with 5 physics sub-steps (as in the graph), driven either by the
driver's hold law (gravity compensation of the model + PD, the arm at rest in a pose) or by the
tracker following a 2 s quintic move out of the hanging pose (with the designed 1-tick command
delay). The estimator sees what /joint_states carries: encoder q, qd and the measured spring
torques. The figures asserted here are the ones docs/purpose_control.md quotes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pytest

from purpose_control.estimation import EstimatorOptions, ExternalForceEstimator, measure_cost
from purpose_control.evaluation import quintic_reference
from purpose_control.tracker import Tracker, TrackerOptions, prepare
from purpose_robot.model import arm_model
from sea_driver_sim.errors import InvalidSimInput
from sea_driver_sim.sim import SeaArmSim, SimConfig
from sea_driver_sim.watchdog import HOLD_DAMPING_NMS_RAD, HOLD_STIFFNESS_NM_RAD, GravityTorque

SUBSTEPS = 5
# A bent pose: EE at (-0.08, 0.63) m, J's singular values 0.79 / 0.26 m (well observable), and the
# joints hold 7.5 kg there within their continuous torque.
BENT = (2.4, 1.2, 0.6)
# Another, reaching out sideways (joint 1 near its continuous torque with 6 kg).
REACH = (1.0, 0.8, 0.4)
KP = np.array(HOLD_STIFFNESS_NM_RAD)
KD = np.array(HOLD_DAMPING_NMS_RAD)
K_O = EstimatorOptions().observer_gain_per_s


@dataclass
class Run:
    t_s: np.ndarray          # (n,) state times
    applied_n: np.ndarray    # (n, 2) force applied in the step that led to each state
    force_n: np.ndarray      # (n, 2) estimate at each state
    payload_kg: np.ndarray   # (n,)
    observability: np.ndarray

    def window(self, t0: float, t1: float) -> slice:
        return slice(int(np.searchsorted(self.t_s, t0 - 1e-9)), int(np.searchsorted(self.t_s, t1 - 1e-9)))

    def error(self, t0: float, t1: float) -> np.ndarray:
        w = self.window(t0, t1)
        return self.force_n[w] - self.applied_n[w]

    def rise_ms(self, t_step: float, axis: int, target: float, start: float = 0.0) -> float:
        """Time from a step at ``t_step`` from ``start`` to ``target`` (N, along ``axis``) until the
        estimate covered 63 % of it (ms)."""
        w = self.window(t_step, t_step + 1.0)
        frac = (self.force_n[w, axis] - start) / (target - start)
        i = int(np.argmax(frac >= 1.0 - math.exp(-1.0)))
        return 1e3 * (self.t_s[w][i] - t_step)


def hold_run(q_hold: tuple[float, float, float], seconds: float, sim_payload_kg: float = 6.0,
             model_payload_kg: float = 6.0, events: dict[float, Callable[[SeaArmSim], None]] | None = None,
             options: EstimatorOptions | None = None, every: int = 1) -> Run:
    """The arm held at ``q_hold`` by the driver's hold law; ``events`` at their times (s); the
    estimator fed every ``every``-th state (the separate tracker process skips some)."""
    opts = options if options is not None else EstimatorOptions(payload_kg=model_payload_kg)
    est = ExternalForceEstimator(opts)
    g = GravityTorque(model_payload_kg)
    todo = sorted((events or {}).items())
    n = int(round(seconds * 1000))
    out = Run(np.zeros(n), np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n), np.zeros(n))
    with SeaArmSim(SimConfig(payload_kg=sim_payload_kg, q0_rad=q_hold, substeps=SUBSTEPS)) as sim:
        applied = np.zeros(2)
        qh = np.array(q_hold)
        for k in range(n):
            q, qd, tau = sim.sensor_values()
            if k % every == 0:
                est.update(sim.t_s, q, qd, tau)
            out.t_s[k], out.applied_n[k] = sim.t_s, applied
            out.force_n[k], out.payload_kg[k], out.observability[k] = est.force_n, est.payload_kg, est.observability
            while todo and todo[0][0] <= sim.t_s + 1e-9:
                todo.pop(0)[1](sim)
            applied = np.array(sim.external_force_n())
            sim.step((np.array(g(q)) + KP * (qh - np.array(q)) - KD * np.array(qd)).tolist())
    return out


def held(force: tuple[float, float]) -> Callable[[SeaArmSim], None]:
    return lambda sim: sim.set_external_force(force)


def push(force: tuple[float, float], duration_s: float) -> Callable[[SeaArmSim], None]:
    return lambda sim: sim.set_external_force(force, duration_s=duration_s)


@lru_cache(maxsize=8)
def move_run(sim_payload_kg: float = 6.0, push_at_s: float | None = None, push_n: tuple[float, float] = (30.0, 0.0),
             push_s: float = 0.2) -> Run:
    """The tracker (6 kg model) moves the arm from hanging to (2.0, 1.0, 0.6) rad in 2 s, then holds."""
    opts = TrackerOptions(payload_kg=6.0)
    prepared = prepare(quintic_reference(np.array([2.0, 1.0, 0.6]), 2.0, 6.0), opts, traj_id=1)
    est = ExternalForceEstimator(EstimatorOptions(payload_kg=6.0))
    tracker = Tracker(opts)
    n = 4000
    out = Run(np.zeros(n), np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n), np.zeros(n))
    with SeaArmSim(SimConfig(payload_kg=sim_payload_kg, substeps=SUBSTEPS)) as sim:
        q, qd, _ = sim.sensor_values()
        tracker.tick(sim.t_s, np.array(q), np.array(qd))
        tracker.activate(prepared, sim.t_s)
        in_flight = [np.zeros(3)] * opts.command_delay_ticks
        applied = np.zeros(2)
        for k in range(n):
            q, qd, tau = sim.sensor_values()
            est.update(sim.t_s, q, qd, tau)
            out.t_s[k], out.applied_n[k] = sim.t_s, applied
            out.force_n[k], out.payload_kg[k], out.observability[k] = est.force_n, est.payload_kg, est.observability
            cmd = tracker.tick(sim.t_s, np.array(q), np.array(qd))
            assert cmd.tau_nm is not None, tracker.reason
            if push_at_s is not None and abs(sim.t_s - push_at_s) < 1e-6:
                sim.set_external_force(push_n, duration_s=push_s)
            applied = np.array(sim.external_force_n())
            in_flight.append(cmd.tau_nm)
            sim.step(in_flight.pop(0))
    return out


# ------------------------------------------------------------------------------ the simulator's inputs
@pytest.mark.parametrize("q_hold, force, payload, new_payload", [
    *[(q, f, 6.0, None) for q in (BENT, REACH) for f in ((0.0, 0.0), (30.0, 0.0), (-12.0, 25.0))],
    (BENT, (0.0, 0.0), 6.0, 7.5),      # (7.5 kg reaching out is beyond joint 1's continuous torque)
    (BENT, (10.0, -10.0), 2.0, 0.0), (REACH, (10.0, -10.0), 2.0, 0.0),
])
def test_external_force_acts_at_the_end_effector_and_the_payload_changes(q_hold, force, payload, new_payload):
    """At rest the springs carry g(q) - J(q)^T f exactly (the link side has no friction): the force
    acts at the EE point in the world frame, and set_payload's mass is the model's point mass."""
    model = arm_model()
    mass = payload if new_payload is None else new_payload
    g = GravityTorque(mass)
    with SeaArmSim(SimConfig(payload_kg=payload, q0_rad=q_hold, substeps=SUBSTEPS)) as sim:
        if new_payload is not None:
            sim.set_payload(new_payload)
        sim.set_external_force(force)
        qh = np.array(q_hold)
        for _ in range(3000):
            q, qd, tau = sim.sensor_values()
            sim.step((np.array(g(q)) + KP * (qh - np.array(q)) - KD * np.array(qd)).tolist())
        q, qd, tau = sim.sensor_values()
        assert sim.payload_kg == mass
    qa = np.array(q)
    expected = model.gravity(qa, mass).full().ravel() - model.jac(qa).full().T @ np.array(force)
    assert np.abs(qd).max() < 2e-3
    # measured 0.036 Nm at most (encoder quantisation 0.05 Nm; J^T f up to 20 Nm here)
    np.testing.assert_allclose(tau, expected, atol=0.06)


def test_external_force_accelerates_the_links_as_j_transpose_f_does_in_the_model():
    """One PyBullet sub-step, moving arm, the force applied as SeaArmSim.step applies it (payload
    link, world frame, at the EE point): qdd = M^-1 (u + J^T f - C qd - g) of the model."""
    import pybullet

    model = arm_model()
    q, qd, u = np.array([1.0, 0.8, 0.4]), np.array([0.3, -0.2, 0.5]), np.array([5.0, -3.0, 1.0])
    with SeaArmSim(SimConfig(payload_kg=6.0, q0_rad=tuple(q), substeps=SUBSTEPS)) as sim:
        cid, body, h = sim._cid, sim._body, sim.config.control_period_s / SUBSTEPS
        ee = model.fk(q).full().ravel()
        for f in ((0.0, 0.0), (30.0, 0.0), (0.0, -20.0), (12.0, 25.0)):
            for j in range(3):
                pybullet.resetJointState(body, j, q[j], qd[j], physicsClientId=cid)
            pybullet.setJointMotorControlArray(body, [0, 1, 2], pybullet.TORQUE_CONTROL, forces=u.tolist(),
                                               physicsClientId=cid)
            pybullet.applyExternalForce(body, 3, [f[0], f[1], 0.0], [ee[0], ee[1], 0.0], pybullet.WORLD_FRAME,
                                        physicsClientId=cid)
            pybullet.stepSimulation(physicsClientId=cid)
            qd1 = np.array([st[1] for st in pybullet.getJointStates(body, [0, 1, 2], physicsClientId=cid)])
            expected = model.qdd(q, qd, u + model.jac(q).full().T @ np.array(f), 6.0)
            np.testing.assert_allclose((qd1 - qd) / h, expected, rtol=1e-6, atol=1e-6)


def test_push_lasts_its_duration_on_top_of_the_held_force_and_a_reset_clears_both():
    with SeaArmSim(SimConfig(payload_kg=6.0, q0_rad=BENT, substeps=SUBSTEPS)) as sim:
        g = GravityTorque(6.0)
        sim.set_external_force((5.0, -2.0))
        sim.set_external_force((30.0, 0.0), duration_s=0.2)
        applied = []
        for _ in range(300):
            applied.append(sim.external_force_n())
            q, _, _ = sim.sensor_values()
            sim.step(g(q))
        a = np.array(applied)
        assert np.all(a[:200] == [35.0, -2.0]) and np.all(a[200:] == [5.0, -2.0])
        sim.set_external_force((0.0, 0.0))  # a zero held force ends the pull
        assert sim.external_force_n() == (0.0, 0.0)
        sim.set_external_force((1.0, 1.0))
        sim.set_external_force((1.0, 1.0), duration_s=1.0)
        sim.reset(BENT)
        assert sim.external_force_n() == (0.0, 0.0)
        assert sim.true_state()["external_force_n"].tolist() == [0.0, 0.0]


@pytest.mark.parametrize("call", [
    lambda s: s.set_external_force((math.nan, 0.0)),
    lambda s: s.set_external_force((0.0, math.inf)),
    lambda s: s.set_external_force((150.0, 150.0)),          # 212 N: above the 200 N accepted
    lambda s: s.set_external_force((1.0, 2.0, 3.0)),
    lambda s: s.set_external_force("strong"),
    lambda s: s.set_external_force((1.0, 0.0), duration_s=0.0),
    lambda s: s.set_external_force((1.0, 0.0), duration_s=-1.0),
    lambda s: s.set_external_force((1.0, 0.0), duration_s=math.nan),
    lambda s: s.set_external_force((1.0, 0.0), duration_s=120.0),
    lambda s: s.set_payload(math.nan),
    lambda s: s.set_payload(-1.0),
    lambda s: s.set_payload(25.0),
    lambda s: s.set_payload(math.inf),
])
def test_bad_world_inputs_are_refused_and_change_nothing(call):
    with SeaArmSim(SimConfig(payload_kg=6.0, q0_rad=BENT, substeps=SUBSTEPS)) as sim:
        sim.set_external_force((3.0, 4.0))
        with pytest.raises(InvalidSimInput):
            call(sim)
        assert sim.external_force_n() == (3.0, 4.0) and sim.payload_kg == 6.0
        sim.step([0.0, 0.0, 0.0])
        assert sim.external_force_n() == (3.0, 4.0)


# ------------------------------------------------------------------------------ the estimator
def test_step_force_steady_state_error_and_delay():
    """30 N along +x held from 0.5 s, then released; a 0.2 s push of -25 N along x at 2.5 s (the
    payload fit on: a horizontal force never counts as payload; a vertical one does, slowly: the
    next test)."""
    r = hold_run(BENT, 3.5, events={0.5: held((30.0, 0.0)), 1.5: held((0.0, 0.0)), 2.5: push((-25.0, 0.0), 0.2)})
    assert np.abs(r.force_n[r.window(0.1, 0.5)]).max() < 0.1     # at rest, no force: measured 0.04 N
    err = r.error(1.0, 1.5)                                         # steady state of the step
    assert np.abs(err.mean(axis=0)).max() < 0.1, err.mean(axis=0)   # measured 0.01 / 0.02 N
    assert np.abs(err).max() < 0.2, np.abs(err).max(axis=0)
    # first order with 1/K_o = 20 ms, plus the tick between the step and the state that shows it
    rise = r.rise_ms(0.5, 0, 30.0)
    assert 1e3 / K_O - 2 <= rise <= 1e3 / K_O + 3, rise            # measured 21 ms
    assert r.rise_ms(1.5, 0, 0.0, start=30.0) == pytest.approx(rise, abs=1)   # release: the same filter
    assert np.abs(r.error(1.8, 2.5)).max() < 0.2                   # back at zero
    assert 24.0 < -r.force_n[r.window(2.5, 2.75), 0].min() < 25.2  # the push: 1 - exp(-10) of it
    assert r.rise_ms(2.5, 0, -25.0) == pytest.approx(rise, abs=1)
    assert np.abs(r.error(2.9, 3.5)).max() < 0.2
    assert np.abs(r.payload_kg - 6.0).max() < 0.02                # x forces: no payload


def test_vertical_forces_become_payload_at_the_fit_s_pace_or_not_at_all_with_the_fit_off():
    """The documented ambiguity: a held vertical force is what a payload does to the joints. With
    the fit on, 20 N down held for 4 s is relabelled payload (+2.04 kg) with the fit's time
    constant; a 0.2 s vertical push moves the payload estimate by ~0.2 s / 1 s of its weight.
    With the fit off the force stays force."""
    events = {0.5: held((0.0, -20.0))}
    on = hold_run(BENT, 4.5, events=events)
    off = hold_run(BENT, 4.5, events=events, options=EstimatorOptions(payload_kg=6.0, estimate_payload=False))
    np.testing.assert_allclose(off.error(1.0, 4.5), 0.0, atol=0.2)
    assert on.payload_kg[-1] == pytest.approx(6.0 + 20.0 / 9.81, abs=0.1)       # measured 8.02 kg
    assert np.abs(on.force_n[on.window(4.0, 4.5)]).max() < 1.0                   # now payload, not force
    i63 = int(np.argmax(on.payload_kg - 6.0 >= (1 - math.exp(-1)) * 20.0 / 9.81))
    assert 0.3 < on.t_s[i63] - 0.5 < 1.5, on.t_s[i63]                             # measured 0.59 s
    shifted = hold_run(BENT, 1.5, events={0.5: push((0.0, -20.0), 0.2)})
    assert 0.1 < shifted.payload_kg[-1] - 6.0 < 0.4, shifted.payload_kg[-1]      # measured +0.21 kg


def test_ramp_force_lags_by_the_rate_times_the_time_constant():
    """A horizontal force ramping 0 -> 20 N in 1 s (then held): the first-order lag is the rate
    over K_o (0.4 N); with the fit off, a diagonal ramp (15, 10) N the same way."""
    def ramp(to: tuple[float, float]) -> dict[float, Callable[[SeaArmSim], None]]:
        return {0.5 + i * 1e-3: held((to[0] * i / 1000, to[1] * i / 1000)) for i in range(1001)}

    r = hold_run(BENT, 2.0, events=ramp((20.0, 0.0)))
    lag = -r.error(0.7, 1.5)[:, 0]
    assert lag.mean() == pytest.approx(20.0 / K_O, abs=0.1), lag.mean()          # measured 0.41 N
    assert lag.max() < 20.0 / K_O + 0.3
    assert np.abs(r.error(1.7, 2.0)).max() < 0.2
    d = hold_run(BENT, 2.0, events=ramp((15.0, 10.0)), options=EstimatorOptions(payload_kg=6.0, estimate_payload=False))
    lag2 = -d.error(0.7, 1.5)
    np.testing.assert_allclose(lag2.mean(axis=0), np.array([15.0, 10.0]) / K_O, atol=0.1)
    assert np.abs(d.error(1.7, 2.0)).max() < 0.2


def test_no_false_force_in_fast_motion_and_a_push_during_it():
    """The tracked 2 s move (up to 1.5 rad/s, the model's dynamics in full): no force is seen
    where there is none; a 30 N push at 1.0 s is."""
    quiet = move_run()
    assert np.abs(quiet.force_n).max() < 0.3, np.abs(quiet.force_n).max(axis=0)  # measured 0.08 N
    assert np.abs(quiet.payload_kg - 6.0).max() < 0.02
    r = move_run(push_at_s=1.0)
    assert 1e3 / K_O - 2 <= r.rise_ms(1.0, 0, 30.0) <= 1e3 / K_O + 3
    err = r.error(1.08, 1.2)                     # the push held, after its rise
    assert np.abs(err).max() < 1.0, np.abs(err).max(axis=0)       # measured 0.50 N
    assert np.abs(r.error(1.35, 4.0)).max() < 0.3
    assert np.abs(r.payload_kg - 6.0).max() < 0.05                # measured 0.026 kg


def test_payload_estimate_at_rest_after_a_change_and_in_motion():
    # 7.5 kg on an arm modelled with 6 kg, at rest in the bent pose
    r = hold_run(BENT, 3.0, sim_payload_kg=7.5, model_payload_kg=6.0)
    assert r.payload_kg[-1] == pytest.approx(7.5, abs=0.05)
    assert np.abs(r.force_n[r.window(2.5, 3.0)]).max() < 0.5
    # a change at run time: first a vertical force, then payload
    c = hold_run(BENT, 4.0, events={0.5: lambda sim: sim.set_payload(7.5)})
    # (the fit has 0.5 s of history: within 0.1 s it has taken a fifth of it; measured peak 12.3 N)
    assert 0.75 * 1.5 * 9.81 < -c.force_n[c.window(0.5, 0.6), 1].min() < 1.5 * 9.81 + 0.3
    assert c.payload_kg[c.window(0.6, 0.61)][0] < 6.5
    i63 = int(np.argmax(c.payload_kg - 6.0 >= (1 - math.exp(-1)) * 1.5))
    assert 0.3 < c.t_s[i63] - 0.5 < 1.5, c.t_s[i63]
    assert c.payload_kg[-1] == pytest.approx(7.5, abs=0.1)
    assert np.abs(c.force_n[c.window(3.5, 4.0)]).max() < 1.0
    # 7.5 kg through the tracked move planned for 6 kg: hanging the vertical is not observable,
    # lifting it converges
    m = move_run(sim_payload_kg=7.5)
    assert m.observability[0] < 0.01
    assert m.payload_kg[m.window(1.0, 1.01)][0] == pytest.approx(7.5, abs=0.3)   # measured 7.36 kg
    assert m.payload_kg[-1] == pytest.approx(7.5, abs=0.05)
    assert np.abs(m.error(2.5, 4.0)).max() < 0.5


def test_stretched_pose_senses_only_the_force_across_the_arm():
    """Hanging (q = 0, J of rank 1): a force across the arm is measured, one along it is carried by
    the structure and fades instead of blowing up; the payload cannot be seen there."""
    across = hold_run((0.0, 0.0, 0.0), 1.5, events={0.5: held((10.0, 0.0))})
    err = across.error(1.0, 1.5)
    assert np.abs(err[:, 0]).max() < 0.3
    # the 10 N deflect the arm 4 deg off the vertical: the force's component along the arm
    # (0.7 N) is 90 % unobservable there (observability 0.10): measured error 0.70 N in y
    assert across.observability[across.window(1.0, 1.5)].max() < 0.2 and np.abs(err[:, 1]).max() < 1.0
    along = hold_run((0.0, 0.0, 0.0), 1.5, events={0.5: held((0.0, -20.0))},
                     options=EstimatorOptions(payload_kg=6.0, estimate_payload=False))
    assert along.observability.max() < 0.01
    assert np.all(np.isfinite(along.force_n)) and np.abs(along.force_n).max() < 0.5
    heavy = hold_run((0.0, 0.0, 0.0), 1.5, sim_payload_kg=7.5)
    assert np.abs(heavy.payload_kg - 6.0).max() < 0.05 and np.abs(heavy.force_n).max() < 0.5


def test_skipped_states_give_the_same_estimate():
    """The separate tracker process answers the newest state and may skip some: any step works."""
    r = hold_run(BENT, 1.5, events={0.5: held((20.0, -10.0))}, every=3,
                 options=EstimatorOptions(payload_kg=6.0, estimate_payload=False))
    err = r.error(1.0, 1.5)
    assert np.abs(err).max() < 0.2, np.abs(err).max(axis=0)


def test_restarts_gaps_jumps_and_non_finite_states():
    est = ExternalForceEstimator(EstimatorOptions(payload_kg=6.0))
    q, qd, tau = [2.4, 1.2, 0.6], [0.0, 0.0, 0.0], [1.0, 2.0, 3.0]
    assert est.update(0.0, q, qd, tau) and est.restarts == 1 and est.force_n == (0.0, 0.0)
    for k in range(1, 50):
        est.update(k * 1e-3, q, qd, tau)
    assert est.restarts == 1 and est.force_n != (0.0, 0.0)     # the residual builds up
    before = est.force_n
    assert not est.update(0.05, [math.nan, 1.2, 0.6], qd, tau)   # refused, nothing changes
    assert not est.update(0.05, q, qd, [1.0, math.inf, 3.0])
    assert est.rejected == 2 and est.force_n == before and est.updates == 50
    est.update(0.2, q, qd, tau)                                  # a 150 ms gap: restart
    assert est.restarts == 2 and est.force_n == (0.0, 0.0)
    est.update(0.201, [2.5, 1.2, 0.6], qd, tau)                  # a 0.1 rad jump at rest: restart
    assert est.restarts == 3
    est.update(0.201, [2.5, 1.2, 0.6], qd, tau)                  # the same stamp again: restart
    assert est.restarts == 4
    est.reset()
    assert est.updates == 0 and est.payload_kg == 6.0
    with pytest.raises(ValueError, match="observer_gain_per_s"):
        ExternalForceEstimator(EstimatorOptions(observer_gain_per_s=0.0))
    with pytest.raises(ValueError, match="payload_kg"):
        ExternalForceEstimator(EstimatorOptions(payload_kg=math.nan))


def test_cost_per_call_fits_the_1khz_loop():
    cost = measure_cost(10000)
    # measured 6.6 us (lower quartile) on the 2-core VM; the budget is 30 us
    assert cost["lower_quartile_us"] < 30.0, cost
