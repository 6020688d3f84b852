"""The actuator envelope (purpose_robot.envelope) against the simulator's drive model."""

import math

import numpy as np
import pytest

from purpose_robot.description import REFERENCE_ROBOT
from purpose_robot.envelope import (
    envelope_excess,
    envelope_rows,
    link_torque_interval,
    motor_torque_limits,
    motor_torque_needed,
    robot_torque_interval,
)

ACTS = REFERENCE_ROBOT.actuators


def sim_drive_limits(peak: float, no_load: float, w: float) -> tuple[float, float]:
    """The drive limits exactly as ``sea_driver_sim.sim.SeaArmSim.step`` applies them (scalar)."""
    slope = peak / no_load
    if w >= 0.0:
        hi, lo = peak - slope * w, -peak
    else:
        hi, lo = peak, -peak - slope * w
    if hi < lo:
        hi = lo = 0.5 * (hi + lo)
    return lo, hi


@pytest.mark.parametrize("j", [0, 1, 2])
def test_motor_torque_limits_are_the_simulators(j):
    a = ACTS[j]
    ws = np.linspace(-3.0 * a.no_load_speed_rad_s, 3.0 * a.no_load_speed_rad_s, 601)
    lo, hi = motor_torque_limits(a, ws)
    for w, lo_i, hi_i in zip(ws, lo, hi, strict=True):
        assert (lo_i, hi_i) == pytest.approx(sim_drive_limits(a.peak_torque_nm, a.no_load_speed_rad_s, w))


def test_the_issues_figure_joint_1_at_3_rad_s():
    """Issue 13: the actuator model gives about 30 Nm at 3 rad/s on joint 1 (peak 120 at stall,
    0 at 4 rad/s); braking keeps the peak."""
    lo, hi = motor_torque_limits(ACTS[0], 3.0)
    assert float(hi) == pytest.approx(30.0) and float(lo) == pytest.approx(-120.0)
    lo, hi = motor_torque_limits(ACTS[0], -3.0)
    assert float(hi) == pytest.approx(120.0) and float(lo) == pytest.approx(-30.0)
    # the link torque the motor can still deliver there: 30 Nm less gear friction (1 Nm/(rad/s)
    # viscous, 2 Nm Coulomb) at a steady speed
    lo_u, hi_u = link_torque_interval(ACTS[0], 3.0, 0.0)
    assert float(hi_u) == pytest.approx(30.0 - 3.0 - 2.0)
    assert float(lo_u) == pytest.approx(-65.0)   # braking: the continuous torque binds


@pytest.mark.parametrize("j", [0, 1, 2])
def test_every_point_inside_the_interval_is_feasible_for_the_drive_and_the_edge_is_tight(j):
    """Sample (w, a) and link torques u in [lo, hi]: the motor torque that delivers u (gear
    friction with the simulator's smoothed Coulomb term, rotor inertia) is within the drive's
    limits; and the interval is at most twice the Coulomb friction (the margin it takes on both
    sides) short of the drive's edge: 0.5 Nm more is infeasible wherever the motor, not the
    continuous torque, binds."""
    a = ACTS[j]
    rng = np.random.default_rng(j)
    w = rng.uniform(-1.2, 1.2, 4000) * a.no_load_speed_rad_s
    acc = rng.uniform(-150.0, 150.0, 4000)
    lo, hi = link_torque_interval(a, w, acc)
    ok = lo <= hi
    assert ok.mean() > 0.95
    s = rng.uniform(0.0, 1.0, 4000)
    u = lo + s * (hi - lo)
    tau_m = motor_torque_needed(a, u, w, acc)
    m_lo, m_hi = motor_torque_limits(a, w)
    assert np.all((tau_m[ok] <= m_hi[ok] + 1e-9) & (tau_m[ok] >= m_lo[ok] - 1e-9))
    assert np.all(np.abs(u[ok]) <= a.continuous_torque_nm + 1e-9)
    # past the upper edge (where the motor, not the continuous torque, binds): infeasible
    motor_bound = hi < a.continuous_torque_nm - 1e-6
    beyond = hi + 2.0 * a.gear_coulomb_nm + 0.5
    tau_b = motor_torque_needed(a, beyond, w, acc)
    sel = ok & motor_bound & (np.abs(w) > 0.05)
    assert sel.sum() > 500
    assert np.all(tau_b[sel] > m_hi[sel])


def test_rows_margin_and_excess():
    a = ACTS[2]
    rows = envelope_rows(a)
    assert rows.shape == (6, 4)
    margin = envelope_rows(a, margin_nm=3.5)
    np.testing.assert_allclose(rows[:4, 3] - margin[:4, 3], 3.5)
    np.testing.assert_allclose(rows[4:, 3], margin[4:, 3])     # the continuous torque stays
    with pytest.raises(ValueError):
        envelope_rows(a, margin_nm=-1.0)
    qd = np.array([[3.0, -3.0, 5.0]])
    lo, hi = robot_torque_interval(REFERENCE_ROBOT, qd)
    # at the interval's edges the excess is 0; 1 Nm beyond it is 1 Nm
    np.testing.assert_allclose(envelope_excess(REFERENCE_ROBOT, hi, qd, np.zeros_like(qd)), 0.0, atol=1e-12)
    np.testing.assert_allclose(envelope_excess(REFERENCE_ROBOT, lo - 1.0, qd, np.zeros_like(qd)), 1.0, atol=1e-12)
    # joint 3 at its 5 rad/s cap: 70 * (1 - 5 / 6.5) Nm less 0.5 * 5 viscous and 1 Coulomb
    assert hi[0, 2] == pytest.approx(70.0 * (1 - 5.0 / 6.5) - 2.5 - 1.0)
    assert math.isclose(lo[0, 1], -(120.0 * (1 - 3.0 / 4.0) - 3.0 - 2.0))
