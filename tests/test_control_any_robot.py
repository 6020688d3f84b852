"""The tracker core for any robot from its URDF (issue 15 item 4), ROS-free.

The 4-link planar arm and the 7-joint Panda: a quintic rest-to-rest joint move made here, its
feedforward the inverse dynamics of the robot's URDF dynamics (``RobotModel.dynamics()``), the
TV-LQR gains from the same model (``UrdfArm``), tracked in closed loop on the SEA simulator
loading the robot's URDF (``SeaArmSim(SimConfig(model=...))``) with the designed one-tick
command delay. The reference arm's closed-loop tests (``test_control_closed_loop.py``) are
unchanged.

The gains are computed with ``method="reference"`` (numpy Riccati, CasADi VM linearisation):
the same arithmetic as the compiled default to round-off (``test_control_tvlqr_fast.py``; a URDF
robot's linearisation is uncompiled on both paths since 2026-12-24: ``test_tvlqr_any_robot.py``).
"""

from __future__ import annotations

import numpy as np
import pytest

from purpose_control import errors, evaluation
from purpose_control.reference import Reference, UrdfArm, validate_reference
from purpose_control.tracker import TrackerOptions, prepare
from purpose_control.tvlqr import LqrOptions, compute_gains, linearize
from purpose_robot.robot_files import shipped_robot
from sea_driver_sim.sim import SeaArmSim, SimConfig

PAYLOAD_KG = 1.0
DURATION_S = 1.5
# rest-to-rest moves inside the URDF ranges (the Panda's joint 4 range excludes 0)
MOVES = {
    "planar4_arm": (np.array([0.3, 0.2, 0.2, 0.1]), np.array([1.2, 0.6, 0.4, 0.3])),
    "panda": (np.array([0.0, -0.5, 0.0, -2.0, 0.0, 1.6, 0.5]),
              np.array([0.5, -0.1, -0.3, -1.5, 0.4, 1.3, 1.0])),
}
# Tolerances, with what was measured (2026-12-23, load ~7): final joint error 4.9e-5 / 6.6e-5 rad,
# largest tracking error 1.1e-3 / 3.5e-3 rad, final EE error 1.3e-5 / 3.2e-5 m (planar4 / Panda).
FINAL_Q_TOL_RAD = 1e-3
MAX_Q_TOL_RAD = 0.01
FINAL_EE_TOL_M = 1e-3


@pytest.fixture(scope="module", params=sorted(MOVES))
def case(request):
    model = shipped_robot(request.param)
    return model, UrdfArm(model), *MOVES[request.param]


def _quintic(model, q0, qf, duration_s=DURATION_S, dt_s=1e-3, payload_kg=PAYLOAD_KG) -> Reference:
    """q(t) = q0 + (qf - q0) (10 s^3 - 15 s^4 + 6 s^5), its derivatives, u_ff = M qdd + C qd + g
    of the URDF dynamics."""
    n = int(round(duration_s / dt_s)) + 1
    t = np.linspace(0.0, duration_s, n)
    s = t / duration_s
    dq = qf - q0
    q = q0 + np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, dq)
    qd = np.outer((30 * s**2 - 60 * s**3 + 30 * s**4) / duration_s, dq)
    qdd = np.outer((60 * s - 180 * s**2 + 120 * s**3) / duration_s**2, dq)
    dyn = model.dynamics()
    u = np.array([dyn.tau(q[i], qd[i], qdd[i], payload_kg) for i in range(n)])
    return Reference(t_s=t, q=q, qd=qd, qdd=qdd, u_ff=u, payload_kg=payload_kg, source="quintic")


def _options(arm: UrdfArm) -> TrackerOptions:
    n = arm.n_joints
    # the reference arm's weights: 2e5 / 2e2 on the two strong joints, 1e5 / 1e2 on the others
    qp = tuple([2e5] * 2 + [1e5] * (n - 2))
    qv = tuple([2e2] * 2 + [1e2] * (n - 2))
    return TrackerOptions(payload_kg=PAYLOAD_KG, robot=arm,
                          lqr=LqrOptions(q_position=qp, q_velocity=qv, r_torque=(1.0,) * n))


def test_linearisation_is_the_urdf_dynamics_jacobian(case):
    """A_c, B_c of the tracker's model equal central differences of the URDF forward dynamics."""
    model, arm, q0, qf = case
    n = model.n_joints
    rng = np.random.default_rng(3)
    q = q0 + 0.3 * (qf - q0)
    qd = rng.uniform(-0.5, 0.5, n)
    u = np.asarray(model.dynamics().gravity(q, PAYLOAD_KG)).ravel() + rng.uniform(-2, 2, n)
    A, B = linearize(q[None], qd[None], u[None], PAYLOAD_KG, arm)
    assert A.shape == (1, 2 * n, 2 * n) and B.shape == (1, 2 * n, n)
    dyn = model.dynamics()

    def f(x, uu):
        return np.r_[x[n:], dyn.qdd(x[:n], x[n:], uu, PAYLOAD_KG)]

    x = np.r_[q, qd]
    h = 1e-6
    A_fd = np.column_stack([(f(x + h * e, u) - f(x - h * e, u)) / (2 * h) for e in np.eye(2 * n)])
    B_fd = np.column_stack([(f(x, u + h * e) - f(x, u - h * e)) / (2 * h) for e in np.eye(n)])
    scale = np.abs(A_fd).max()
    np.testing.assert_allclose(A[0], A_fd, atol=1e-5 * scale)
    np.testing.assert_allclose(B[0], B_fd, atol=1e-5 * np.abs(B_fd).max())


def test_validation_is_sized_and_named_from_the_urdf(case):
    model, arm, q0, qf = case
    ref = _quintic(model, q0, qf)
    validate_reference(ref, arm)
    with pytest.raises(errors.MalformedTrajectory, match=f"3 joints, the robot {model.n_joints}"):
        validate_reference(Reference(t_s=ref.t_s, q=ref.q[:, :3], qd=ref.qd[:, :3], qdd=ref.qdd[:, :3],
                                     u_ff=ref.u_ff[:, :3]), arm)
    q_bad = ref.q.copy()
    j = model.n_joints - 1
    q_bad[500:, j] = model.q_max_rad[j] + 0.1
    with pytest.raises(errors.PositionLimitViolation, match=model.joint_names[j]):
        validate_reference(Reference(t_s=ref.t_s, q=q_bad, qd=ref.qd, qdd=ref.qdd, u_ff=ref.u_ff), arm)


def test_closed_loop_on_the_sea_simulator_reaches_the_final_state(case):
    model, arm, q0, qf = case
    ref = _quintic(model, q0, qf)
    options = _options(arm)
    gains = compute_gains(ref.resample(options.lqr.dt_s), PAYLOAD_KG, options.lqr, arm, method="reference")
    prepared = prepare(ref, options, q_now_rad=q0, gains=gains)
    with SeaArmSim(SimConfig(model=model, payload_kg=PAYLOAD_KG, q0_rad=tuple(q0))) as sim:
        result = evaluation.run(sim, prepared, options, hold_s=0.5)
    assert result.q.shape[1] == model.n_joints
    assert result.saturated_ticks == 0
    assert np.abs(result.final_q_err_rad).max() < FINAL_Q_TOL_RAD, result.final_q_err_rad
    assert result.max_q_err_rad.max() < MAX_Q_TOL_RAD, result.max_q_err_rad
    assert result.final_ee_err_m < FINAL_EE_TOL_M
    assert np.abs(result.qd[-1]).max() < 0.01   # at rest at the end of the hold
    # the move is real: the EE travelled far compared with the tolerance
    dyn = model.dynamics()
    travel = np.linalg.norm(np.asarray(dyn.fk(qf)).ravel() - np.asarray(dyn.fk(q0)).ravel())
    assert travel > 0.1


def test_tracker_node_options_for_a_robot_from_its_files():
    """The tracker node's robot parameters (ROS-free: the options it builds): the weights sized
    to the robot from the reference defaults, one value for all, or a refusal naming the count."""
    from dataclasses import replace

    from purpose_control.node import TrackerParameters, tracker_options, tracker_robot
    from purpose_robot.robot_files import ROBOTS_DIR
    from purpose_ros.params import InvalidParameter

    p = replace(TrackerParameters(), robot_urdf=str(ROBOTS_DIR / "planar4_arm.urdf"),
                robot_actuators=str(ROBOTS_DIR / "planar4_arm.actuators.yaml"))
    robot = tracker_robot(p)
    assert isinstance(robot, UrdfArm) and robot.joint_names == ("joint1", "joint2", "joint3", "joint4")
    options = tracker_options(p, robot)
    assert options.robot is robot
    # 65 / 65 / 36 / 36 Nm joints: joint 1's weights times (u_max_j / 65 Nm)^1.17 (1e5 at 36 Nm)
    np.testing.assert_allclose(options.lqr.q_position, (2e5, 2e5, 1e5, 1e5), rtol=1e-12)
    np.testing.assert_allclose(options.lqr.q_velocity, (2e2, 2e2, 1e2, 1e2), rtol=1e-12)
    assert options.lqr.r_torque == (1.0,) * 4
    assert tracker_options(replace(p, r_torque=(2.0,)), robot).lqr.r_torque == (2.0,) * 4
    # n values, one per joint (the 0 kg setting of docs/robot_model.md: joint 4 softer)
    given = tracker_options(replace(p, q_position=(2e5, 2e5, 1e5, 1e4)), robot)
    assert given.lqr.q_position == (2e5, 2e5, 1e5, 1e4)
    with pytest.raises(InvalidParameter, match="q_position needs 4 values"):
        tracker_options(replace(p, q_position=(1.0, 2.0)), robot)
    with pytest.raises(InvalidParameter, match="q_velocity needs 4 values"):
        tracker_options(replace(p, q_velocity=(1.0, 2.0, 3.0)), robot)   # the reference's count
    panda = replace(p, robot_urdf=str(ROBOTS_DIR / "panda.urdf"),
                    robot_actuators=str(ROBOTS_DIR / "panda.actuators.yaml"))
    qp = tracker_options(panda, tracker_robot(panda)).lqr.q_position   # 87 Nm joints 1-4, 12 Nm wrist
    np.testing.assert_allclose(qp, [2e5 * (87 / 65) ** 1.1731] * 4 + [2e5 * (12 / 65) ** 1.1731] * 3, rtol=1e-3)
    # the reference arm's shipped files keep its tuned weights
    ref_files = replace(p, robot_urdf=str(ROBOTS_DIR / "reference_arm.urdf"),
                        robot_actuators=str(ROBOTS_DIR / "reference_arm.actuators.yaml"))
    assert tracker_options(ref_files, tracker_robot(ref_files)).lqr.q_position == (2e5, 2e5, 1e5)
    with pytest.raises(InvalidParameter, match="go together"):
        tracker_robot(replace(p, robot_actuators=""))
    reference = tracker_options(TrackerParameters(), tracker_robot(TrackerParameters()))
    assert reference.lqr.q_position == (2e5, 2e5, 1e5) and not isinstance(reference.robot, UrdfArm)


def _worker_caches(options: TrackerOptions) -> dict[str, object]:
    """In the gain worker: what its caches hold, asked so that only a hit is an answer (lru caches
    show no keys): each is asked for the run's robot's function and must not miss."""
    from purpose_control import gain_worker, tvlqr
    from purpose_robot.model import arm_model

    robot = options.robot
    before = {f.__name__: f.cache_info() for f in (tvlqr.linearization_function, tvlqr.fast_linearization_function,
                                                  tvlqr.riccati_chunk_function, arm_model)}
    tvlqr.linearization_function(robot)
    tvlqr.fast_linearization_function(robot)
    o = options.lqr
    tvlqr.riccati_chunk_function(tuple(float(v) for v in np.diag(o.Q)), tuple(float(v) for v in np.diag(o.R)),
                                 tvlqr.riccati_chunk_steps(2 * robot.n_joints))
    after = {f.__name__: f.cache_info() for f in (tvlqr.linearization_function, tvlqr.fast_linearization_function,
                                                 tvlqr.riccati_chunk_function)}
    kept = gain_worker.worker_robot(robot)
    return {"size": {k: v.currsize for k, v in before.items()},
            "missed": {k: after[k].misses - before[k].misses for k in after},
            "robot_kept_with_dynamics": kept is not robot and "dynamics" in vars(kept)}


def test_gain_worker_warms_up_the_runs_robot_and_nothing_else():
    """The gain worker as the node starts it (spawned, ``init_worker``), warmed up with the 4-link
    arm's options (1 kg): its caches hold that robot's linearisation, its compiled Riccati chunk
    (8 states, its weights) and its dynamics, one entry each, and nothing of the reference arm's
    hand model; a first segment prepared after it has the reference method's gains to 1e-10."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from purpose_control import gain_worker
    from purpose_ros import trajectory_cdr

    arm = UrdfArm(shipped_robot("planar4_arm"))
    options = _options(arm)   # the node's default weights for this arm (test_tracker_node_options_...)
    q0, qf = MOVES["planar4_arm"]
    ref = evaluation.quintic_reference(q0 + 0.1 * (qf - q0), 0.3, PAYLOAD_KG, q_start_rad=q0, robot=arm)
    raw = trajectory_cdr.encode(0, "", arm.joint_names, ref.t_s, ref.q, ref.qd, ref.qdd, ref.u_ff)
    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                             initializer=gain_worker.init_worker) as pool:
        assert pool.submit(gain_worker.warm_up, options).result(timeout=120) > 0.0
        caches = pool.submit(_worker_caches, options).result(timeout=60)
        prepared = pool.submit(gain_worker.prepare_message, raw, options, 7, None).result(timeout=60)
    assert caches["size"] == {"linearization_function": 1, "fast_linearization_function": 1,
                              "riccati_chunk_function": 1, "arm_model": 0}, caches
    assert caches["missed"] == {"linearization_function": 0, "fast_linearization_function": 0,
                                "riccati_chunk_function": 0}, caches
    assert caches["robot_kept_with_dynamics"]
    assert not isinstance(prepared, gain_worker.Rejection), prepared
    assert prepared.traj_id == 7
    expected = compute_gains(ref.resample(options.lqr.dt_s), PAYLOAD_KG, options.lqr, arm, method="reference")
    assert prepared.gains.n_steps == expected.n_steps == 300
    scale = np.abs(expected.k_lqr).max()
    np.testing.assert_allclose(prepared.gains.k_lqr, expected.k_lqr, rtol=0.0, atol=1e-10 * scale)
    np.testing.assert_allclose(prepared.gains.k_hold_lqr, expected.k_hold_lqr, rtol=0.0, atol=1e-10 * scale)


def test_gain_worker_warm_up_survives_a_start_pose_beyond_the_continuous_torques():
    """The Panda with 20 kg at its start pose needs 17.4 Nm on its 12 Nm joint 6: a trajectory at
    rest there is rejected as it should be, and the warm-up (which prepares exactly that one) still
    builds the robot's functions instead of failing the worker."""
    from purpose_control import gain_worker

    arm = UrdfArm(shipped_robot("panda"))
    options = TrackerOptions(payload_kg=20.0, robot=arm,
                             lqr=LqrOptions(q_position=(1e5,) * 7, q_velocity=(1e2,) * 7, r_torque=(1.0,) * 7))
    rejected = gain_worker.prepare_message(gain_worker.warm_up_message(options), options, 1, None)
    assert isinstance(rejected, gain_worker.Rejection) and rejected.code == "torque_limit", rejected
    assert gain_worker.warm_up(options) > 0.0
