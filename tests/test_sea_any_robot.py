"""The SEA simulator for any robot from its URDF and actuator file (issue 15 item 4), ROS-free.

The 4-link planar arm and the 7-joint Panda (``purpose_robot/robots``): PyBullet loads the robot's
own URDF, one SEA per joint from its actuator file. Expected values come from the URDF dynamics
(adam-robotics, ``RobotModel.dynamics()``), independent of PyBullet's model of the same file.
"""

from __future__ import annotations

import numpy as np
import pybullet
import pytest

from purpose_robot.robot_files import shipped_robot
from sea_driver_sim.errors import InvalidCommand, InvalidReset, InvalidSimInput
from sea_driver_sim.sim import SeaArmSim, SimConfig

# Poses away from the joint limits (the Panda's joint 4 range excludes 0), payload 2 kg
POSES = {
    "planar4_arm": (0.6, 0.4, 0.3, 0.2),
    "panda": (0.3, -0.5, 0.2, -2.0, 0.1, 1.8, 0.5),
}
PAYLOAD_KG = 2.0
HOLD_S = 1.5
FORCE_HOLD_S = 2.5  # the force moves the weak PD's pose 0.06-0.09 rad: 1.5 s left 0.14 Nm of motion


@pytest.fixture(scope="module", params=sorted(POSES))
def robot(request):
    model = shipped_robot(request.param)
    return model, model.dynamics(), np.array(POSES[request.param])


def _hold(sim, dyn, q0, kp, kd, steps, payload_kg=PAYLOAD_KG):
    """Gravity compensation from the URDF dynamics plus a weak PD to q0, through the SEA torque loop."""
    for _ in range(steps):
        m = sim.measure()
        g = np.asarray(dyn.gravity(m.q_rad, payload_kg)).ravel()
        sim.step(g + kp * (q0 - m.q_rad) - kd * m.qd_rad_s)
    return sim.measure()


def _gains(model):
    """PD gains per joint from the joint's continuous torque u (Nm/rad, Nm s/rad): kp = u; kd =
    0.3 u on the strong joints (u > 50 Nm: 0.1 u left the Panda's joints 1 and 3 ringing at 0.5 Nm
    after 1.5 s), 0.1 u on the light ones (0.3 u, 11 Nm s/rad, made the 4-link arm's 36 Nm joints
    buzz, as damping above ~9 Nm s/rad does on the reference arm's joint 3: sea_driver_sim.watchdog)."""
    u = np.array(model.u_max_nm)
    return u, np.where(u > 50.0, 0.3, 0.1) * u


def test_sizes_and_joint_names_from_the_urdf(robot):
    model, _, q0 = robot
    n = model.n_joints
    with SeaArmSim(SimConfig(model=model, payload_kg=PAYLOAD_KG, q0_rad=tuple(q0))) as sim:
        assert sim.joint_names == model.joint_names
        assert sim.n_joints == n
        names = [pybullet.getJointInfo(sim._body, j, physicsClientId=sim._cid)[1].decode() for j in sim._joints]
        assert names == list(model.joint_names)
        sim.step(np.zeros(n))
        m = sim.measure()
        for arr in (m.q_rad, m.qd_rad_s, m.tau_nm, m.motor_q_rad, m.saturated, m.tau_ref_nm):
            assert arr.shape == (n,)
        assert m.ee_m.shape == (2 if model.planar is not None else 3,)
        with pytest.raises(InvalidCommand, match=f"{n} values"):
            sim.step([0.0] * 3)
        with pytest.raises(InvalidReset, match=f"{n} finite angles"):
            sim.reset((0.0, 0.0, 0.0))
        with pytest.raises(InvalidSimInput, match=f"{m.ee_m.shape[0]} finite numbers"):
            sim.set_external_force((1.0,) * (m.ee_m.shape[0] + 1))


def test_ee_is_the_urdf_fk_of_the_payload_frame(robot):
    """The reported EE (URDF dynamics' FK, base frame) is where PyBullet has the payload frame."""
    model, dyn, q0 = robot
    with SeaArmSim(SimConfig(model=model, payload_kg=PAYLOAD_KG, q0_rad=tuple(q0),
                             encoder_quantization=False)) as sim:
        for _ in range(20):
            sim.step(np.zeros(model.n_joints))
        m = sim.measure()
        world = np.array(pybullet.getLinkState(sim._body, sim._payload_link, computeForwardKinematics=True,
                                               physicsClientId=sim._cid)[4])
        base = sim._base_rotation.T @ world   # the bases sit at the world origin in both files
        np.testing.assert_allclose(m.ee_m, base[list(dyn.position_axes)], atol=1e-6)
        np.testing.assert_allclose(m.ee_m, np.asarray(dyn.fk(m.q_rad)).ravel(), atol=1e-12)


def test_holds_its_gravity_pose_with_the_torque_loop(robot):
    """Spring torques equal g(q) of the URDF dynamics with the arm at rest at its pose: the
    weak PD (1 Nm/rad per Nm of continuous torque) would leave a gravity mismatch of e Nm as
    an offset of e / kp rad, so the pose check is a check of the simulator's gravity too."""
    model, dyn, q0 = robot
    kp, kd = _gains(model)
    with SeaArmSim(SimConfig(model=model, payload_kg=PAYLOAD_KG, q0_rad=tuple(q0))) as sim:
        m = _hold(sim, dyn, q0, kp, kd, round(HOLD_S / 1e-3))
    g = np.asarray(dyn.gravity(m.q_rad, PAYLOAD_KG)).ravel()
    assert np.abs(g).max() > 5.0                        # a pose that loads the joints
    np.testing.assert_allclose(m.tau_nm, g, atol=0.3)   # measured (planar4, Panda): 0.017, 0.004 Nm
    np.testing.assert_allclose(m.q_rad, q0, atol=2e-3)  # measured: 4e-4, 1.5e-4 rad
    assert np.abs(m.qd_rad_s).max() < 0.02
    assert not m.saturated.any()


def test_an_external_force_in_the_base_frame_loads_the_joints_by_jt_f(robot):
    """A held EE force f (base frame): at rest the springs carry g(q) - J(q)^T f."""
    model, dyn, q0 = robot
    kp, kd = _gains(model)
    force = np.array([-4.0, -2.5]) if model.planar is not None else np.array([8.0, -5.0, 6.0])
    with SeaArmSim(SimConfig(model=model, payload_kg=PAYLOAD_KG, q0_rad=tuple(q0))) as sim:
        sim.set_external_force(force)
        m = _hold(sim, dyn, q0, kp, kd, round(FORCE_HOLD_S / 1e-3))
    g = np.asarray(dyn.gravity(m.q_rad, PAYLOAD_KG)).ravel()
    jt_f = np.asarray(dyn.jac(m.q_rad)).T @ force
    assert np.abs(jt_f).max() > 2.0
    np.testing.assert_allclose(m.tau_nm, g - jt_f, atol=0.3)   # measured: 0.016, 0.029 Nm
    assert np.abs(m.qd_rad_s).max() < 0.02


def test_a_payload_change_is_felt_as_its_weight(robot):
    """set_payload at run time: the held springs then carry g(q) with the new payload."""
    model, dyn, q0 = robot
    kp, kd = _gains(model)
    with SeaArmSim(SimConfig(model=model, payload_kg=0.0, q0_rad=tuple(q0))) as sim:
        sim.set_payload(PAYLOAD_KG + 1.5)
        m = _hold(sim, dyn, q0, kp, kd, round(HOLD_S / 1e-3), payload_kg=PAYLOAD_KG + 1.5)
    g = np.asarray(dyn.gravity(m.q_rad, PAYLOAD_KG + 1.5)).ravel()
    np.testing.assert_allclose(m.tau_nm, g, atol=0.3)
    np.testing.assert_allclose(m.q_rad, q0, atol=2e-3)


def test_each_joints_torque_loop_settles_on_the_blocked_output_bench(robot):
    """identify.step_response for any robot: a 10 Nm step on every joint's SEA (link clamped),
    with each joint's gains from the actuator file. Measured (2026-12-23): rise 6 / 9-11 ms,
    overshoot <= 1.1 %, settling (2 %) 9 / 17-20 ms, final error <= 0.013 Nm (planar4 / Panda)."""
    from sea_driver_sim import identify

    model, _, q0 = robot
    r = identify.step_response(SimConfig(model=model, locked_output=True, q0_rad=tuple(q0)))
    assert r.rise_time_s.shape == (model.n_joints,)
    assert np.all(r.rise_time_s < 0.02) and np.all(r.settling_time_s < 0.04)
    assert np.all(r.overshoot_pct < 5.0) and np.all(np.abs(r.final_error_nm) < 0.05)


# ---- the driver node with the Panda (one process; DDS domain of this file) ----

DOMAIN_ID = 124  # this file's own (tests/test_domain_ids.py checks that no other file uses it)


def _driver(*params: str):
    import subprocess
    import sys
    from pathlib import Path

    from purpose_ros.localhost import child_env

    args = [sys.executable, "-m", "sea_driver_sim", "--ros-args"]
    for p in params:
        args += ["-p", p]
    return subprocess.Popen(args, cwd=Path(__file__).resolve().parents[1], env=child_env(domain_id=DOMAIN_ID),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


@pytest.mark.graph
def test_driver_node_with_the_panda_publishes_its_seven_joints():
    import json
    import signal
    import time

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    from purpose_robot.robot_files import ROBOTS_DIR

    model = shipped_robot("panda")
    proc = _driver(f"robot_urdf:={ROBOTS_DIR / 'panda.urdf'}",
                   f"robot_actuators:={ROBOTS_DIR / 'panda.actuators.yaml'}", "payload_kg:=1.0")
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    try:
        node = rclpy.create_node("sea_any_robot_test", context=ctx)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
        states, diags = [], []
        node.create_subscription(JointState, "/joint_states", states.append, qos)
        node.create_subscription(String, "/sea/diagnostics", lambda m: diags.append(json.loads(m.data)), qos)
        deadline = time.monotonic() + 60.0
        while (len(states) < 200 or not diags) and time.monotonic() < deadline and proc.poll() is None:
            executor.spin_once(timeout_sec=0.05)
        assert proc.poll() is None, proc.communicate()[0]
        assert len(states) >= 200 and diags, f"{len(states)} states, {len(diags)} diagnostics in 60 s"
        last = states[-1]
        assert list(last.name) == list(model.joint_names)
        assert len(last.position) == len(last.velocity) == len(last.effort) == 7
        # the driver's default hold keeps the Panda where it started: 0 clipped into each URDF range
        q0 = np.clip(0.0, model.q_min_rad, model.q_max_rad)
        np.testing.assert_allclose(last.position, q0, atol=0.02)
        d = diags[-1]
        assert d["joint_names"] == list(model.joint_names) and d["mode"] == "hold"
        assert len(d["tau_measured_nm"]) == 7 and len(d["ee_m"]) == 3
    finally:
        rclpy.shutdown(context=ctx)
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=15)
            except Exception:
                proc.kill()
                proc.wait()


@pytest.mark.graph
def test_driver_node_refuses_half_a_robot_and_a_bad_file(tmp_path):
    from purpose_robot.robot_files import ROBOTS_DIR

    proc = _driver(f"robot_urdf:={ROBOTS_DIR / 'panda.urdf'}")
    out = proc.communicate(timeout=60)[0]
    assert proc.returncode == 2, out
    assert "robot_urdf and robot_actuators go together" in out and "Traceback" not in out
    bad = tmp_path / "bad.actuators.yaml"
    bad.write_text((ROBOTS_DIR / "panda.actuators.yaml").read_text().replace("spring_stiffness_nm_rad",
                                                                            "spring_stiffness_nm_deg", 1))
    proc = _driver(f"robot_urdf:={ROBOTS_DIR / 'panda.urdf'}", f"robot_actuators:={bad}")
    out = proc.communicate(timeout=60)[0]
    assert proc.returncode == 2, out
    assert "give it in nm_rad" in out and "Traceback" not in out
    proc = _driver(f"robot_urdf:={ROBOTS_DIR / 'panda.urdf'}",
                   f"robot_actuators:={ROBOTS_DIR / 'panda.actuators.yaml'}", "initial_q_rad:=[0.1, 0.2, 0.3]")
    out = proc.communicate(timeout=60)[0]
    assert proc.returncode == 2, out
    assert "initial_q_rad has 3 values" in out and "7 joints" in out and "Traceback" not in out


@pytest.mark.graph
def test_driver_and_tracker_nodes_with_the_four_link_arm_execute_a_trajectory():
    """Both nodes started with the 4-link arm's files (sim clock, lockstep): a quintic move from
    the driver's start (hanging, 0) to (0.6, 0.4, 0.3, 0.2) rad with the URDF inverse dynamics as
    feedforward, published on /planner/trajectory with the URDF's joint names, is executed and held;
    the driver's /joint_states end within 1e-3 rad of the final pose (~30 s at load ~7, mostly the
    two nodes' start-up and the lockstep pace)."""
    import json
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    import rclpy
    from builtin_interfaces.msg import Duration
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from purpose_robot.robot_files import ROBOTS_DIR
    from purpose_ros.localhost import child_env

    model = shipped_robot("planar4_arm")
    files = [f"robot_urdf:={ROBOTS_DIR / 'planar4_arm.urdf'}",
             f"robot_actuators:={ROBOTS_DIR / 'planar4_arm.actuators.yaml'}"]
    # 1 kg: without a payload the default weights (joint 3's 1e5 / 1e2 on the light joints 3-4) are
    # too stiff for the 4-link arm's 0.6 kg last link: measured at 0 kg, joint 4 oscillated,
    # saturated at its 36 Nm and ended 0.16 rad short
    driver = _driver(*files, "clock_mode:=sim", "lockstep:=true", "payload_kg:=1.0")
    args = [sys.executable, "-m", "purpose_control", "--ros-args", "-p", "use_sim_time:=true",
            "-p", "payload_kg:=1.0", "-p", "stale_state_timeout_s:=5.0"]
    for f in files:
        args += ["-p", f]
    tracker = subprocess.Popen(args, cwd=Path(__file__).resolve().parents[1], env=child_env(domain_id=DOMAIN_ID),
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    # the move, its feedforward from the URDF dynamics
    qf = np.array([0.6, 0.4, 0.3, 0.2])
    T, n = 1.0, 1001
    t = np.linspace(0.0, T, n)
    s = t / T
    q = np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, qf)
    qd = np.outer((30 * s**2 - 60 * s**3 + 30 * s**4) / T, qf)
    qdd = np.outer((60 * s - 180 * s**2 + 120 * s**3) / T**2, qf)
    dyn = model.dynamics()
    u = np.array([dyn.tau(q[i], qd[i], qdd[i], 1.0) for i in range(n)])
    msg = JointTrajectory()
    msg.joint_names = list(model.joint_names)
    for i in range(n):
        p = JointTrajectoryPoint(positions=q[i].tolist(), velocities=qd[i].tolist(), accelerations=qdd[i].tolist(),
                                 effort=u[i].tolist())
        ns = int(round(t[i] * 1e9))
        p.time_from_start = Duration(sec=ns // 10**9, nanosec=ns % 10**9)
        msg.points.append(p)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    try:
        node = rclpy.create_node("sea_any_robot_graph", context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
        traj_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.TRANSIENT_LOCAL)
        states, statuses = [], []
        node.create_subscription(JointState, "/joint_states", lambda m: states.append(m), qos)
        node.create_subscription(String, "/tracker/status", lambda m: statuses.append(json.loads(m.data)), 10)
        pub = node.create_publisher(JointTrajectory, "/planner/trajectory", traj_qos)

        def spin_until(cond, timeout_s, what):
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                ex.spin_once(timeout_sec=0.05)
                for proc, name in ((driver, "driver"), (tracker, "tracker")):
                    assert proc.poll() is None, f"{name} exited: {proc.communicate()[0]}"
                if cond():
                    return
            raise AssertionError(f"no {what} within {timeout_s} s (last status: {statuses[-1:]})")

        spin_until(lambda: len(states) > 50 and any(st.get("state") == "idle" for st in statuses), 60.0,
                   "states and an idle tracker")
        pub.publish(msg)
        spin_until(lambda: any(st.get("state") == "holding" for st in statuses), 120.0, "finished trajectory")
        t_hold = states[-1].header.stamp.sec + 1e-9 * states[-1].header.stamp.nanosec
        spin_until(lambda: states[-1].header.stamp.sec + 1e-9 * states[-1].header.stamp.nanosec > t_hold + 0.3,
                   60.0, "0.3 s of hold")
        last = states[-1]
        assert list(last.name) == list(model.joint_names)
        np.testing.assert_allclose(last.position, qf, atol=1e-3)   # measured 2.6e-5 rad (2026-12-23)
        done = [st for st in statuses if st.get("state") == "holding"][-1]
        assert done["counters"]["accepted"] == 1 and done["counters"]["rejected"] == 0
    finally:
        rclpy.shutdown(context=ctx)
        for proc in (tracker, driver):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=15)
                except Exception:
                    proc.kill()
                    proc.wait()
