"""The marker node as a process (``python -m purpose_viz``): fed a tracker status and a planned
trajectory on its inputs, it publishes the arm, the ellipses and the plan as MarkerArrays and the
URDF on the latched /robot_description. One MarkerArray's raw CDR bytes are decoded with an
independent reader (rosbags); points are checked against the test's own eq. 1; malformed
statuses are skipped without killing it."""

from __future__ import annotations

import ast
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from purpose_robot.description import JOINT_NAMES, REFERENCE_ROBOT
from purpose_robot.urdf import urdf_text

DOMAIN_ID = 22
TIMEOUT_S = 30.0  # generous: start-up and discovery on a loaded 2-core machine
L = np.array([link.length_m for link in REFERENCE_ROBOT.links])
Q1 = [0.6, 0.9, 0.7]
Q2 = [1.4, 0.4, 1.1]


def joints_eq1(q):
    """Base, joints and EE of seed eq. (1), the test's own."""
    phi = np.cumsum(q)
    x = np.r_[0.0, np.cumsum(L * np.sin(phi))]
    y = np.r_[0.0, -np.cumsum(L * np.cos(phi))]
    return np.stack([x, y], axis=1)


def jacobian_fd(q, h=1e-6):
    cols = []
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        cols.append((joints_eq1(np.add(q, e))[-1] - joints_eq1(np.subtract(q, e))[-1]) / (2 * h))
    return np.stack(cols, axis=1)


def status_text(q):
    return json.dumps({"stamp_s": 1.0, "state": "idle", "measured": {"q_rad": list(q), "qd_rad_s": [0.0, 0.0, 0.0]}})


class Client:
    """A node in its own rclpy context on DOMAIN_ID: feeds the viz node and records its output."""

    def __init__(self):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String
        from trajectory_msgs.msg import JointTrajectory
        from visualization_msgs.msg import MarkerArray

        from purpose_viz.node import LATCHED_QOS, MARKER_QOS, PLANNED_QOS, STATUS_QOS, TRAJECTORY_QOS

        self.rclpy = rclpy
        self.String = String
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=DOMAIN_ID)
        self.node = rclpy.create_node("test_viz_client", context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.arm_raw: list[bytes] = []
        self.ellipses: list = []
        self.plans: list = []
        self.descriptions: list[str] = []
        self.planned: list = []
        self.node.create_subscription(JointState, "/purpose/planned_joint_states", self.planned.append, PLANNED_QOS)
        self.node.create_subscription(MarkerArray, "/purpose/markers/arm", self.arm_raw.append, MARKER_QOS, raw=True)
        self.node.create_subscription(MarkerArray, "/purpose/markers/ellipses", self.ellipses.append, MARKER_QOS)
        self.node.create_subscription(MarkerArray, "/purpose/markers/plan", self.plans.append, LATCHED_QOS)
        self.status_pub = self.node.create_publisher(String, "/tracker/status", STATUS_QOS)
        self.traj_pub = self.node.create_publisher(JointTrajectory, "/planner/trajectory", TRAJECTORY_QOS)
        self._latched = LATCHED_QOS

    def subscribe_description(self):
        from std_msgs.msg import String

        def on_description(m: String) -> None:
            self.descriptions.append(m.data)

        self.node.create_subscription(String, "/robot_description", on_description, self._latched)

    def spin_until(self, cond, proc, timeout_s=TIMEOUT_S, every=None):
        t0 = time.monotonic()
        while not cond():
            assert proc.poll() is None, f"purpose_viz died with {proc.returncode}"
            assert time.monotonic() - t0 < timeout_s, "timed out"
            if every is not None:
                every()
            self.executor.spin_once(timeout_sec=0.05)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.shutdown(context=self.ctx)


@pytest.fixture(scope="module")
def viz(tmp_path_factory):
    from purpose_ros import localhost

    log = tmp_path_factory.mktemp("viz") / "viz.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "purpose_viz"], env=localhost.child_env(DOMAIN_ID),
                                stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    client = Client()
    try:
        yield proc, client, log
    finally:
        client.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def decode_independently(raw: bytes):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY).deserialize_cdr(raw, "visualization_msgs/msg/MarkerArray")


def xy(points):
    return np.array([[p.x, p.y, p.z] for p in points])


@pytest.mark.graph
def test_arm_and_ellipses_follow_the_tracker_status(viz):
    proc, client, _ = viz
    client.spin_until(lambda: client.arm_raw, proc, every=lambda: client.status_pub.publish(
        client.String(data=status_text(Q1))))
    msg = decode_independently(client.arm_raw[-1])
    by_ns = {m.ns: m for m in msg.markers}
    assert set(by_ns) == {"arm_links", "arm_joints"}
    links, joints = by_ns["arm_links"], by_ns["arm_joints"]
    assert links.type == 4 and joints.type == 7  # LINE_STRIP, SPHERE_LIST
    assert links.header.frame_id == joints.header.frame_id == "world"
    for m in (links, joints):
        pts = xy(m.points)
        np.testing.assert_allclose(pts[:, :2], joints_eq1(Q1), atol=1e-12)
        assert np.all(pts[:, 2] == 0.0)
        assert m.color.a > 0 and m.scale.x > 0
        assert m.pose.orientation.w == 1.0

    client.spin_until(lambda: client.ellipses, proc)
    ell = {m.ns: m for m in client.ellipses[-1].markers}
    vel, force = ell["velocity_ellipse"], ell["force_ellipse"]
    assert vel.header.frame_id == force.header.frame_id == "world"
    assert vel.color.b > 0.5 > vel.color.r and force.color.r > 0.5 > force.color.b  # blue, red
    J = jacobian_fd(Q1)
    A = J @ J.T
    ee = joints_eq1(Q1)[-1]
    v = (xy(vel.points)[:, :2] - ee) / 0.25  # the default velocity scale, m per m/s
    f = (xy(force.points)[:, :2] - ee) / 0.05  # the default force scale, m per N
    np.testing.assert_allclose(np.einsum("ni,ij,nj->n", v, np.linalg.inv(A), v), 1.0, rtol=1e-6)
    np.testing.assert_allclose(np.einsum("ni,ij,nj->n", f, A, f), 1.0, rtol=1e-6)
    np.testing.assert_allclose(xy(vel.points)[0], xy(vel.points)[-1])  # closed


@pytest.mark.graph
def test_published_type_hashes_are_the_ones_the_bag_writer_declares(viz):
    """purpose_viz.bag declares rosbags' RIHS01 hashes for the topics it adds; ROS itself must agree
    (``ros2 bag play`` of such a bag publishes with them)."""
    from purpose_viz import bag as vbag

    proc, client, _ = viz
    client.spin_until(lambda: client.arm_raw, proc, every=lambda: client.status_pub.publish(
        client.String(data=status_text(Q1))))
    for topic, (msgtype, _) in vbag.ADDED_TYPES.items():
        client.spin_until(lambda t=topic: client.node.get_publishers_info_by_topic(t), proc)
        (info,) = client.node.get_publishers_info_by_topic(topic)
        assert info.topic_type == msgtype
        assert str(info.topic_type_hash) == vbag.TYPESTORE.hash_rihs01(msgtype), topic
        assert str(info.topic_type_hash).startswith("RIHS01_")


@pytest.mark.graph
def test_robot_description_is_latched(viz):
    proc, client, _ = viz
    client.spin_until(lambda: client.arm_raw, proc, every=lambda: client.status_pub.publish(
        client.String(data=status_text(Q1))))  # the node is up
    client.subscribe_description()  # a late subscriber
    client.spin_until(lambda: client.descriptions, proc)
    assert client.descriptions[0] == urdf_text(REFERENCE_ROBOT)


@pytest.mark.graph
def test_plan_markers_from_a_planned_trajectory(viz):
    from builtin_interfaces.msg import Duration
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    proc, client, _ = viz
    n = 101
    t = np.linspace(0.0, 1.0, n)
    q = np.stack([0.2 + 1.5 * t, 0.8 - 0.5 * t, 0.3 + 0.4 * t], axis=1)
    msg = JointTrajectory()
    msg.joint_names = list(JOINT_NAMES)
    for k in range(n):
        p = JointTrajectoryPoint()
        p.positions = q[k].tolist()
        p.velocities = [0.0, 0.0, 0.0]
        p.accelerations = [0.0, 0.0, 0.0]
        p.effort = [0.0, 0.0, 0.0]
        ns = round(t[k] * 1e9)
        p.time_from_start = Duration(sec=ns // 10**9, nanosec=ns % 10**9)
        msg.points.append(p)
    client.traj_pub.publish(msg)  # latched both ways: the node gets it whenever it matches
    client.spin_until(lambda: client.plans, proc)
    markers = client.plans[-1].markers
    assert markers[0].action == 3  # DELETEALL first: a shorter plan leaves no stale arms
    path = [m for m in markers if m.ns == "plan_path"]
    arms = [m for m in markers if m.ns == "plan_arms"]
    assert len(path) == 1 and len(arms) == 8  # plan_arm_poses default
    ee = np.array([joints_eq1(qk)[-1] for qk in q])
    np.testing.assert_allclose(xy(path[0].points)[:, :2], ee, atol=1e-12)  # 101 <= plan_path_points: all
    np.testing.assert_allclose(xy(arms[0].points)[:, :2], joints_eq1(q[0]), atol=1e-12)
    np.testing.assert_allclose(xy(arms[-1].points)[:, :2], joints_eq1(q[-1]), atol=1e-12)
    assert all(m.header.frame_id == "world" for m in markers)
    assert arms[0].color.a < 1.0  # lighter than the measured arm

    # another layout (positions only, joints in another order): read by the fallback, reordered;
    # then one with unknown joints: skipped, the plan markers stay
    other = JointTrajectory()
    other.joint_names = list(JOINT_NAMES[::-1])
    for k in range(0, n, 10):
        other.points.append(JointTrajectoryPoint(positions=q[k, ::-1].tolist(),
                                                 time_from_start=msg.points[k].time_from_start))
    before = len(client.plans)
    client.traj_pub.publish(other)
    client.spin_until(lambda: len(client.plans) > before, proc)
    path = [m for m in client.plans[-1].markers if m.ns == "plan_path"][0]
    np.testing.assert_allclose(xy(path.points)[:, :2], ee[::10], atol=1e-12)
    wrong = JointTrajectory(joint_names=["a", "b", "c"], points=other.points)
    client.traj_pub.publish(wrong)


@pytest.mark.graph
def test_the_tracker_reference_is_republished_as_planned_joint_states(viz):
    proc, client, _ = viz
    ref = {"q_rad": [0.3, -0.2, 0.1], "qd_rad_s": [1.0, 2.0, 3.0], "tau_ff_nm": [12.5, -4.0, 0.25]}
    text = json.dumps({"stamp_s": 12.345, "state": "executing", "reference": ref,
                       "measured": {"q_rad": Q1, "qd_rad_s": [0.0, 0.0, 0.0]}})
    client.planned.clear()
    client.spin_until(lambda: client.planned, proc, every=lambda: client.status_pub.publish(client.String(data=text)))
    m = client.planned[-1]
    assert list(m.name) == list(JOINT_NAMES)
    assert (list(m.position), list(m.velocity), list(m.effort)) == (ref["q_rad"], ref["qd_rad_s"], ref["tau_ff_nm"])
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == (12, 345_000_000)  # the state the tracker answered

    # statuses without a reference (idle, stamp_s 1.0) add none: every one received is the reference's
    def arm_at_q2():
        return bool(client.arm_raw) and np.allclose(
            xy(decode_independently(client.arm_raw[-1]).markers[0].points)[:, :2], joints_eq1(Q2), atol=1e-12)

    client.arm_raw.clear()
    client.spin_until(arm_at_q2, proc, every=lambda: client.status_pub.publish(client.String(data=status_text(Q2))))
    n = len(client.arm_raw)
    client.spin_until(lambda: len(client.arm_raw) > n + 3, proc)
    assert {(p.header.stamp.sec, p.header.stamp.nanosec) for p in client.planned} == {(12, 345_000_000)}
    # back at Q1, as the tests after this one expect
    client.arm_raw.clear()
    client.spin_until(lambda: bool(client.arm_raw) and np.allclose(
        xy(decode_independently(client.arm_raw[-1]).markers[0].points)[:, :2], joints_eq1(Q1), atol=1e-12),
        proc, every=lambda: client.status_pub.publish(client.String(data=status_text(Q1))))


@pytest.mark.graph
def test_malformed_statuses_are_skipped_and_counted(viz):
    proc, client, log = viz
    client.spin_until(lambda: client.arm_raw, proc, every=lambda: client.status_pub.publish(
        client.String(data=status_text(Q1))))  # matched: the bad ones below are delivered
    bad = ["not json", '{"measured": {"q_rad": [NaN, 0, 0]}}', '{"measured": {"q_rad": [0.1, 0.2]}}',
           '{"measured": {"q_rad": ["a", 0, 0]}}', "[" * 50000, '{"no": "measured"}']
    for text in bad:
        client.status_pub.publish(client.String(data=text))

    def moved():
        if not client.arm_raw:
            return False
        pts = xy(decode_independently(client.arm_raw[-1]).markers[0].points)[:, :2]
        return np.allclose(pts, joints_eq1(Q2), atol=1e-12)

    client.arm_raw.clear()
    client.spin_until(moved, proc, every=lambda: client.status_pub.publish(client.String(data=status_text(Q2))))
    assert proc.poll() is None
    text = log.read_text()
    assert "skipped bad input (status_bad, 1 so far)" in text
    assert "Traceback" not in text


@pytest.mark.graph
def test_stops_cleanly_on_sigint(viz):
    proc, _, log = viz
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=20) == 0
    counts = ast.literal_eval(log.read_text().split("stopping; inputs ")[-1].strip().splitlines()[0])
    assert counts["status_bad"] == 6 and counts["plan_ok"] == 2 and counts["plan_bad"] == 1  # the tests above
    assert counts["published"] > 0
