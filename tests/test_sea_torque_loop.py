"""SEA torque loop on the blocked-output bench and on the arm: numbers from the running sim."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from sea_driver_sim import identify
from sea_driver_sim.sim import SeaArmSim, SimConfig

FREQS_HZ = (5, 10, 20, 30, 40, 50, 60, 70, 80, 100)


def test_step_response_is_fast_and_well_damped():
    sr = identify.step_response(step_nm=10.0, duration_s=0.1)
    assert np.all(sr.rise_time_s <= 0.008), sr.rise_time_s          # 10-90 % within 8 ms
    assert np.all(sr.rise_time_s >= 0.002), sr.rise_time_s          # not an instant jump: a real plant
    assert np.all(sr.overshoot_pct < 5.0), sr.overshoot_pct
    assert np.all(sr.settling_time_s < 0.02), sr.settling_time_s    # +-2 % within 20 ms
    assert np.all(np.abs(sr.final_error_nm) < 0.05), sr.final_error_nm


def test_closed_loop_bandwidth_above_30_hz_and_unity_at_low_frequency():
    gains, phases = identify.frequency_response(freqs_hz=FREQS_HZ)
    bw = identify.bandwidth_hz(FREQS_HZ, gains)
    assert np.all(bw > 45.0), bw   # measured ~59/59/63 Hz; the 1 kHz tracker needs > 30 Hz
    assert np.all(bw < 150.0), bw  # a 1 kHz sampled loop cannot honestly do better
    assert np.all(np.abs(gains[0] - 1.0) < 0.03), gains[0]      # 5 Hz: unity gain
    assert np.all(gains.max(axis=0) < 1.1), gains.max(axis=0)   # no resonant peak
    assert np.all(np.diff(phases[:, 0]) < 0.0)                  # phase lag grows with frequency


def test_sinusoid_tracking_error_blocked_output():
    err_10hz = identify.sinusoid_tracking(identify.BENCH, (0.0, 0.0, 0.0), 10.0, 10.0, 0.6)
    err_2hz = identify.sinusoid_tracking(identify.BENCH, (5.0, 5.0, 5.0), 10.0, 2.0, 1.0)
    assert np.all(err_10hz < 0.22), err_10hz   # ~0.17: mostly the 14 deg phase lag at 10 Hz
    assert np.all(err_2hz < 0.06), err_2hz
    assert np.all(err_2hz < err_10hz / 2.0)


def test_dob_rejects_low_frequency_disturbance_better_than_pd_alone():
    r = identify.disturbance_rejection(amplitude_nm=10.0, freq_hz=1.0, bias_nm=5.0, duration_s=1.5)
    on, off = r["residual_rms_nm_on"], r["residual_rms_nm_off"]
    assert np.all(on < 0.1), on                   # measured ~0.04 Nm against an 11 Nm rms disturbance
    assert np.all(off > 0.5), off                 # PD alone: disturbance / (1 + Kp) ~ 0.9 Nm
    assert np.all(on < off / 10.0)
    assert np.all(r["estimate_rms_error_nm"] < 0.5), r["estimate_rms_error_nm"]


def test_zero_command_renders_near_zero_torque_on_moving_arm():
    # The arm swings from a tilted pose: the spring torque stays a small fraction of gravity.
    cfg = SimConfig(payload_kg=6.0, q0_rad=identify.FALL_Q0_RAD, hard_stop_margin_rad=None,
                    soft_limit_margin_rad=1e9)
    with SeaArmSim(cfg) as sim:
        taus = []
        for _ in range(200):
            sim.step([0.0, 0.0, 0.0])
            taus.append(sim.measure().tau_nm)
    rms = np.sqrt(np.mean(np.square(taus), axis=0))
    gravity = np.abs(identify.gravity_nm(identify.FALL_Q0_RAD, 6.0))
    assert np.all(rms < 0.03 * gravity + 0.2), (rms, gravity)


def test_high_level_command_is_clipped_to_continuous_torque_and_reported():
    with SeaArmSim(identify.BENCH) as sim:
        for _ in range(60):
            sim.step([100.0, -80.0, 40.0])
        m = sim.measure()
    assert m.saturated.all()
    np.testing.assert_allclose(m.tau_ref_nm, [65.0, -65.0, 36.0])
    np.testing.assert_allclose(m.tau_nm, [65.0, -65.0, 36.0], atol=0.2)


def test_no_saturation_reported_for_small_commands():
    with SeaArmSim(identify.BENCH) as sim:
        flags = []
        for k in range(50):
            sim.step([2.0 * np.sin(0.1 * k)] * 3)
            flags.append(sim.measure().saturated)
    assert not np.any(flags)


def test_motor_torque_falls_with_speed_back_emf():
    # Joint 3 without payload, pushed with its full continuous torque: the link speeds up until
    # the back-EMF leaves no motoring torque. The motor never exceeds the linear envelope.
    cfg = SimConfig(payload_kg=0.0, q0_rad=(0.0, 1.0, 0.3))
    act = cfg.robot.actuators[2]
    with SeaArmSim(cfg) as sim:
        speeds, torques, sat = [], [], []
        for _ in range(400):
            sim.step([0.0, 0.0, 36.0])
            m = sim.measure()
            speeds.append(sim.true_state()["motor_qd_rad_s"][2])
            torques.append(m.motor_torque_nm[2])
            sat.append(m.saturated[2])
    speeds, torques = np.array(speeds), np.array(torques)
    assert speeds.max() < act.no_load_speed_rad_s            # cannot motor past the no-load speed
    assert speeds.max() > 0.75 * act.no_load_speed_rad_s     # but gets close
    fast = speeds > 2.0
    assert fast.any()
    # Mean torque over a period lies under the envelope at the period's start speed (+ margin
    # for the speed change within the period).
    envelope = act.peak_torque_nm * (1.0 - speeds / act.no_load_speed_rad_s)
    assert np.all(torques[1:][fast[:-1]] <= envelope[:-1][fast[:-1]] + 3.0)
    assert np.any(np.array(sat)[fast])                         # and the limit is reported


@pytest.mark.parametrize("substeps", [5, 10])
def test_dob_off_is_still_stable_pd(substeps):
    cfg = replace(identify.BENCH, dob_enabled=False, substeps=substeps)
    sr = identify.step_response(cfg, step_nm=10.0, duration_s=0.1)
    # Without the observer the loop is a PD on a friction-affected plant: still settles close.
    assert np.all(np.abs(sr.final_error_nm) < 0.5), sr.final_error_nm
    assert np.all(sr.overshoot_pct < 10.0)
