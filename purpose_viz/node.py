"""The marker node: the arm, its velocity and force ellipses and the plan, as RViz/Foxglove markers.

Topics (docs/visualization.md):

- ``/tracker/status`` (sub, ``std_msgs/String`` JSON ``tracker_status``, 50 Hz): the measured pose,
  ``measured.q_rad``. The node never reads the 1 kHz ``/joint_states``: it adds no reader to the
  1 kHz loop's writers.
- ``/planner/trajectory`` (sub, ``trajectory_msgs/JointTrajectory``, reliable, transient local,
  one message per accepted plan or re-planned segment): the plan's 1 ms samples, read raw and
  decoded with numpy (:mod:`purpose_ros.trajectory_cdr`). ``/planner/result`` carries only the
  plan's metrics, no knots (``planning_result.schema.json``), so the plan is read here.
- ``/purpose/markers/arm`` (pub, ``visualization_msgs/MarkerArray``, ``rate_hz``): the measured
  arm, links as a LINE_STRIP (ns ``arm_links``) and joints as a SPHERE_LIST (ns ``arm_joints``).
- ``/purpose/markers/ellipses`` (pub, MarkerArray, ``rate_hz``): the velocity (blue, ns
  ``velocity_ellipse``) and force (red, ns ``force_ellipse``) ellipses at the EE, LINE_STRIPs.
- ``/purpose/markers/plan`` (pub, MarkerArray, transient local, on every new plan): a DELETEALL,
  then the planned EE path (LINE_STRIP, ns ``plan_path``) and the plan's arm at ``plan_arm_poses``
  times (lighter LINE_STRIPs, ns ``plan_arms``).
- ``/purpose/planned_joint_states`` (pub, ``sensor_msgs/JointState``, on every status with a
  ``reference``): the plan the tracker follows (position, velocity, effort = feedforward torque),
  stamped with the status' ``stamp_s``: numbers a plot panel draws against ``/joint_states``.
- ``/robot_description`` (pub, ``std_msgs/String``, transient local): the robot's URDF, once at
  start: the file ``robot_urdf`` names rooted at its base frame (:func:`viz_robot_of`), or the
  reference arm's (:func:`purpose_robot.urdf.urdf_text`).

The robot: ``robot_urdf`` + ``robot_actuators`` (the planner's and the tracker's parameters, the
same loader and InvalidParameter messages; both empty: the reference arm). Joint counts, joint
names and the kinematics are the robot's (:mod:`purpose_viz.markers`): a planar arm is drawn in
x-y (z = 0), a spatial arm (the Panda) in 3-D with ellipsoids as three rings each.

Every marker is in frame ``world``, the robot's base frame (the reference arm: the URDF's
``base`` link, the arm in x-y, q = 0 hanging along -y, gravity along -y). Malformed input (not
JSON, NaN, wrong sizes such as a 3-joint status for a 4-joint robot, an irregular trajectory) is
counted, logged (the first, then every ``LOG_EVERY``-th) and skipped.

Start with ``python -m purpose_viz [--ros-args -p rate_hz:=30.0 ...]``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from purpose_ros import localhost, parent_watch
from purpose_ros.params import (
    DEFAULT_LOG_LEVEL,
    InvalidParameter,
    Param,
    apply_log_level,
    build,
    declare_all,
    log_level_param,
    options_of,
    refuse_start,
    robot_parameters,
    watch_live,
)
from purpose_viz import markers, spec

localhost.configure()  # before rclpy: this process's DDS stays on loopback (keeps ROS_DOMAIN_ID)

import rclpy  # noqa: E402
from geometry_msgs.msg import Point  # noqa: E402
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import ColorRGBA, String  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402
from visualization_msgs.msg import Marker, MarkerArray  # noqa: E402

from purpose_robot.description import REFERENCE_ROBOT  # noqa: E402
from purpose_robot.urdf import urdf_text  # noqa: E402
from purpose_ros import trajectory_cdr  # noqa: E402

LOG = logging.getLogger("purpose_viz")

FRAME_ID = spec.FRAME_ID
TOPIC_ARM = spec.TOPIC_ARM
TOPIC_ELLIPSES = spec.TOPIC_ELLIPSES
TOPIC_PLAN = spec.TOPIC_PLAN
TOPIC_DESCRIPTION = spec.TOPIC_DESCRIPTION
TOPIC_STATUS = "/tracker/status"
TOPIC_TRAJECTORY = "/planner/trajectory"
TOPIC_PLANNED_STATES = spec.TOPIC_PLANNED_STATES
LOG_EVERY = 100  # a kind of bad input is logged the first time, then every LOG_EVERY-th time

PARAMETERS: tuple[Param, ...] = (
    Param("rate_hz", 30.0, "rate of the arm and ellipse markers (Hz; the measured pose arrives at the "
          "tracker's status rate, 50 Hz)", low=0.1, high=100.0, read_only=False),
    Param("velocity_scale_m_per_mps", markers.DEFAULT_VELOCITY_SCALE_M_PER_MPS,
          "drawn length of the velocity ellipse per m/s of EE speed at |qd| = 1 rad/s (m per m/s)",
          low=0.0, high=10.0, read_only=False),
    Param("force_scale_m_per_n", markers.DEFAULT_FORCE_SCALE_M_PER_N,
          "drawn length of the force ellipse per N of EE force at |tau| = 1 Nm (m per N)", low=0.0, high=10.0,
          read_only=False),
    Param("max_axis_m", markers.DEFAULT_MAX_AXIS_M,
          "longest drawn semi-axis of either ellipse (m; the force ellipse is unbounded at a singularity)",
          low=0.01, high=10.0, read_only=False),
    Param("ellipse_points", markers.DEFAULT_ELLIPSE_POINTS, "vertices of each ellipse polyline", low=8, high=1024,
          read_only=False),
    Param("plan_arm_poses", 8, "the plan's arm drawn at this many times, evenly spread (0: none)", low=0, high=200,
          read_only=False),
    Param("plan_path_points", 400, "most vertices of the planned EE path polyline", low=2, high=20000,
          read_only=False),
    Param("line_width_m", spec.DEFAULT_LINE_WIDTH_M, "width of the arm's links and the ellipses (m)",
          low=0.0005, high=0.2, read_only=False),
    Param("robot_urdf", "",
          "the robot's URDF file (with robot_actuators; '' = the reference arm): the arm drawn, its joint "
          "count and names, its URDF on /robot_description; a spatial arm in 3-D with ellipsoids"),
    Param("robot_actuators", "", "the robot's actuator file (YAML; with robot_urdf; '' = the reference arm)"),
    log_level_param(),
)


@options_of(PARAMETERS)
@dataclass(frozen=True)
class VizParameters:
    """The marker node's parameters as it reads them (one field per row of ``PARAMETERS``; all live)."""

    rate_hz: float = 30.0
    velocity_scale_m_per_mps: float = 0.25
    force_scale_m_per_n: float = 0.05
    max_axis_m: float = 1.0
    ellipse_points: int = 64
    plan_arm_poses: int = 8
    plan_path_points: int = 400
    line_width_m: float = 0.01
    robot_urdf: str = ""
    robot_actuators: str = ""
    log_level: str = "info"


# The tracker's status and the planner's trajectory use these QoS (purpose_control/node.py).
STATUS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
TRAJECTORY_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Live markers: the newest matters; reliable so a recorder keeps every one.
MARKER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5, reliability=ReliabilityPolicy.RELIABLE)
PLANNED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)

def _color(rgba: tuple[float, float, float, float]) -> ColorRGBA:
    return ColorRGBA(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _points(pts: np.ndarray) -> list[Point]:
    if pts.shape[1] == 2:
        return [Point(x=x, y=y) for x, y in pts.tolist()]  # z = 0
    return [Point(x=x, y=y, z=z) for x, y, z in pts.tolist()]


def viz_robot_of(p: VizParameters) -> tuple[markers.VizRobot, str]:
    """The robot drawn and the URDF published: the reference arm (both robot parameters empty)
    or the robot of the two files and its URDF rooted at its base frame (``RobotModel.rooted_at_base``:
    the fixed links above the base dropped, so the URDF's root is the markers' ``world``, as the
    reference arm's generated URDF is rooted at its ``base``).

    Raises:
        InvalidParameter: only one given, or a file the robot loader refuses (its message)."""
    model = robot_parameters(p.robot_urdf, p.robot_actuators)
    if model is None:
        return REFERENCE_ROBOT, urdf_text(REFERENCE_ROBOT)
    return markers.viz_robot(model), model.rooted_at_base()


class VizNode(Node):
    """Publishes the markers; all geometry comes from :mod:`purpose_viz.markers`."""

    def __init__(self, context: Any = None) -> None:
        super().__init__("purpose_viz", context=context)
        self.p = build(VizParameters, declare_all(self, PARAMETERS), PARAMETERS)
        if self.p.log_level != DEFAULT_LOG_LEVEL:
            apply_log_level(self, self.p.log_level, LOG)
        self.robot, description = viz_robot_of(self.p)
        self.joint_names = tuple(self.robot.joint_names)
        self.style = self._style()
        self.counts = {"status_ok": 0, "status_bad": 0, "status_no_measurement": 0,
                       "plan_ok": 0, "plan_bad": 0, "published": 0}
        self.q: np.ndarray | None = None
        # the last markers built and the pose they show: an unchanged pose is re-stamped, not rebuilt
        self._built: tuple[bytes, MarkerArray, MarkerArray] | None = None
        self.pub_arm = self.create_publisher(MarkerArray, TOPIC_ARM, MARKER_QOS)
        self.pub_ellipses = self.create_publisher(MarkerArray, TOPIC_ELLIPSES, MARKER_QOS)
        self.pub_plan = self.create_publisher(MarkerArray, TOPIC_PLAN, LATCHED_QOS)
        self.pub_planned = self.create_publisher(JointState, TOPIC_PLANNED_STATES, PLANNED_QOS)
        self.pub_description = self.create_publisher(String, TOPIC_DESCRIPTION, LATCHED_QOS)
        self.pub_description.publish(String(data=description))
        self.create_subscription(String, TOPIC_STATUS, self._on_status, STATUS_QOS)
        self.create_subscription(JointTrajectory, TOPIC_TRAJECTORY, self._on_trajectory,  # type: ignore[arg-type]
                                 TRAJECTORY_QOS, raw=True)
        self.timer = self.create_timer(1.0 / self.p.rate_hz, self._on_timer)
        # ros2 param set: every parameter takes effect at once (_apply_live)
        watch_live(self, PARAMETERS, VizParameters, lambda: self.p, self._apply_live)
        LOG.info("publishing %s and %s at %.1f Hz, %s on each plan, %s (frame %r); robot %s (%d joints, %d-D)",
                 TOPIC_ARM, TOPIC_ELLIPSES, self.p.rate_hz, TOPIC_PLAN, TOPIC_DESCRIPTION, FRAME_ID,
                 self.p.robot_urdf or "the reference arm", self.robot.n_joints, markers.dims(self.robot))

    def _apply_live(self, old: VizParameters, new: VizParameters) -> None:
        """A live set accepted: the rate from the next period, the drawing from the next markers
        (the next plan for the plan's markers)."""
        self.p = new
        if new.rate_hz != old.rate_hz:
            self.timer.timer_period_ns = round(1e9 / new.rate_hz)
        self.style = self._style()
        self._built = None  # rebuilt with the new style at the next period
        if new.log_level != old.log_level:
            apply_log_level(self, new.log_level, LOG)
        LOG.info("parameters set live: %s", {k: v for k, v in vars(new).items() if vars(old)[k] != v})

    # ---- inputs -------------------------------------------------------------------------

    def _bad(self, kind: str, why: str) -> None:
        self.counts[kind] += 1
        n = self.counts[kind]
        if n == 1 or n % LOG_EVERY == 0:
            LOG.warning("skipped bad input (%s, %d so far): %s", kind, n, why[:300])

    def _on_status(self, msg: String) -> None:
        try:
            status = markers.status_json(msg.data)
            q = markers.measured_q(status, self.robot)
            reference = markers.reference_from_status(status, self.robot)
        except markers.InvalidPose as exc:
            self._bad("status_bad", str(exc))
            return
        if reference is not None:  # the plan the tracker follows, as numbers a plot can draw
            planned = JointState(name=list(self.joint_names), position=reference[0].tolist(),
                                 velocity=reference[1].tolist(), effort=reference[2].tolist())
            stamp_ns = markers.status_stamp_ns(status)
            if stamp_ns:
                planned.header.stamp.sec, planned.header.stamp.nanosec = divmod(stamp_ns, 10**9)
            else:
                planned.header.stamp = self.get_clock().now().to_msg()
            self.pub_planned.publish(planned)
        if q is None:
            self.counts["status_no_measurement"] += 1
            return
        self.counts["status_ok"] += 1
        self.q = q

    def _on_trajectory(self, raw: bytes) -> None:
        try:
            t_s, q = self._trajectory_arrays(raw)
            drawing = spec.plan_drawing(t_s, q, self.style, self.robot)
        except (markers.InvalidPose, ValueError) as exc:
            self._bad("plan_bad", str(exc))
            return
        self.counts["plan_ok"] += 1
        self.pub_plan.publish(self.plan_markers(drawing))

    def _trajectory_arrays(self, raw: bytes) -> tuple[np.ndarray, np.ndarray]:
        """(t (m,) s, q (m, n) rad) of a JointTrajectory's CDR bytes, joints ordered by the robot's names."""
        try:
            arr = trajectory_cdr.decode(raw)
            names, t_ns, pos = list(arr.joint_names), arr.time_from_start_ns, arr.positions
        except trajectory_cdr.IrregularTrajectory:  # another layout (e.g. no velocities): rclpy's reader
            from rclpy.serialization import deserialize_message

            try:
                msg = deserialize_message(raw, JointTrajectory)
            except Exception as exc:  # noqa: BLE001 - any undecodable bytes are bad input
                raise ValueError(f"trajectory does not decode: {exc}") from exc
            names = list(msg.joint_names)
            t_ns = np.array([p.time_from_start.sec * 10**9 + p.time_from_start.nanosec for p in msg.points])
            if any(len(p.positions) != len(names) for p in msg.points):
                raise ValueError("trajectory points do not carry one position per joint") from None
            pos = np.array([list(p.positions) for p in msg.points], dtype=float).reshape(len(msg.points), -1)
        joints = self.joint_names
        if sorted(names) != sorted(joints) or len(names) != len(joints):
            raise ValueError(f"trajectory joints {names} are not the robot's {len(joints)} joints {list(joints)}")
        order = [names.index(j) for j in joints]
        return np.asarray(t_ns, dtype=float) * 1e-9, np.asarray(pos, dtype=float)[:, order]

    # ---- outputs ------------------------------------------------------------------------

    def _style(self) -> spec.Style:
        """The drawing parameters (built again on a live set)."""
        p = self.p
        return spec.Style(velocity_scale_m_per_mps=p.velocity_scale_m_per_mps,
                          force_scale_m_per_n=p.force_scale_m_per_n, max_axis_m=p.max_axis_m,
                          ellipse_points=p.ellipse_points, plan_arm_poses=p.plan_arm_poses,
                          plan_path_points=p.plan_path_points, line_width_m=p.line_width_m)

    @staticmethod
    def _marker(s: spec.MarkerSpec, stamp: Any) -> Marker:
        m = Marker()
        m.header.frame_id = FRAME_ID
        m.header.stamp = stamp
        m.ns, m.id, m.type, m.action = s.ns, s.id, s.type, s.action
        if s.action == Marker.DELETEALL:
            return m
        m.pose.orientation.w = 1.0
        m.scale.x = m.scale.y = m.scale.z = s.width_m
        m.color = _color(s.rgba)
        m.points = _points(s.points)
        return m

    def _array(self, specs: list[spec.MarkerSpec], stamp: Any) -> MarkerArray:
        return MarkerArray(markers=[self._marker(s, stamp) for s in specs])

    def arm_markers(self, q: np.ndarray, stamp: Any) -> MarkerArray:
        return self._array(spec.arm_specs(q, self.style, self.robot), stamp)

    def ellipse_markers(self, q: np.ndarray, stamp: Any) -> MarkerArray:
        return self._array(spec.ellipse_specs(q, self.style, self.robot), stamp)

    def plan_markers(self, drawing: markers.PlanDrawing) -> MarkerArray:
        return self._array(spec.plan_specs(drawing, self.style), self.get_clock().now().to_msg())

    def _on_timer(self) -> None:
        if self.q is None:
            return
        stamp = self.get_clock().now().to_msg()
        key = self.q.tobytes()
        if self._built is None or self._built[0] != key:
            self._built = (key, self.arm_markers(self.q, stamp), self.ellipse_markers(self.q, stamp))
        else:
            for arr in self._built[1:]:
                for m in arr.markers:
                    m.header.stamp = stamp
        self.pub_arm.publish(self._built[1])
        self.pub_ellipses.publish(self._built[2])
        self.counts["published"] += 1


def main(args: list[str] | None = None) -> int:
    """Spin the marker node until SIGINT/SIGTERM (exit 0); exit 2 on a bad parameter."""
    parent_watch.start_from_env("purpose_viz")  # started by run_stack: stop when it dies
    logging.basicConfig(level=logging.INFO, format="[purpose_viz] %(levelname)s %(message)s")
    rclpy.init(args=args)
    try:
        node = VizNode()
    except InvalidParameter as exc:
        return refuse_start("purpose_viz", exc)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        LOG.info("stopping; inputs %s", node.counts)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
