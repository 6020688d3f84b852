"""Low-level spring-torque loop of the three SEAs: PD + disturbance observer (DOB).

Per joint, sampled at the control period T (1 kHz, as on the paper's real-time computer):

    e      = tau_ref - tau_s                       (tau_s: measured spring torque, Nm)
    u_c    = tau_ref + Kp e - Kd d(tau_s)/dt       (feedforward + PD, derivative on the measurement,
                                                    low-pass filtered, so a step in tau_ref gives no kick)
    d_hat  = Q(z) [P_n^-1 tau_s] - Q(z) [u]        (DOB, Kong, Tomizuka et al. style)
    u      = u_c - d_hat                           (joint-side motor torque command, Nm)

with the nominal plant of the blocked-output actuator P_n(s) = k / (B s^2 + k) (B = N^2 J_m the
reflected rotor inertia, k the spring stiffness) and the Q-filter a 2nd-order Butterworth low
pass, Q(s) = w^2 / (s^2 + sqrt(2) w s + w^2), w = 2 pi dob_cutoff_hz. Every effect that is not
in P_n (gear friction, link motion seen as B q'' at the motor, injected disturbances) is
estimated below the Q-filter bandwidth and cancelled, which is what makes the zero-torque
mode (tau_ref = 0) backdrivable. The DOB's Q[u] branch is fed the torque the motor actually
produced over the last period (after the voltage and current limits), so saturation does not
wind it up.

The loop is plain Python over three joints: it runs once per 1 ms tick inside the simulator
and numpy would cost more than the arithmetic.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import scipy.linalg

from purpose_robot.description import Actuator


def _q_filter_zoh(cutoff_hz: float, period_s: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    """ZOH discretisation of x' = A x + b w, the controllable form of 1 / (s^2 + a1 s + a0).

    Returns (Ad (2, 2), bd (2,), a0, a1). Then Q w = a0 x[0] and s^2 w / den = w - a0 x0 - a1 x1.
    """
    w = 2.0 * math.pi * cutoff_hz
    a0, a1 = w * w, math.sqrt(2.0) * w
    a = np.array([[0.0, 1.0], [-a0, -a1]])
    big = np.zeros((3, 3))
    big[:2, :2] = a * period_s
    big[1, 2] = period_s
    e = scipy.linalg.expm(big)
    return e[:2, :2], e[:2, 2], a0, a1


class TorqueLoop:
    """PD + DOB spring-torque controllers of the joints (one independent loop each).

    Args:
        actuators: one :class:`Actuator` per joint (stiffness, inertia, gains, Q cutoff).
        period_s: sampling period of the loop (s).
        dob_enabled: False turns the observer off (PD + feedforward only), for comparison.
    """

    def __init__(self, actuators: Sequence[Actuator], period_s: float, dob_enabled: bool = True):
        self.n = len(actuators)
        self.period_s = float(period_s)
        self.dob_enabled = bool(dob_enabled)
        self._kp = [a.torque_kp for a in actuators]
        self._kd = [a.torque_kd_s for a in actuators]
        self._b_over_k = [a.reflected_inertia_kgm2 / a.spring_stiffness_nm_rad for a in actuators]
        self._alpha = [math.exp(-2.0 * math.pi * a.torque_derivative_filter_hz * period_s) for a in actuators]
        self._filters = []
        for a in actuators:
            ad, bd, a0, a1 = _q_filter_zoh(a.dob_cutoff_hz, period_s)
            self._filters.append((float(ad[0, 0]), float(ad[0, 1]), float(ad[1, 0]), float(ad[1, 1]),
                                  float(bd[0]), float(bd[1]), a0, a1))
        self.reset()

    def reset(self) -> None:
        """Zero every internal state (filters, previous error, DOB estimate)."""
        n = self.n
        self._xt = [[0.0, 0.0] for _ in range(n)]  # Q-filter states of the measured torque
        self._xu = [[0.0, 0.0] for _ in range(n)]  # Q-filter states of the applied motor torque
        self._u_applied = [0.0] * n
        self._e_prev: list[float] | None = None  # measured torque of the last sample
        self._de = [0.0] * n
        self.dob_estimate_nm = [0.0] * n

    def update(self, tau_ref_nm: Sequence[float], tau_meas_nm: Sequence[float]) -> list[float]:
        """One sample: joint-side motor torque commands (Nm) for the next period.

        Args:
            tau_ref_nm: desired spring torque per joint (Nm).
            tau_meas_nm: measured spring torque per joint (Nm), from the encoders.
        """
        out = [0.0] * self.n
        e_prev = self._e_prev
        e_now = [0.0] * self.n
        for i in range(self.n):
            ref = tau_ref_nm[i]
            ts = tau_meas_nm[i]
            e = ref - ts
            e_now[i] = ts
            de_raw = 0.0 if e_prev is None else (e_prev[i] - ts) / self.period_s
            al = self._alpha[i]
            de = al * self._de[i] + (1.0 - al) * de_raw
            self._de[i] = de
            u = ref + self._kp[i] * e + self._kd[i] * de
            ad00, ad01, ad10, ad11, bd0, bd1, a0, a1 = self._filters[i]
            xt = self._xt[i]
            # Q u: the state already holds u up to the last period (ZOH input, no feedthrough).
            xu = self._xu[i]
            ua = self._u_applied[i]
            xu = [ad00 * xu[0] + ad01 * xu[1] + bd0 * ua, ad10 * xu[0] + ad11 * xu[1] + bd1 * ua]
            self._xu[i] = xu
            # Q P_n^-1 tau_s = Q tau_s + (B/k) Q s^2 tau_s (biproper: uses tau_s of this sample).
            q_ts = a0 * xt[0]
            q_s2_ts = a0 * (ts - a0 * xt[0] - a1 * xt[1])
            d_hat = q_ts + self._b_over_k[i] * q_s2_ts - a0 * xu[0]
            self.dob_estimate_nm[i] = d_hat
            if self.dob_enabled:
                u -= d_hat
            self._xt[i] = [ad00 * xt[0] + ad01 * xt[1] + bd0 * ts, ad10 * xt[0] + ad11 * xt[1] + bd1 * ts]
            out[i] = u
        self._e_prev = e_now
        return out

    def record_applied(self, u_applied_nm: Sequence[float]) -> None:
        """Tell the DOB the mean joint-side motor torque actually produced over the last period."""
        self._u_applied = [float(v) for v in u_applied_nm]
