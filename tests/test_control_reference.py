"""Reference construction, interpolation and validation: each bad case with its named reason."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest

from purpose_control import errors
from purpose_control.evaluation import quintic_reference
from purpose_control.reference import (
    JointTrajectoryLike,
    Reference,
    TrajectoryPoint,
    ValidationOptions,
    validate_reference,
)
from purpose_robot.description import REFERENCE_ROBOT, Robot


@dataclass
class Duration:  # builtin_interfaces/Duration look-alike
    sec: int
    nanosec: int


def traj_from(ref: Reference, names: tuple[str, ...] = ("joint1", "joint2", "joint3"),
              order: list[int] | None = None) -> JointTrajectoryLike:
    order = order if order is not None else [0, 1, 2]
    pts = []
    for i, t in enumerate(ref.t_s):
        sec = int(t)
        pts.append(TrajectoryPoint(ref.q[i, order].tolist(), ref.qd[i, order].tolist(),
                                   ref.qdd[i, order].tolist(), ref.u_ff[i, order].tolist(),
                                   Duration(sec, int(round((t - sec) * 1e9)))))
    return JointTrajectoryLike(joint_names=names, points=pts)


@pytest.fixture(scope="module")
def ref() -> Reference:
    return quintic_reference(np.array([1.5, 1.0, 0.8]), 1.5, 6.0)


def test_from_joint_trajectory_reorders_columns_by_name(ref: Reference) -> None:
    msg = traj_from(ref, names=("joint3", "joint1", "joint2"), order=[2, 0, 1])
    back = Reference.from_joint_trajectory(msg)
    np.testing.assert_allclose(back.t_s, ref.t_s, atol=1e-9)
    for name in ("q", "qd", "qdd", "u_ff"):
        np.testing.assert_allclose(getattr(back, name), getattr(ref, name), atol=1e-12)


def test_from_dense_matches_plan_dense_layout() -> None:
    t = np.linspace(2.0, 3.0, 11)  # a plan starting at t0 = 2 s is shifted to 0
    z = np.zeros((11, 3))
    r = Reference.from_dense({"t": t, "q": z, "qd": z, "qdd": z, "u": z + 1.0}, payload_kg=6.0)
    assert r.t_s[0] == 0.0 and abs(r.duration_s - 1.0) < 1e-12 and r.payload_kg == 6.0
    with pytest.raises(errors.MalformedTrajectory, match="lacks field"):
        Reference.from_dense({"t": t, "q": z})


def test_linear_interpolation_between_points_and_clamping() -> None:
    t = np.array([0.0, 0.001, 0.002])
    q = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [3.0, 2.0, 1.0]])
    z = np.zeros((3, 3))
    r = Reference(t_s=t, q=q, qd=z, qdd=z, u_ff=q * 10.0)
    qq, _, _, uu = r.sample(0.00025)
    np.testing.assert_allclose(qq, [0.25, 0.5, 0.75])
    np.testing.assert_allclose(uu, [2.5, 5.0, 7.5])
    np.testing.assert_allclose(r.sample(0.0015)[0], [2.0, 2.0, 2.0])
    np.testing.assert_allclose(r.sample(-1.0)[0], q[0])
    np.testing.assert_allclose(r.sample(9.0)[0], q[-1])


def test_resample_keeps_the_end_point(ref: Reference) -> None:
    coarse = Reference(t_s=ref.t_s[::7], q=ref.q[::7], qd=ref.qd[::7], qdd=ref.qdd[::7], u_ff=ref.u_ff[::7])
    fine = coarse.resample(1e-3)
    assert fine.t_s[-1] == pytest.approx(coarse.t_s[-1])
    assert np.all(np.diff(fine.t_s) > 0) and np.diff(fine.t_s).max() <= 1e-3 + 1e-12
    # 1 ms linear interpolation of a smooth 1.5 s quintic stays within 1e-6 rad of the exact path:
    # compare the midpoints with the same quintic sampled every 0.5 ms
    half = quintic_reference(np.array([1.5, 1.0, 0.8]), 1.5, 6.0, dt_s=5e-4)
    mid = np.array([ref.sample(t)[0] for t in half.t_s[1::2]])
    err = np.abs(mid - half.q[1::2]).max()
    assert 1e-9 < err < 1e-6


def test_valid_reference_passes(ref: Reference) -> None:
    # inside every limit of the description, checked here directly (it touches the lower bound of
    # joints 2 and 3 at rest, and peaks at 54.7 Nm on joint 1)
    lim = REFERENCE_ROBOT.limits
    assert np.all(ref.q >= np.array(lim.q_min_rad)) and np.all(ref.q <= np.array(lim.q_max_rad))
    assert np.all(np.abs(ref.qd) <= np.array(lim.qd_max_rad_s))
    assert np.all(np.abs(ref.u_ff) <= np.array(lim.u_max_nm))
    assert np.all(np.diff(ref.t_s) > 0.0) and ref.t_s[0] == 0.0 and np.all(ref.q[0] == 0.0)
    validate_reference(ref, q_now_rad=np.zeros(3))  # raises on a violation
    # it passes on its values, not because nothing is looked at: a joint-1 torque limit just below
    # its peak (limit + the 0.5 Nm tolerance 0.1 Nm short of it) rejects it, 0.1 Nm above admits it
    peak = float(np.abs(ref.u_ff[:, 0]).max())
    tol = ValidationOptions().torque_tolerance_nm

    def with_u1_max(u1: float) -> Robot:
        return replace(REFERENCE_ROBOT, limits=replace(lim, u_max_nm=(u1, *lim.u_max_nm[1:])))

    validate_reference(ref, robot=with_u1_max(peak - tol + 0.1), q_now_rad=np.zeros(3))
    with pytest.raises(errors.TorqueLimitViolation, match="joint1 torque"):
        validate_reference(ref, robot=with_u1_max(peak - tol - 0.1), q_now_rad=np.zeros(3))


def test_joint_names_must_match(ref: Reference) -> None:
    for names in (("joint1", "joint2", "elbow"), ("joint1", "joint1", "joint2"), ("joint1", "joint2")):
        with pytest.raises(errors.JointNameMismatch, match="joint_names") as exc:
            Reference.from_joint_trajectory(traj_from(ref, names=names))
        assert exc.value.code == "joint_names"


def test_malformed_point_lengths_and_too_few_points(ref: Reference) -> None:
    msg = traj_from(ref)
    bad = list(msg.points)
    bad[3] = replace(bad[3], effort=[1.0, 2.0])
    with pytest.raises(errors.MalformedTrajectory, match="point 3: effort has 2 values"):
        Reference.from_joint_trajectory(replace(msg, points=bad))
    with pytest.raises(errors.MalformedTrajectory, match="at least 2 points"):
        Reference.from_joint_trajectory(replace(msg, points=bad[:1]))
    empty_acc = [replace(p, accelerations=[]) for p in msg.points]
    assert np.all(Reference.from_joint_trajectory(replace(msg, points=empty_acc)).qdd == 0.0)


@pytest.mark.parametrize("case, exc, code, text", [
    ("time_repeat", errors.NonIncreasingTime, "time_not_increasing", "not strictly increasing at point 11"),
    ("time_negative", errors.NonIncreasingTime, "time_not_increasing", "negative"),
    ("nan_position", errors.NonFiniteValue, "non_finite", "q has a non-finite value at point 5"),
    ("inf_effort", errors.NonFiniteValue, "non_finite", "u_ff has a non-finite value"),
    ("below_range", errors.PositionLimitViolation, "position_limit", "joint2 position"),
    ("above_range", errors.PositionLimitViolation, "position_limit", "joint3 position"),
    ("too_fast", errors.SpeedLimitViolation, "speed_limit", "joint1 speed"),
    ("too_strong", errors.TorqueLimitViolation, "torque_limit", "joint3 torque"),
    ("far_start", errors.StartMismatch, "start_mismatch", "away from the measured joint1"),
])
def test_validation_rejects_each_bad_case_with_its_reason(ref: Reference, case: str, exc: type,
                                                          code: str, text: str) -> None:
    t, q, qd, u = ref.t_s.copy(), ref.q.copy(), ref.qd.copy(), ref.u_ff.copy()
    q_now = np.zeros(3)
    if case == "time_repeat":
        t[11] = t[10]
    elif case == "time_negative":
        t = t - 0.5
    elif case == "nan_position":
        q[5, 1] = np.nan
    elif case == "inf_effort":
        u[7, 0] = np.inf
    elif case == "below_range":
        q[100, 1] = -0.02  # joint2 range starts at 0, tolerance 0.01
    elif case == "above_range":
        q[200, 2] = np.pi + 0.02
    elif case == "too_fast":
        qd[300, 0] = 3.06  # cap 3 rad/s + 0.05 tolerance
    elif case == "too_strong":
        u[400, 2] = -36.6  # 36 Nm + 0.5 tolerance
    elif case == "far_start":
        q_now = np.array([0.06, 0.0, 0.0])  # start tolerance 0.05 rad
    bad = Reference(t_s=t, q=q, qd=qd, qdd=ref.qdd, u_ff=u)
    with pytest.raises(exc, match=text) as info:
        validate_reference(bad, q_now_rad=q_now)
    assert info.value.code == code
    assert isinstance(info.value, errors.TrajectoryRejected)


def test_tolerances_admit_small_overshoot(ref: Reference) -> None:
    q = ref.q.copy()
    q[100, 1] = -0.005  # a collocation polynomial dipping 5 mrad below the bound
    qd = ref.qd.copy()
    qd[10, 2] = 5.02
    validate_reference(Reference(t_s=ref.t_s, q=q, qd=qd, qdd=ref.qdd, u_ff=ref.u_ff), q_now_rad=np.zeros(3))
    with pytest.raises(errors.PositionLimitViolation):
        validate_reference(Reference(t_s=ref.t_s, q=q, qd=qd, qdd=ref.qdd, u_ff=ref.u_ff),
                           options=ValidationOptions(position_tolerance_rad=0.001))
