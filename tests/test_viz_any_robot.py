"""The markers for any robot from its URDF (issue 15, item 4): the Panda (spatial, 7 joints) and the
4-link planar arm drawn from their own kinematics, checked against kinematics computed here by an
independent route (adam-robotics' forward kinematics of each link frame, the robot's URDF
dynamics' EE and Jacobian); the marker node started with a robot's files; a bag recorded with
the Panda given its markers and rendered."""

from __future__ import annotations

import ast
import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pytest

from purpose_robot.robot_files import ROBOTS_DIR, shipped_robot
from purpose_viz import markers, spec

DOMAIN_ID = 190  # this file's own node process (tests/test_domain_ids.py checks no other file uses it)
PARAM_DOMAIN_ID = 191  # this file's in-process node contexts
TIMEOUT_S = 30.0
BIG = 1e6  # max_axis_m that never caps


@pytest.fixture(scope="module")
def panda() -> Any:
    return shipped_robot("panda")


@pytest.fixture(scope="module")
def planar4() -> Any:
    return shipped_robot("planar4_arm")


def link_frames_adam(model: Any) -> ca.Function:
    """q -> (3, n + 1): the origins of every moving joint's child link and of the payload frame,
    in the base frame, from adam-robotics' forward kinematics (not the chain walk the markers use)."""
    import xml.etree.ElementTree as ET

    from adam.casadi import KinDynComputations

    text = model.rooted_at_base()
    root = ET.fromstring(text)
    child = {j.get("name"): j.find("child").get("link") for j in root.findall("joint")}
    frames = [child[j] for j in model.joint_names] + [model.payload_frame]
    kin = KinDynComputations(text, list(model.joint_names))
    q = ca.SX.sym("q", model.n_joints)
    return ca.Function("frames", [q], [ca.horzcat(*[kin.forward_kinematics(f, ca.SX.eye(4), q)[:3, 3]
                                                    for f in frames])])


@pytest.fixture(scope="module")
def panda_reference(panda: Any) -> tuple[ca.Function, Any]:
    return link_frames_adam(panda), panda.dynamics()


def random_q(model: Any, k: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(model.q_min_rad, model.q_max_rad, size=(k, model.n_joints))


def test_panda_arm_markers_are_its_link_frames_and_its_ee(panda: Any, panda_reference: Any) -> None:
    frames, dyn = panda_reference
    robot = markers.viz_robot(panda)
    assert markers.dims(robot) == 3 and robot.n_joints == 7
    for q in random_q(panda, 6, seed=1):
        links, joints = spec.arm_specs(q, robot=robot)
        assert (links.ns, links.type, joints.ns, joints.type) == ("arm_links", spec.LINE_STRIP, "arm_joints",
                                                                  spec.SPHERE_LIST)
        pts = links.points
        assert pts.shape == (9, 3)  # the base's origin, 7 joints, the flange
        np.testing.assert_array_equal(pts[0], np.zeros(3))
        np.testing.assert_allclose(pts[1:], np.asarray(frames(q)).T, atol=1e-9)
        np.testing.assert_allclose(pts[-1], np.asarray(dyn.fk(q)).ravel(), atol=1e-9)  # the model's EE
        np.testing.assert_array_equal(joints.points, pts)
    # the ready pose reaches forward and up: the flange is well above the base
    assert markers.arm_points(np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]), robot)[-1][2] > 0.3


def test_panda_ellipsoids_are_the_svd_of_its_3xn_position_jacobian(panda: Any, panda_reference: Any) -> None:
    _, dyn = panda_reference
    robot = markers.viz_robot(panda)
    sv, sf = 0.25, 0.05
    style = spec.Style(velocity_scale_m_per_mps=sv, force_scale_m_per_n=sf, max_axis_m=BIG, ellipse_points=40)
    for q in random_q(panda, 5, seed=2):
        J = np.asarray(dyn.jac(q))
        assert J.shape == (3, 7)
        np.testing.assert_allclose(markers.position_jacobian(q, robot), J, atol=1e-9)
        U, S, _ = np.linalg.svd(J)
        vel, force = markers.ellipses(q, robot, max_axis_m=BIG)
        np.testing.assert_allclose(vel.semi_axes, S, rtol=1e-9)
        np.testing.assert_allclose(force.semi_axes, 1.0 / S, rtol=1e-9)
        np.testing.assert_allclose(np.abs(np.sum(vel.directions * U, axis=0)), 1.0, atol=1e-9)  # same axes
        ee = np.asarray(dyn.fk(q)).ravel()
        specs = spec.ellipse_specs(q, style, robot)
        assert [(s.ns, s.id) for s in specs] == [("velocity_ellipse", i) for i in range(3)] + [
            ("force_ellipse", i) for i in range(3)]
        A = J @ J.T
        for s in specs:
            assert s.type == spec.LINE_STRIP and s.points.shape == (41, 3)
            np.testing.assert_array_equal(s.points[0], s.points[-1])  # closed
            scale, M = (sv, np.linalg.inv(A)) if s.ns == "velocity_ellipse" else (sf, A)
            x = (s.points - ee) / scale
            np.testing.assert_allclose(np.einsum("ni,ij,nj->n", x, M, x), 1.0, rtol=1e-7)  # on eq. 2 / eq. 3
            # a principal section: in the plane of two of U's columns, through both semi-axes' ends
            i, j = ((0, 1), (0, 2), (1, 2))[s.id]
            normal = U[:, 3 - i - j]
            assert np.max(np.abs(x @ normal)) < 1e-9
            axes = S if s.ns == "velocity_ellipse" else 1.0 / S
            assert np.max(np.linalg.norm(x, axis=1)) == pytest.approx(max(axes[i], axes[j]), rel=1e-2)


def test_panda_plan_path_and_arms_are_its_forward_kinematics(panda: Any, panda_reference: Any) -> None:
    frames, dyn = panda_reference
    robot = markers.viz_robot(panda)
    t = np.linspace(0.0, 2.0, 41)
    q0, q1 = random_q(panda, 2, seed=3)
    q = q0 + np.outer(t / 2.0, q1 - q0)
    d = markers.plan_drawing(t, q, robot, arm_poses=5, path_points=400)
    assert d.ee_path_m.shape == (41, 3) and d.arms_m.shape == (5, 9, 3)
    np.testing.assert_allclose(d.ee_path_m, np.asarray(dyn.fk.map(41)(q.T)).T, atol=1e-9)
    for k, tk in enumerate(d.arm_times_s):
        i = int(np.flatnonzero(t == tk)[0])
        np.testing.assert_allclose(d.arms_m[k, 1:], np.asarray(frames(q[i])).T, atol=1e-9)
    with pytest.raises(markers.InvalidPose, match=r"\(41, 7\) \(the robot has 7 joints\)"):
        markers.plan_drawing(t, q[:, :3], robot)


def test_planar4_markers_are_its_planar_kinematics(planar4: Any) -> None:
    frames, dyn = link_frames_adam(planar4), planar4.dynamics()
    robot = markers.viz_robot(planar4)
    assert markers.dims(robot) == 2 and robot.n_joints == 4
    for q in random_q(planar4, 6, seed=4):
        pts = spec.arm_specs(q, robot=robot)[0].points
        assert pts.shape == (5, 2)  # base, joints 2-4, EE
        ref = np.asarray(frames(q)).T  # joint 1's origin is the base's
        np.testing.assert_allclose(ref[:, 2], 0.0, atol=1e-12)  # the arm's plane
        np.testing.assert_allclose(pts[1:], ref[1:, :2], atol=1e-9)
        np.testing.assert_allclose(pts[-1], np.asarray(dyn.fk(q)).ravel(), atol=1e-9)
        J = np.asarray(dyn.jac(q))
        assert J.shape == (2, 4)
        U, S, _ = np.linalg.svd(J)
        vel, force = markers.ellipses(q, robot, max_axis_m=BIG)
        np.testing.assert_allclose(vel.semi_axes, S, rtol=1e-9)
        np.testing.assert_allclose(force.semi_axes, 1.0 / S, rtol=1e-9)
        specs = spec.ellipse_specs(q, robot=robot)
        assert [(s.ns, s.id, s.points.shape[1]) for s in specs] == [("velocity_ellipse", 0, 2),
                                                                     ("force_ellipse", 0, 2)]


def test_a_status_of_the_wrong_joint_count_is_refused_with_the_robots_count(planar4: Any, panda: Any) -> None:
    r4 = markers.viz_robot(planar4)
    four = json.dumps({"measured": {"q_rad": [0.1, 0.2, 0.3, 0.4]}})
    three = json.dumps({"measured": {"q_rad": [0.1, 0.2, 0.3]}})
    assert markers.measured_q_from_status(four, r4).tolist() == [0.1, 0.2, 0.3, 0.4]
    with pytest.raises(markers.InvalidPose, match="has 3 values, the robot has 4 joints"):
        markers.measured_q_from_status(three, r4)
    with pytest.raises(markers.InvalidPose, match="has 4 values, the robot has 3 joints"):
        markers.measured_q_from_status(four)  # the reference arm
    with pytest.raises(markers.InvalidPose, match=r"shape \(7,\) \(the robot has 7 joints\)"):
        markers.arm_points(np.zeros(3), markers.viz_robot(panda))


# ---- the node -----------------------------------------------------------------------------


@pytest.fixture
def context():
    import rclpy
    from rclpy.context import Context

    ctxs = []

    def make(*overrides: str):
        ctx = Context()
        rclpy.init(args=["--ros-args"] + [x for o in overrides for x in ("-p", o)], context=ctx,
                   domain_id=PARAM_DOMAIN_ID)
        ctxs.append(ctx)
        return ctx

    yield make
    for ctx in ctxs:
        rclpy.shutdown(context=ctx)


def test_a_bad_robot_parameter_refuses_the_node_with_the_loaders_message(context, tmp_path: Path) -> None:
    from purpose_ros.params import InvalidParameter
    from purpose_viz.node import VizNode

    urdf, act = ROBOTS_DIR / "planar4_arm.urdf", ROBOTS_DIR / "planar4_arm.actuators.yaml"
    with pytest.raises(InvalidParameter, match="go together"):
        VizNode(context=context(f"robot_urdf:={urdf}"))
    with pytest.raises(InvalidParameter, match="URDF file not found"):
        VizNode(context=context(f"robot_urdf:={tmp_path / 'none.urdf'}", f"robot_actuators:={act}"))
    wrong = tmp_path / "wrong.actuators.yaml"
    wrong.write_text(act.read_text().replace("joint4:", "joint9:"))
    with pytest.raises(InvalidParameter, match="joint 'joint9' is not in"):
        VizNode(context=context(f"robot_urdf:={urdf}", f"robot_actuators:={wrong}"))
    node = VizNode(context=context(f"robot_urdf:={urdf}", f"robot_actuators:={act}"))
    try:
        assert node.robot.n_joints == 4 and node.joint_names == ("joint1", "joint2", "joint3", "joint4")
    finally:
        node.destroy_node()


def test_the_node_main_exits_2_on_a_bad_robot_file(tmp_path: Path) -> None:
    from purpose_ros import localhost

    proc = subprocess.run([sys.executable, "-m", "purpose_viz", "--ros-args", "-p",
                           f"robot_urdf:={tmp_path / 'none.urdf'}", "-p",
                           f"robot_actuators:={ROBOTS_DIR / 'panda.actuators.yaml'}"],
                          env=localhost.child_env(PARAM_DOMAIN_ID), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "purpose_viz: invalid parameter: URDF file not found" in proc.stderr and "Traceback" not in proc.stderr


def _status(q: list[float]) -> str:
    return json.dumps({"stamp_s": 1.0, "state": "idle", "measured": {"q_rad": q, "qd_rad_s": [0.0] * len(q)}})


@pytest.mark.graph
def test_the_node_draws_the_planar4_arm_and_counts_a_three_joint_status(tmp_path: Path, planar4: Any) -> None:
    import rclpy
    from builtin_interfaces.msg import Duration
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    from visualization_msgs.msg import MarkerArray

    from purpose_ros import localhost
    from purpose_viz.node import LATCHED_QOS, MARKER_QOS, STATUS_QOS, TRAJECTORY_QOS

    log = tmp_path / "viz.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "purpose_viz", "--ros-args",
                                 "-p", f"robot_urdf:={planar4.urdf_path}",
                                 "-p", f"robot_actuators:={planar4.actuators_path}"],
                                env=localhost.child_env(DOMAIN_ID), stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    node = rclpy.create_node("test_viz_any_robot", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    arms: list[Any] = []
    ellipses: list[Any] = []
    plans: list[Any] = []
    descriptions: list[str] = []
    node.create_subscription(MarkerArray, "/purpose/markers/arm", arms.append, MARKER_QOS)
    node.create_subscription(MarkerArray, "/purpose/markers/ellipses", ellipses.append, MARKER_QOS)
    node.create_subscription(MarkerArray, "/purpose/markers/plan", plans.append, LATCHED_QOS)
    node.create_subscription(String, "/robot_description", lambda m: descriptions.append(m.data), LATCHED_QOS)
    status_pub = node.create_publisher(String, "/tracker/status", STATUS_QOS)
    traj_pub = node.create_publisher(JointTrajectory, "/planner/trajectory", TRAJECTORY_QOS)

    def spin_until(cond, every=None) -> None:
        t0 = time.monotonic()
        while not cond():
            assert proc.poll() is None, f"purpose_viz died with {proc.returncode}: {log.read_text()[-2000:]}"
            assert time.monotonic() - t0 < TIMEOUT_S, "timed out"
            if every is not None:
                every()
            ex.spin_once(timeout_sec=0.05)

    robot = markers.viz_robot(planar4)
    q4 = [0.5, 0.4, -0.3, 0.8]
    try:
        spin_until(lambda: arms and ellipses and descriptions,
                   every=lambda: status_pub.publish(String(data=_status(q4))))
        assert descriptions[0] == planar4.rooted_at_base()  # the robot's own URDF, rooted at its base
        by_ns = {m.ns: m for m in arms[-1].markers}
        pts = np.array([[p.x, p.y, p.z] for p in by_ns["arm_links"].points])
        np.testing.assert_allclose(pts[:, :2], markers.arm_points(q4, robot), atol=1e-12)
        assert pts.shape == (5, 3) and np.all(pts[:, 2] == 0.0)
        ee = np.asarray(planar4.dynamics().fk(q4)).ravel()
        np.testing.assert_allclose(pts[-1, :2], ee, atol=1e-9)
        assert {m.ns for m in ellipses[-1].markers} == {"velocity_ellipse", "force_ellipse"}

        # a 3-joint status (the reference arm's) is refused and counted; the arm stays at q4
        for _ in range(3):
            status_pub.publish(String(data=_status([0.1, 0.2, 0.3])))
        # a plan of the robot's 4 joints is drawn
        n = 21
        msg = JointTrajectory(joint_names=list(planar4.joint_names))
        for k in range(n):
            ns = k * 50_000_000
            msg.points.append(JointTrajectoryPoint(positions=[0.05 * k, 0.3, -0.2, 0.1], velocities=[0.0] * 4,
                                                   accelerations=[0.0] * 4, effort=[0.0] * 4,
                                                   time_from_start=Duration(sec=ns // 10**9, nanosec=ns % 10**9)))
        traj_pub.publish(msg)
        spin_until(lambda: plans and "status_bad, 1 so far" in log.read_text())
        path = [m for m in plans[-1].markers if m.ns == "plan_path"][0]
        ee_path = np.asarray(planar4.dynamics().fk.map(n)(np.array([list(p.positions) for p in msg.points]).T)).T
        np.testing.assert_allclose(np.array([[p.x, p.y] for p in path.points]), ee_path, atol=1e-9)
        assert "has 3 values, the robot has 4 joints" in log.read_text()
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=ctx)
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            assert proc.wait(timeout=20) == 0
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            raise
    counts = ast.literal_eval(log.read_text().split("stopping; inputs ")[-1].strip().splitlines()[0])
    assert counts["status_bad"] == 3 and counts["plan_ok"] == 1 and counts["status_ok"] >= 1


# ---- a bag recorded with the Panda --------------------------------------------------------

PANDA_Q0 = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
PANDA_Q1 = np.array([0.6, -0.3, 0.3, -1.8, 0.4, 1.9, 0.2])


def write_panda_bag(path: Path, names: list[str], states_s: float = 0.4) -> np.ndarray:
    """A short recording: a plan and 1 kHz joint states of a 7-joint arm named ``names``; returns q (k, 7)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    JS, H, Time = T["sensor_msgs/msg/JointState"], T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    JT, JTP, Dur = (T["trajectory_msgs/msg/JointTrajectory"], T["trajectory_msgs/msg/JointTrajectoryPoint"],
                    T["builtin_interfaces/msg/Duration"])
    t0 = 1_800_000_000_000_000_000
    k = int(states_s * 1000)
    q = PANDA_Q0 + np.outer(np.linspace(0.0, 1.0, k), PANDA_Q1 - PANDA_Q0)
    w = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    w.open()
    cs = w.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=ts)
    ct = w.add_connection("/planner/trajectory", "trajectory_msgs/msg/JointTrajectory", typestore=ts)
    pts = [JTP(positions=q[i], velocities=np.zeros(7), accelerations=np.zeros(7), effort=np.zeros(7),
               time_from_start=Dur(sec=0, nanosec=i * 1_000_000)) for i in range(0, k, 10)]
    w.write(ct, t0, ts.serialize_cdr(JT(header=H(stamp=Time(sec=0, nanosec=0), frame_id=""), joint_names=names,
                                        points=pts), "trajectory_msgs/msg/JointTrajectory"))
    for i in range(k):
        stamp = t0 + i * 1_000_000
        msg = JS(header=H(stamp=Time(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id=""), name=names,
                 position=q[i], velocity=np.zeros(7), effort=np.zeros(7))
        w.write(cs, stamp + 100_000, ts.serialize_cdr(msg, "sensor_msgs/msg/JointState"))
    w.close()
    return q


def test_a_panda_bag_gets_the_pandas_markers_and_renders_side_on(tmp_path: Path, panda: Any,
                                                                 panda_reference: Any) -> None:
    from rosbags.highlevel import AnyReader

    from purpose_viz import bag as vbag
    from purpose_viz import render

    _, dyn = panda_reference
    src, dst = tmp_path / "src", tmp_path / "dst"
    q = write_panda_bag(src, list(panda.joint_names))
    s = vbag.add_markers(src, dst)  # the robot found from the bag's joint names
    assert s["robot"] == "panda" and s["joint_names"] == list(panda.joint_names)
    assert s["added"][spec.TOPIC_ARM] >= 10 and s["added"][spec.TOPIC_PLAN] == 1 and not any(s["skipped"].values())
    checked = 0
    with AnyReader([dst]) as r:
        for conn, _, raw in r.messages():
            msg = r.deserialize(raw, conn.msgtype)
            if conn.topic == spec.TOPIC_DESCRIPTION:
                assert msg.data == panda.rooted_at_base()
            elif conn.topic == spec.TOPIC_ARM:
                links = next(m for m in msg.markers if m.ns == "arm_links")
                i = round((links.header.stamp.sec * 10**9 + links.header.stamp.nanosec - 1_800_000_000_000_000_000)
                          / 1e6)  # the joint state drawn
                pts = np.array([[p.x, p.y, p.z] for p in links.points])
                np.testing.assert_allclose(pts[-1], np.asarray(dyn.fk(q[i])).ravel(), atol=1e-9)
                checked += 1
            elif conn.topic == spec.TOPIC_ELLIPSES:
                assert sorted((m.ns, m.id) for m in msg.markers) == sorted(
                    [(ns, i) for ns in ("velocity_ellipse", "force_ellipse") for i in range(3)])
    assert checked == s["added"][spec.TOPIC_ARM]
    out = tmp_path / "panda.png"
    info = render.render(dst, out, title="Panda (purpose_viz markers)")
    assert info["view"] == "xz" and info["n_arm"] == 2 and info["n_ellipses"] == 6 and out.stat().st_size > 10_000


def test_a_bag_of_unknown_joints_is_refused_unless_its_robot_is_named(tmp_path: Path, panda: Any) -> None:
    from purpose_viz import bag as vbag

    src = tmp_path / "src"
    write_panda_bag(src, [f"j{i}" for i in range(7)], states_s=0.05)
    with pytest.raises(vbag.BagError, match=r"not a shipped robot's .*--robot and --actuators"):
        vbag.add_markers(src, tmp_path / "a")
    assert not (tmp_path / "a").exists()
    # named: the Panda's joints are not in it, every state is skipped, nothing crashes
    assert vbag.main([str(src), str(tmp_path / "b"), "--robot-name", "panda", "--json"]) == 0
    assert vbag.main([str(src), str(tmp_path / "c"), "--robot-name", "panda", "--robot", "x.urdf"]) == 2
    assert vbag.main([str(src), str(tmp_path / "d"), "--robot", str(ROBOTS_DIR / "panda.urdf")]) == 2


def test_analyze_bag_adds_the_runs_robots_markers(tmp_path: Path, panda: Any) -> None:
    """``analyze_bag.py BAG --robot-name panda --add-markers DST`` draws the Panda (it refused
    any robot but the reference arm)."""
    from purpose_tools import analyze_bag

    src, dst = tmp_path / "src", tmp_path / "dst"
    write_panda_bag(src, list(panda.joint_names), states_s=0.05)
    code = analyze_bag.main([str(src), "--no-report", "--robot-name", "panda", "--add-markers", str(dst)])
    assert code == 0 and (dst / "metadata.yaml").exists()
    from rosbags.highlevel import AnyReader

    with AnyReader([dst]) as r:
        msgs = [(c.topic, r.deserialize(raw, c.msgtype)) for c, _, raw in r.messages()
                if c.topic in (spec.TOPIC_DESCRIPTION, spec.TOPIC_ARM)]
    assert [m.data for t, m in msgs if t == spec.TOPIC_DESCRIPTION] == [panda.rooted_at_base()]
    assert sum(t == spec.TOPIC_ARM for t, _ in msgs) >= 1
