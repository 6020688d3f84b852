"""The markers as plain data (no ROS): what the live node publishes and the bag writer writes.

One :class:`MarkerSpec` per ``visualization_msgs/Marker``; :mod:`purpose_viz.node` turns them into
rclpy messages, :mod:`purpose_viz.bag` into rosbags messages, so the live topics and the markers
added to a bag are the same markers (namespaces, ids, types, colours, widths, frame).

Every marker is in :data:`FRAME_ID` (``world``: the robot's base frame, the reference arm's
URDF root link ``base``), identity pose. A planar arm's points are in the x-y plane (z = 0); a
spatial arm's are 3-D, and each of its ellipsoids is three LINE_STRIP rings (ids 0, 1, 2 of the
ellipse's namespace: the principal sections). See docs/visualization.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from purpose_robot.description import REFERENCE_ROBOT
from purpose_viz import markers
from purpose_viz.markers import VizRobot

FRAME_ID = "world"
TOPIC_ARM = "/purpose/markers/arm"
TOPIC_ELLIPSES = "/purpose/markers/ellipses"
TOPIC_PLAN = "/purpose/markers/plan"
TOPIC_DESCRIPTION = "/robot_description"
TOPIC_PLANNED_STATES = "/purpose/planned_joint_states"  # sensor_msgs/JointState of the tracker's reference
MARKER_TOPICS = (TOPIC_ARM, TOPIC_ELLIPSES, TOPIC_PLAN)
# The Foxglove layout shipped with the package (3D scene of the markers, planned vs measured plots)
LAYOUT_FILE = Path(__file__).resolve().parent / "layouts" / "purpose.foxglove-layout.json"

# visualization_msgs/Marker constants (the message's own values)
LINE_STRIP = 4
SPHERE_LIST = 7
ADD = 0
DELETEALL = 3

RGBA = tuple[float, float, float, float]
ARM_COLOR: RGBA = (0.15, 0.15, 0.15, 1.0)
JOINT_COLOR: RGBA = (0.95, 0.6, 0.1, 1.0)
VELOCITY_COLOR: RGBA = (0.1, 0.3, 1.0, 1.0)  # blue
FORCE_COLOR: RGBA = (0.9, 0.1, 0.1, 1.0)  # red
PLAN_PATH_COLOR: RGBA = (0.0, 0.6, 0.3, 1.0)
PLAN_ARM_COLOR: RGBA = (0.4, 0.4, 0.4, 0.35)  # lighter than the measured arm

DEFAULT_LINE_WIDTH_M = 0.01
JOINT_SPHERE_FACTOR = 4.0  # joint spheres are this many line widths across
PLAN_ARM_WIDTH_FACTOR = 0.6  # the plan's arms are drawn thinner than the measured one


@dataclass(frozen=True)
class MarkerSpec:
    """One marker: namespace, id, type and action (the Marker constants), points (m, 2) (z = 0) or
    (m, 3) m, colour, width m."""

    ns: str
    id: int
    type: int
    points: np.ndarray
    rgba: RGBA
    width_m: float
    action: int = ADD


@dataclass(frozen=True)
class Style:
    """The drawing parameters (the node's parameters of the same names, docs/parameters.md)."""

    velocity_scale_m_per_mps: float = markers.DEFAULT_VELOCITY_SCALE_M_PER_MPS
    force_scale_m_per_n: float = markers.DEFAULT_FORCE_SCALE_M_PER_N
    max_axis_m: float = markers.DEFAULT_MAX_AXIS_M
    ellipse_points: int = markers.DEFAULT_ELLIPSE_POINTS
    plan_arm_poses: int = 8
    plan_path_points: int = 400
    line_width_m: float = DEFAULT_LINE_WIDTH_M


DEFAULT_STYLE = Style()

def arm_specs(q: np.ndarray, style: Style = DEFAULT_STYLE, robot: VizRobot = REFERENCE_ROBOT) -> list[MarkerSpec]:
    """The measured arm: links (LINE_STRIP ``arm_links``) and joints (SPHERE_LIST ``arm_joints``)."""
    pts = markers.arm_points(q, robot)
    w = float(style.line_width_m)
    return [MarkerSpec("arm_links", 0, LINE_STRIP, pts, ARM_COLOR, w),
            MarkerSpec("arm_joints", 0, SPHERE_LIST, pts, JOINT_COLOR, JOINT_SPHERE_FACTOR * w)]


def ellipse_specs(q: np.ndarray, style: Style = DEFAULT_STYLE, robot: VizRobot = REFERENCE_ROBOT) -> list[MarkerSpec]:
    """The velocity (blue, ``velocity_ellipse``) and force (red, ``force_ellipse``) ellipses at the EE:
    one LINE_STRIP each (id 0) for a planar arm, three rings each (ids 0, 1, 2: the ellipsoid's
    principal sections through semi-axes (0, 1), (0, 2), (1, 2)) for a spatial arm."""
    vel, force = markers.ellipses(q, robot, float(style.velocity_scale_m_per_mps), float(style.force_scale_m_per_n),
                                  float(style.max_axis_m))
    n, w = int(style.ellipse_points), float(style.line_width_m)
    return ([MarkerSpec("velocity_ellipse", i, LINE_STRIP, pts, VELOCITY_COLOR, w)
             for i, pts in enumerate(vel.polylines(n))]
            + [MarkerSpec("force_ellipse", i, LINE_STRIP, pts, FORCE_COLOR, w)
               for i, pts in enumerate(force.polylines(n))])


def plan_specs(drawing: markers.PlanDrawing, style: Style = DEFAULT_STYLE) -> list[MarkerSpec]:
    """A DELETEALL (the previous plan goes), the planned EE path (``plan_path``), the plan's arms (``plan_arms``)."""
    w = float(style.line_width_m)
    out = [MarkerSpec("", 0, 0, np.zeros((0, 2)), (0.0, 0.0, 0.0, 0.0), 0.0, action=DELETEALL),
           MarkerSpec("plan_path", 0, LINE_STRIP, drawing.ee_path_m, PLAN_PATH_COLOR, w)]
    out += [MarkerSpec("plan_arms", i, LINE_STRIP, arm, PLAN_ARM_COLOR, PLAN_ARM_WIDTH_FACTOR * w)
            for i, arm in enumerate(drawing.arms_m)]
    return out


def plan_drawing(t_s: np.ndarray, q: np.ndarray, style: Style = DEFAULT_STYLE,
                 robot: VizRobot = REFERENCE_ROBOT) -> markers.PlanDrawing:
    """:func:`markers.plan_drawing` with the style's pose and path counts."""
    return markers.plan_drawing(t_s, q, robot, arm_poses=int(style.plan_arm_poses),
                                path_points=int(style.plan_path_points))
