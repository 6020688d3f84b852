"""Measurements of the SEA torque loop and of the simulated arm (the figures in the docs).

Every function runs the real simulator (:class:`~sea_driver_sim.sim.SeaArmSim`) and returns
numbers; the tests assert on them and ``python -m sea_driver_sim.identify`` prints them.
Blocked-output runs (``locked_output=True``) are the usual SEA test bench: the link is clamped
and the loop acts on the motor, gear and spring only.

Any robot: every function takes a :class:`SimConfig`; with ``model`` set (a robot from its URDF)
the arrays have one column per joint and the rigid model is the robot's URDF dynamics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from purpose_robot.model import arm_model, rk4_step
from purpose_robot.robot_files import RobotModel
from sea_driver_sim.sim import SeaArmSim, SimConfig

BENCH = SimConfig(locked_output=True, q0_rad=(0.5, 0.5, 0.5))


@dataclass(frozen=True)
class StepResponse:
    """Spring-torque response to a torque-command step, per joint (n,).

    Attributes:
        rise_time_s: 10 % to 90 % of the step.
        overshoot_pct: peak above the step, percent of the step.
        settling_time_s: last time the error left a +-2 % band.
        final_error_nm: error at the end of the run.
    """

    rise_time_s: np.ndarray
    overshoot_pct: np.ndarray
    settling_time_s: np.ndarray
    final_error_nm: np.ndarray


def step_response(config: SimConfig = BENCH, step_nm: float = 10.0, duration_s: float = 0.1) -> StepResponse:
    """Command ``step_nm`` on every joint at t = 0 and measure the spring torque."""
    with SeaArmSim(config) as sim:
        n = round(duration_s / config.control_period_s)
        nj = sim.n_joints
        tau = np.empty((n, nj))
        for k in range(n):
            sim.step([step_nm] * nj)
            tau[k] = sim.measure().tau_nm
    t = np.arange(1, n + 1) * config.control_period_s
    y = tau / step_nm
    rise = np.array([t[np.argmax(y[:, j] >= 0.9)] - t[np.argmax(y[:, j] >= 0.1)] for j in range(nj)])
    overshoot = 100.0 * np.maximum(y.max(axis=0) - 1.0, 0.0)
    settle = []
    for j in range(nj):
        outside = np.nonzero(np.abs(y[:, j] - 1.0) > 0.02)[0]
        settle.append(t[outside[-1]] if outside.size else 0.0)
    return StepResponse(rise, overshoot, np.array(settle), step_nm - tau[-1])


def frequency_response(config: SimConfig = BENCH, freqs_hz: tuple[float, ...] = (2, 5, 10, 20, 30, 40, 50, 60,
                                                                                  70, 80, 100, 150),
                       amplitude_nm: float = 4.0, offset_nm: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Gain and phase (rad) of measured over commanded torque, (n_freq, n) each.

    Each frequency runs at least 6 periods (and 0.3 s); the second half is fitted by least
    squares with a sine and a cosine at that frequency. The default 4 Nm amplitude keeps the
    motors below their peak torque up to 150 Hz (joint 3: 70 Nm) and well above friction.
    """
    dt = config.control_period_s
    with SeaArmSim(config) as sim:
        nj = sim.n_joints
        gains = np.empty((len(freqs_hz), nj))
        phases = np.empty((len(freqs_hz), nj))
        for i, f in enumerate(freqs_hz):
            sim.reset(config.q0_rad)
            n = round(max(0.3, 6.0 / f) / dt)
            t_cmd = np.arange(n) * dt  # the command of step k acts over [k dt, (k+1) dt)
            cmd = offset_nm + amplitude_nm * np.sin(2 * np.pi * f * t_cmd)
            y = np.empty((n, nj))
            for k in range(n):
                sim.step([cmd[k]] * nj)
                y[k] = sim.measure().tau_nm
            half = n // 2
            basis = np.c_[np.sin(2 * np.pi * f * t_cmd[half:]), np.cos(2 * np.pi * f * t_cmd[half:]),
                          np.ones(n - half)]
            coef = np.linalg.lstsq(basis, y[half:], rcond=None)[0]  # (3, 3): sin, cos, offset rows
            gains[i] = np.hypot(coef[0], coef[1]) / amplitude_nm
            phases[i] = np.arctan2(coef[1], coef[0])
    return gains, phases


def bandwidth_hz(freqs_hz: tuple[float, ...], gains: np.ndarray) -> np.ndarray:
    """First -3 dB crossing per joint, interpolated in log frequency (nan if none)."""
    out = np.full(gains.shape[1], math.nan)
    lf = np.log(np.asarray(freqs_hz, dtype=float))
    level = 1.0 / math.sqrt(2.0)
    for j in range(gains.shape[1]):
        below = np.nonzero(gains[:, j] < level)[0]
        if below.size and below[0] > 0:
            i = below[0]
            g0, g1 = gains[i - 1, j], gains[i, j]
            out[j] = math.exp(lf[i - 1] + (g0 - level) / (g0 - g1) * (lf[i] - lf[i - 1]))
    return out


def sinusoid_tracking(config: SimConfig, bias_nm: tuple[float, ...],
                      amplitude_nm: float, freq_hz: float, duration_s: float) -> np.ndarray:
    """RMS of (measured - commanded) spring torque over the second half, relative to the amplitude (n,)."""
    dt = config.control_period_s
    n = round(duration_s / dt)
    err = np.empty((n, len(bias_nm)))
    with SeaArmSim(config) as sim:
        for k in range(n):
            cmd = np.asarray(bias_nm) + amplitude_nm * math.sin(2 * math.pi * freq_hz * k * dt)
            sim.step(cmd)
            # The measurement at the end of step k is compared with the command of step k.
            err[k] = sim.measure().tau_nm - cmd
    return np.sqrt(np.mean(err[n // 2:] ** 2, axis=0)) / amplitude_nm


def disturbance_rejection(config: SimConfig = BENCH, amplitude_nm: float = 10.0, freq_hz: float = 1.0,
                          bias_nm: float = 5.0, duration_s: float = 2.0) -> dict[str, np.ndarray]:
    """Zero-torque command against a motor-side disturbance bias + A sin(2 pi f t) (Nm).

    Returns the RMS spring torque over the second half (the residual the link would feel)
    with the DOB on and off, (n,) each, and the DOB estimate's RMS error (on).
    """
    dt = config.control_period_s
    n = round(duration_s / dt)
    out: dict[str, np.ndarray] = {}
    for dob in (True, False):
        with SeaArmSim(replace(config, dob_enabled=dob)) as sim:
            nj = sim.n_joints
            tau = np.empty((n, nj))
            est_err = np.empty((n, nj))
            for k in range(n):
                d = bias_nm + amplitude_nm * math.sin(2 * math.pi * freq_hz * k * dt)
                sim.set_motor_disturbance([d] * nj)
                sim.step([0.0] * nj)
                m = sim.measure()
                tau[k] = m.tau_nm
                est_err[k] = m.dob_estimate_nm - d
        key = "on" if dob else "off"
        out[f"residual_rms_nm_{key}"] = np.sqrt(np.mean(tau[n // 2:] ** 2, axis=0))
        if dob:
            out["estimate_rms_error_nm"] = np.sqrt(np.mean(est_err[n // 2:] ** 2, axis=0))
    return out


# A pose for free-arm tracking: held by gravity compensation, below horizontal (stable).
FREE_Q0_RAD = (0.3, 0.3, 0.3)


def gravity_nm(q_rad: tuple[float, ...], payload_kg: float,
               model: RobotModel | None = None) -> tuple[float, ...]:
    """Rigid-model gravity torque g(q) (n,) Nm: the command that holds the arm at ``q_rad`` (the
    reference arm's hand model, or ``model``'s URDF dynamics)."""
    fn = arm_model().gravity if model is None else model.dynamics().gravity
    return tuple(float(v) for v in np.asarray(fn(q_rad, payload_kg)).ravel())


# A fall that stays in the actuators' speed range (|qd| < 4 rad/s) for 0.3 s, 6 kg payload.
FALL_Q0_RAD = (1.2, 0.8, 0.8)


def zero_torque_fall(q0_rad: tuple[float, ...] = FALL_Q0_RAD, payload_kg: float = 6.0,
                     duration_s: float = 0.3, **changes: object) -> dict[str, float]:
    """Release the arm with zero command and compare with the rigid model (RK4, u = 0).

    End stops and soft limits are off (the comparison is about the actuators). ``changes``
    override :class:`SimConfig` fields (e.g. ``dob_enabled=False``, ``torque_loop_enabled=False``).

    Returns the largest joint-angle gap (rad) and end-effector gap (m) over the run, and the
    largest rigid-model joint speed (rad/s).
    """
    cfg = replace(SimConfig(payload_kg=payload_kg, q0_rad=q0_rad, hard_stop_margin_rad=None,
                            soft_limit_margin_rad=1e9), **changes)  # type: ignore[arg-type]
    model: Any = arm_model() if cfg.model is None else cfg.model.dynamics()
    dt = cfg.control_period_s
    n = round(duration_s / dt)
    nj = len(q0_rad)
    q, qd = np.array(q0_rad, dtype=float), np.zeros(nj)
    gap_q = gap_ee = qd_max = 0.0
    with SeaArmSim(cfg) as sim:
        for _ in range(n):
            q, qd = rk4_step(model, q, qd, np.zeros(nj), payload_kg, dt)
            sim.step([0.0] * nj)
            m = sim.measure()
            ee_rigid = np.asarray(model.fk(q)).ravel()
            gap_q = max(gap_q, float(np.abs(m.q_rad - q).max()))
            gap_ee = max(gap_ee, float(np.linalg.norm(m.ee_m - ee_rigid)))
            qd_max = max(qd_max, float(np.abs(qd).max()))
    return {"gap_q_rad": gap_q, "gap_ee_m": gap_ee, "rigid_qd_max_rad_s": qd_max}


def substep_convergence(substeps: tuple[int, ...] = (5, 10, 20),
                        duration_s: float = 0.5) -> list[dict[str, float]]:
    """Largest change in q (rad) and measured torque (Nm) when the sub-step is halved.

    Reference run: 6 kg payload from (0.3, 0.5, 0.5) under sinusoidal commands on every
    joint, encoders unquantised. Entry i compares ``substeps[i]`` with ``substeps[i + 1]``.
    """
    runs = []
    for ns in substeps:
        cfg = SimConfig(payload_kg=6.0, q0_rad=(0.3, 0.5, 0.5), substeps=ns, encoder_quantization=False)
        n = round(duration_s / cfg.control_period_s)
        qs, taus = np.empty((n, 3)), np.empty((n, 3))
        with SeaArmSim(cfg) as sim:
            for k in range(n):
                t = k * cfg.control_period_s
                sim.step([30 * math.sin(2 * math.pi * 2 * t) + 20, 15 * math.sin(2 * math.pi * 3 * t),
                          8 * math.sin(2 * math.pi * 5 * t) + 5])
                m = sim.measure()
                qs[k], taus[k] = m.q_rad, m.tau_nm
        runs.append((ns, qs, taus))
    out = []
    for (ns, q0, t0), (ns2, q1, t1) in zip(runs, runs[1:], strict=False):
        out.append({"substeps": ns, "halved_to": ns2, "dq_rad": float(np.abs(q1 - q0).max()),
                    "dtau_nm": float(np.abs(t1 - t0).max())})
    return out


def main() -> None:
    """Print every figure of docs/sea_driver_sim.md."""
    sr = step_response()
    print("step 10 Nm (blocked output): rise", np.round(sr.rise_time_s * 1e3, 1), "ms, overshoot",
          np.round(sr.overshoot_pct, 1), "%, settling (2%)", np.round(sr.settling_time_s * 1e3, 1), "ms")
    freqs = (2, 5, 10, 20, 30, 40, 50, 60, 70, 80, 100, 150)
    g, ph = frequency_response(freqs_hz=freqs)
    for f, gi, pi in zip(freqs, g, ph, strict=True):
        print(f"  {f:5.0f} Hz gain {np.round(gi, 3)} phase {np.round(np.degrees(pi), 1)} deg")
    print("bandwidth -3 dB:", np.round(bandwidth_hz(freqs, g), 1), "Hz")
    print("sinusoid 10 Nm 10 Hz (blocked): rms error / amplitude",
          np.round(sinusoid_tracking(BENCH, (0.0, 0.0, 0.0), 10.0, 10.0, 1.0), 3))
    free = SimConfig(payload_kg=6.0, q0_rad=FREE_Q0_RAD)
    err = sinusoid_tracking(free, gravity_nm(FREE_Q0_RAD, 6.0), 2.0, 5.0, 1.0)
    print(f"sinusoid 2 Nm 5 Hz (free arm, 6 kg, on gravity compensation at {FREE_Q0_RAD}): "
          "rms error / amplitude", np.round(err, 3))
    dr = disturbance_rejection()
    print("disturbance 5 + 10 sin(2 pi 1 Hz t) Nm at the motor, zero-torque command: residual rms on",
          np.round(dr["residual_rms_nm_on"], 3), "off", np.round(dr["residual_rms_nm_off"], 3), "Nm")
    cases: list[tuple[str, dict[str, Any]]] = [
        ("SEA zero torque (PD + DOB)", {}), ("PD only (DOB off)", {"dob_enabled": False}),
        ("motors unpowered", {"torque_loop_enabled": False})]
    for label, kw in cases:
        r = zero_torque_fall(**kw)
        print(f"fall vs rigid, {label}: max |q gap| {r['gap_q_rad']:.4f} rad, "
              f"max EE gap {r['gap_ee_m']:.4f} m (rigid max |qd| {r['rigid_qd_max_rad_s']:.2f} rad/s)")
    for c in substep_convergence(substeps=(5, 10, 20, 40)):
        print(f"substeps {c['substeps']} -> {c['halved_to']}: max dq {c['dq_rad']:.2e} rad, "
              f"max dtau {c['dtau_nm']:.3f} Nm")


if __name__ == "__main__":
    main()
