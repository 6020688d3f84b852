"""Add the markers to a recorded bag (no ROS runtime: rosbags reads and writes).

    python -m purpose_viz.bag SRC DST [--rate-hz 30] [--replace]
        [--robot-name NAME | --robot ARM.urdf --actuators ARM.yaml]

:func:`add_markers` copies every connection and message of the rosbag2 bag SRC into a new MCAP
bag DST (same topics, types, message definitions, type hashes, offered QoS, bag times and CDR
bytes) and adds what the live marker node (``python -m purpose_viz``) would have published:

- ``/purpose/markers/arm`` and ``/purpose/markers/ellipses`` (``visualization_msgs/MarkerArray``)
  every ``1/rate_hz`` of bag time from the first measured pose to the end of the bag: the arm
  and its velocity (blue) and force (red) ellipses at the latest measured pose received at or
  before that bag time. The measured pose is ``/joint_states`` (joints by name); a bag without
  joint states uses ``measured.q_rad`` of ``/tracker/status``. Each marker's ``header.stamp`` is
  the stamp of the measurement drawn (``header.stamp`` of the joint state, ``stamp_s`` of the
  status; the bag time if it has none), so a marker names the state it shows.
- ``/purpose/markers/plan`` (MarkerArray) at the bag time of every ``/planner/trajectory``:
  DELETEALL, the planned EE path and the plan's arm at ``plan_arm_poses`` times spread evenly
  over the plan, stamped with the trajectory's ``header.stamp`` (the bag time if zero).
  The plan's knots are not in a bag (``/planner/result`` carries metrics only), so the arms are
  drawn at evenly spread times of the 1 ms samples, as the live node does.
- ``/purpose/planned_joint_states`` (``sensor_msgs/JointState``) at the bag time of every
  ``/tracker/status`` that has a ``reference``: the plan the tracker was following at that
  stamp (position, velocity, ``effort`` = feedforward torque), stamped ``stamp_s``; numbers a
  plot panel can draw against ``/joint_states`` (the status itself is JSON text).
- ``/robot_description`` (``std_msgs/String``, the robot's URDF, rooted at its base frame as the
  live node publishes it) once, at the bag's first time.

The robot: the one given (``robot=``; ``--robot-name`` or ``--robot`` + ``--actuators``), else
the one the bag was recorded with, found by :func:`bag_robot` from the joint names the bag
carries (``/joint_states``, else ``/planner/trajectory``): the shipped robot
(``purpose_robot/robots``) with exactly those joints (in any order). A bag records no robot
files (run_stack passes them to the nodes as parameters, which no topic carries), so a robot of
other files must be named; a bag whose joints no shipped robot has is refused (BagError).

Frames: every marker is in ``world`` (:data:`purpose_viz.spec.FRAME_ID`), as live. The marker
topics carry the live node's offered QoS (plan and description transient local), so
``ros2 bag play`` latches them as the node does.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import ReaderError, StoragePlugin, Writer, WriterError
from rosbags.typesys import Stores, get_typestore

from purpose_robot.description import REFERENCE_ROBOT
from purpose_robot.robot_files import ROBOTS_DIR, RobotFileError, load_robot, shipped_robot
from purpose_robot.urdf import urdf_text
from purpose_ros import trajectory_cdr
from purpose_viz import markers, spec

TOPIC_STATES = "/joint_states"
TOPIC_STATUS = "/tracker/status"
TOPIC_TRAJECTORY = "/planner/trajectory"
TOPIC_PLANNED_STATES = spec.TOPIC_PLANNED_STATES
ADDED_TOPICS = (*spec.MARKER_TOPICS, spec.TOPIC_DESCRIPTION, TOPIC_PLANNED_STATES)
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
JOINT_STATE = "sensor_msgs/msg/JointState"
STRING = "std_msgs/msg/String"
DEFAULT_RATE_HZ = 30.0
MAX_RATE_HZ = 1000.0
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

_INF = QosTime(sec=2147483647, nsec=4294967295)  # how rosbag2 writes "infinite"


def _qos(depth: int, latched: bool) -> Qos:
    """The live node's offered QoS (purpose_viz/node.py MARKER_QOS, LATCHED_QOS) as rosbag2 stores it."""
    return Qos(history=QosHistory.KEEP_LAST, depth=depth, reliability=QosReliability.RELIABLE,
               durability=QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
               deadline=_INF, lifespan=_INF, liveliness=QosLiveliness.AUTOMATIC,
               liveliness_lease_duration=_INF, avoid_ros_namespace_conventions=False)


ADDED_TYPES = {spec.TOPIC_ARM: (MARKER_ARRAY, _qos(5, False)), spec.TOPIC_ELLIPSES: (MARKER_ARRAY, _qos(5, False)),
               spec.TOPIC_PLAN: (MARKER_ARRAY, _qos(1, True)), spec.TOPIC_DESCRIPTION: (STRING, _qos(1, True)),
               TOPIC_PLANNED_STATES: (JOINT_STATE, _qos(10, False))}


class BagError(ValueError):
    """The source cannot be read, the destination cannot be written, or an argument is out of range."""


@dataclass
class Summary:
    """What :func:`add_markers` did."""

    src: str
    dst: str
    rate_hz: float
    measured_source: str | None = None
    copied_messages: int = 0
    copied_topics: int = 0
    added: dict[str, int] = field(default_factory=lambda: {t: 0 for t in ADDED_TOPICS})
    skipped: dict[str, int] = field(default_factory=lambda: {"state_bad": 0, "status_bad": 0, "plan_bad": 0})
    replaced_topics: list[str] = field(default_factory=list)
    bag_duration_s: float = 0.0
    robot: str = "reference_arm"
    joint_names: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _time(t_ns: int) -> Any:
    return TYPESTORE.types["builtin_interfaces/msg/Time"](sec=int(t_ns // 10**9), nanosec=int(t_ns % 10**9))


def _header(t_ns: int, frame_id: str) -> Any:
    return TYPESTORE.types["std_msgs/msg/Header"](stamp=_time(t_ns), frame_id=frame_id)


def _points(Point: Any, pts: np.ndarray) -> list[Any]:
    """geometry_msgs Points of (m, 2) (z = 0) or (m, 3) points."""
    a = np.asarray(pts, dtype=float)
    if a.ndim == 2 and a.shape[1] == 3:
        return [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in a.tolist()]
    return [Point(x=float(x), y=float(y), z=0.0) for x, y in a.tolist()]


def marker_message(s: spec.MarkerSpec, stamp_ns: int) -> Any:
    """One ``visualization_msgs/msg/Marker`` (rosbags object) of a spec, in the world frame."""
    T = TYPESTORE.types
    Point, Vec, Quat = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    deleteall = s.action == spec.DELETEALL
    w = 0.0 if deleteall else float(s.width_m)
    return T["visualization_msgs/msg/Marker"](
        header=_header(stamp_ns, spec.FRAME_ID), ns=s.ns, id=int(s.id), type=int(s.type), action=int(s.action),
        pose=T["geometry_msgs/msg/Pose"](position=Point(x=0.0, y=0.0, z=0.0),
                                          orientation=Quat(x=0.0, y=0.0, z=0.0, w=0.0 if deleteall else 1.0)),
        scale=Vec(x=w, y=w, z=w),
        color=T["std_msgs/msg/ColorRGBA"](*(float(c) for c in s.rgba)),
        lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), frame_locked=False,
        points=_points(Point, s.points),
        colors=[], texture_resource="",
        texture=T["sensor_msgs/msg/CompressedImage"](header=_header(0, ""), format="", data=np.zeros(0, np.uint8)),
        uv_coordinates=[], text="", mesh_resource="",
        mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
        mesh_use_embedded_materials=False)


def marker_array_cdr(specs: list[spec.MarkerSpec], stamp_ns: int) -> bytes:
    """CDR bytes of a ``visualization_msgs/msg/MarkerArray`` of the specs."""
    arr = TYPESTORE.types[MARKER_ARRAY](markers=[marker_message(s, stamp_ns) for s in specs])
    return bytes(TYPESTORE.serialize_cdr(arr, MARKER_ARRAY))


def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 10**9 + int(stamp.nanosec)


@dataclass(frozen=True)
class BagRobot:
    """The robot a bag's markers are drawn for: its kinematics, joint names and URDF text."""

    robot: markers.VizRobot
    urdf: str
    name: str

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(self.robot.joint_names)


REFERENCE = BagRobot(REFERENCE_ROBOT, urdf_text(REFERENCE_ROBOT), "reference_arm")


def _shipped_names() -> list[str]:
    return sorted(p.name.removesuffix(".urdf") for p in ROBOTS_DIR.glob("*.urdf"))


def robot_of(robot: Any = None, urdf: Path | str | None = None, actuators: Path | str | None = None,
             robot_name: str | None = None) -> BagRobot | None:
    """The robot of the arguments: ``robot`` (a ``RobotModel``, ``Robot``, ``SpatialArm`` or
    :class:`BagRobot`), a shipped ``robot_name``, or the ``urdf`` + ``actuators`` files; None
    when none is given (then :func:`bag_robot` finds it in the bag).

    Raises:
        BagError: both a name and files, one file without the other, a file the loader refuses."""
    if isinstance(robot, BagRobot):
        return robot
    if robot is not None:
        if isinstance(robot, (markers.Robot, markers.SpatialArm)):
            text = urdf_text(robot) if isinstance(robot, markers.Robot) else robot.model.rooted_at_base()
            return BagRobot(robot, text, "reference_arm" if robot == REFERENCE_ROBOT else "robot")
        return _model_robot(robot)
    if robot_name is not None and (urdf is not None or actuators is not None):
        raise BagError("--robot-name names the files itself: not with --robot, --actuators")
    try:
        if robot_name is not None:
            return REFERENCE if robot_name == "reference_arm" else _model_robot(shipped_robot(robot_name))
        if urdf is None and actuators is None:
            return None
        if urdf is None or actuators is None:
            raise BagError("--robot and --actuators go together (a robot is a URDF plus an actuator file)")
        return _model_robot(load_robot(urdf, actuators))
    except RobotFileError as exc:
        raise BagError(f"robot files refused: {' '.join(str(exc).split())}") from None


def _model_robot(model: Any) -> BagRobot:
    return BagRobot(markers.viz_robot(model), model.rooted_at_base(), str(model.name))


def bag_joint_names(reader: AnyReader) -> list[str] | None:
    """The joint names of the bag's first ``/joint_states`` (else ``/planner/trajectory``) message
    that names its joints; None if it has none."""
    for topic in (TOPIC_STATES, TOPIC_TRAJECTORY):
        conns = [c for c in reader.connections if c.topic == topic and c.msgcount > 0]
        if not conns:  # (no connections given: rosbags would read every topic)
            continue
        for conn, _, raw in reader.messages(connections=conns):
            msg: Any
            try:
                if topic == TOPIC_TRAJECTORY:
                    try:
                        names = list(trajectory_cdr.decode(bytes(raw)).joint_names)
                    except trajectory_cdr.IrregularTrajectory:
                        msg = reader.deserialize(raw, conn.msgtype)
                        names = list(msg.joint_names)
                else:
                    msg = reader.deserialize(raw, conn.msgtype)
                    names = list(msg.name)
            except Exception:  # noqa: BLE001 - an undecodable message: try the next
                continue
            if names:
                return [str(n) for n in names]
    return None


def bag_robot(reader: AnyReader) -> BagRobot:
    """The robot a bag was recorded with, from its joint names (:func:`bag_joint_names`): the
    reference arm if it has none or the reference arm's, else the shipped robot with exactly
    those joints (in any order: the values are reordered by name).

    Raises:
        BagError: joint names no shipped robot has (name the robot's files)."""
    names = bag_joint_names(reader)
    if names is None or sorted(names) == sorted(REFERENCE_ROBOT.joint_names):
        return REFERENCE
    for name in _shipped_names():
        try:
            model = shipped_robot(name)
        except RobotFileError:
            continue
        if sorted(model.joint_names) == sorted(names):
            return REFERENCE if name == "reference_arm" else _model_robot(model)
    raise BagError(f"the bag's joints {names} are not a shipped robot's ({', '.join(_shipped_names())}): "
                   "name its files with --robot and --actuators")


def _ordered(names: list[str], values: Any, robot: markers.VizRobot = REFERENCE_ROBOT) -> np.ndarray:
    """Values in the robot's joint order (by name; n unnamed values as they are); raises InvalidPose."""
    joints = list(robot.joint_names)
    v = np.asarray(values, dtype=float)
    if not names and v.shape == (len(joints),):
        return markers.check_q(v, robot)
    if len(names) != len(v) or not all(j in names for j in joints):
        raise markers.InvalidPose(f"joint names {names} with {len(v)} values do not name the robot's "
                                  f"{len(joints)} joints {joints}")
    return markers.check_q(v[[names.index(j) for j in joints]], robot)


def trajectory_arrays(raw: bytes, reader: AnyReader | None = None, msgtype: str = "",
                      robot: markers.VizRobot = REFERENCE_ROBOT) -> tuple[np.ndarray, np.ndarray, int]:
    """(t (m,) s, q (m, n) rad, header stamp ns) of a JointTrajectory's CDR bytes, joints ordered
    by the robot's names."""
    try:
        arr = trajectory_cdr.decode(raw)
        names, t_ns, pos = list(arr.joint_names), np.asarray(arr.time_from_start_ns), arr.positions
        stamp_ns = int(arr.stamp_ns)
    except trajectory_cdr.IrregularTrajectory:
        try:
            msg: Any = (reader.deserialize(raw, msgtype) if reader is not None
                        else TYPESTORE.deserialize_cdr(raw, "trajectory_msgs/msg/JointTrajectory"))
        except Exception as exc:  # noqa: BLE001 - undecodable bytes are bad input
            raise markers.InvalidPose(f"trajectory does not decode: {exc}") from exc
        names, stamp_ns = list(msg.joint_names), _stamp_ns(msg.header.stamp)
        t_ns = np.array([_stamp_ns(p.time_from_start) for p in msg.points])
        if any(len(p.positions) != len(names) for p in msg.points):
            raise markers.InvalidPose("trajectory points do not carry one position per joint") from None
        pos = np.array([list(p.positions) for p in msg.points], dtype=float).reshape(len(msg.points), -1)
    joints = list(robot.joint_names)
    if sorted(names) != sorted(joints):
        raise markers.InvalidPose(f"trajectory joints {names} are not the robot's {len(joints)} joints {joints}")
    order = [names.index(j) for j in joints]
    return np.asarray(t_ns, dtype=float) * 1e-9, np.asarray(pos, dtype=float)[:, order], stamp_ns


def _planned_state_cdr(status: dict[str, Any], t_bag_ns: int,
                       robot: markers.VizRobot = REFERENCE_ROBOT) -> bytes | None:
    """A JointState of the status' reference (q, qd, feedforward torque), None without one."""
    rows = markers.reference_from_status(status, robot)
    if rows is None:
        return None
    msg = TYPESTORE.types[JOINT_STATE](header=_header(markers.status_stamp_ns(status) or t_bag_ns, ""),
                                       name=list(robot.joint_names), position=rows[0], velocity=rows[1], effort=rows[2])
    return bytes(TYPESTORE.serialize_cdr(msg, JOINT_STATE))


def _resolve_src(src: Path) -> Path:
    if src.is_file() and (src.parent / "metadata.yaml").is_file():
        return src.parent  # the bag's .mcap or .db3 file: its directory is the bag
    if not src.exists():
        raise BagError(f"{src}: no such bag")
    return src


def add_markers(src: Path | str, dst: Path | str, rate_hz: float = DEFAULT_RATE_HZ,
                style: spec.Style = spec.DEFAULT_STYLE, replace: bool = False,
                robot: Any = None) -> dict[str, Any]:
    """Copy bag ``src`` into a new MCAP bag ``dst`` and add the markers (module docstring).

    Args:
        rate_hz: arm and ellipse markers per second of bag time (0 < rate <= 1000).
        style: the drawing parameters (the live node's defaults).
        replace: ``src`` already has marker topics (recorded with the node): drop them and write
            new ones (without it that is an error).
        robot: the robot drawn (a ``RobotModel``, ``Robot``, ``SpatialArm`` or :class:`BagRobot`,
            e.g. :func:`robot_of`'s); None: the one the bag was recorded with (:func:`bag_robot`).

    Returns:
        :class:`Summary` as a dict: messages copied, messages added per topic, bad inputs skipped.

    Raises:
        BagError: ``src`` is not a readable bag, ``dst`` exists, ``rate_hz`` is out of range, or
            ``src`` already has marker topics and not ``replace``, or the bag's joints are no
            shipped robot's and no ``robot`` is given. ``dst`` is removed on failure.
    """
    src, dst = _resolve_src(Path(src)), Path(dst)
    given = robot_of(robot)
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and 0 < rate_hz <= MAX_RATE_HZ):
        raise BagError(f"rate_hz must be in (0, {MAX_RATE_HZ:g}], got {rate_hz!r}")
    if dst.exists():
        raise BagError(f"{dst} exists already, not overwriting")
    if dst.resolve() == src.resolve():
        raise BagError("source and destination are the same")
    summary = Summary(src=str(src), dst=str(dst), rate_hz=float(rate_hz))
    try:
        reader = AnyReader([src], default_typestore=TYPESTORE)
        reader.open()
    except (AnyReaderError, ReaderError, OSError, ValueError, KeyError) as exc:
        raise BagError(f"cannot read bag {src}: {exc}") from exc
    try:
        drawn = given if given is not None else bag_robot(reader)
    except BaseException:
        reader.close()
        raise
    summary.robot = drawn.name
    summary.joint_names = list(drawn.joint_names)
    writer = Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP)
    try:
        try:
            writer.open()
        except (WriterError, OSError) as exc:
            raise BagError(f"cannot create bag {dst}: {exc}") from exc
        _copy_and_add(reader, writer, summary, rate_hz, style, replace, drawn)
        writer.close()
    except BaseException:
        try:
            writer.close()
        except Exception:  # noqa: BLE001 - the bag is removed anyway
            pass
        shutil.rmtree(dst, ignore_errors=True)
        raise
    finally:
        reader.close()
    return summary.as_dict()


def _copy_and_add(reader: AnyReader, writer: Writer, summary: Summary, rate_hz: float, style: spec.Style,
                  replace: bool, arm: BagRobot) -> None:
    robot = arm.robot
    present = sorted({c.topic for c in reader.connections if c.topic in ADDED_TOPICS})
    if present and not replace:
        raise BagError(f"the bag already has {', '.join(present)} (recorded with the marker node); "
                       "pass --replace to draw them again")
    summary.replaced_topics = present
    copied: dict[int, Any] = {}  # source connection id -> destination connection
    by_key: dict[tuple[str, str, str], Any] = {}  # identical connections (topic, type, QoS) become one
    for c in reader.connections:
        if c.topic in ADDED_TOPICS:
            continue
        ext: Any = c.ext
        key = (c.topic, c.msgtype, repr(ext))
        if key in by_key:
            copied[c.id] = by_key[key]
            continue
        msgdef = c.msgdef.data if c.msgdef is not None and c.msgdef.data else None
        rihs01 = c.digest if msgdef is not None and str(c.digest).startswith("RIHS01_") else None
        try:
            copied[c.id] = writer.add_connection(
                c.topic, c.msgtype, typestore=None if msgdef and rihs01 else TYPESTORE, msgdef=msgdef, rihs01=rihs01,
                serialization_format=getattr(ext, "serialization_format", "cdr"),
                offered_qos_profiles=list(getattr(ext, "offered_qos_profiles", []) or []))
        except (WriterError, KeyError) as exc:
            raise BagError(f"cannot copy topic {c.topic} ({c.msgtype}): {exc}") from exc
        by_key[key] = copied[c.id]
    summary.copied_topics = len({c.topic for c in reader.connections if c.id in copied})
    out = {t: writer.add_connection(t, ty, typestore=TYPESTORE, offered_qos_profiles=[q])
           for t, (ty, q) in ADDED_TYPES.items()}

    def put(topic: str, t_ns: int, data: bytes) -> None:
        writer.write(out[topic], t_ns, data)
        summary.added[topic] += 1

    states = [c for c in reader.connections if c.topic == TOPIC_STATES and c.msgcount > 0]
    summary.measured_source = TOPIC_STATES if states else (
        TOPIC_STATUS if any(c.topic == TOPIC_STATUS and c.msgcount > 0 for c in reader.connections) else None)
    summary.bag_duration_s = (reader.end_time - reader.start_time) * 1e-9 if reader.message_count else 0.0
    if reader.message_count:
        put(spec.TOPIC_DESCRIPTION, reader.start_time, bytes(TYPESTORE.serialize_cdr(
            TYPESTORE.types[STRING](data=arm.urdf), STRING)))

    period_ns = 1e9 / rate_hz
    t_first: int | None = None  # bag time of the first measured pose: tick 0
    k_next = 0
    latest: tuple[int, Any, str] | None = None  # (bag time, source message raw or status text, kind)
    n_latest = 0  # counts the measurements taken as latest
    drawn: tuple[int, np.ndarray, int] | None = None  # (n_latest drawn, q, stamp): an unchanged pose is not decoded
    bad_latest = False

    def measured() -> tuple[np.ndarray, int] | None:
        nonlocal drawn, bad_latest
        assert latest is not None
        if drawn is not None and drawn[0] == n_latest:
            return drawn[1], drawn[2]
        if bad_latest:
            return None
        t_bag, obj, kind = latest
        try:
            if kind == "state":
                msg: Any = reader.deserialize(obj[0], obj[1])
                q = _ordered(list(msg.name), msg.position, robot)
                stamp = _stamp_ns(msg.header.stamp) or t_bag
            else:
                qq = markers.measured_q_from_status(obj, robot)
                if qq is None:
                    return None
                q = qq
                stamp = markers.status_stamp_ns(markers.status_json(obj)) or t_bag
        except (markers.InvalidPose, ValueError, TypeError, AssertionError, IndexError, KeyError):
            summary.skipped["state_bad" if kind == "state" else "status_bad"] += 1
            bad_latest = True
            return None
        drawn = (n_latest, q, stamp)
        return q, stamp

    def ticks_before(t_ns: int, inclusive: bool) -> None:
        nonlocal k_next
        if t_first is None or latest is None:
            return
        while True:
            tick = t_first + round(k_next * period_ns)
            if tick > t_ns or (tick == t_ns and not inclusive):
                return
            k_next += 1
            m = measured()
            if m is None:
                continue
            q, stamp = m
            put(spec.TOPIC_ARM, tick, marker_array_cdr(spec.arm_specs(q, style, robot), stamp))
            put(spec.TOPIC_ELLIPSES, tick, marker_array_cdr(spec.ellipse_specs(q, style, robot), stamp))

    for conn, t_ns, raw in reader.messages():
        if conn.id not in copied:
            continue  # a replaced marker topic
        ticks_before(t_ns, inclusive=False)
        writer.write(copied[conn.id], t_ns, raw)
        summary.copied_messages += 1
        if conn.topic == TOPIC_STATES and summary.measured_source == TOPIC_STATES:
            latest, bad_latest, n_latest = (t_ns, (bytes(raw), conn.msgtype), "state"), False, n_latest + 1
            if t_first is None:
                t_first = t_ns
        elif conn.topic == TOPIC_STATUS:
            try:
                smsg: Any = reader.deserialize(raw, conn.msgtype)
                text = str(smsg.data)
                status = markers.status_json(text)
                planned = _planned_state_cdr(status, t_ns, robot)
            except (ValueError, TypeError, markers.InvalidPose):
                summary.skipped["status_bad"] += 1
                continue
            if planned is not None:
                put(TOPIC_PLANNED_STATES, t_ns, planned)
            if summary.measured_source == TOPIC_STATUS and status.get("measured") is not None:
                latest, bad_latest, n_latest = (t_ns, text, "status"), False, n_latest + 1
                if t_first is None:
                    t_first = t_ns
        elif conn.topic == TOPIC_TRAJECTORY:
            try:
                t_s, q, stamp = trajectory_arrays(bytes(raw), reader, conn.msgtype, robot)
                drawing = spec.plan_drawing(t_s, q, style, robot)
            except (markers.InvalidPose, ValueError):
                summary.skipped["plan_bad"] += 1
                continue
            put(spec.TOPIC_PLAN, t_ns, marker_array_cdr(spec.plan_specs(drawing, style), stamp or t_ns))
    if reader.message_count:
        ticks_before(reader.end_time, inclusive=True)


def main(argv: list[str] | None = None) -> int:
    """``python -m purpose_viz.bag SRC DST``: exit 0, or 2 with one line on stderr for bad input."""
    parser = argparse.ArgumentParser(prog="python -m purpose_viz.bag",
                                     description="Copy a rosbag2 bag and add the purpose_viz markers "
                                                 "(docs/visualization.md).")
    parser.add_argument("src", type=Path, help="recorded bag (directory, or its .mcap/.db3 file)")
    parser.add_argument("dst", type=Path, help="new MCAP bag directory to write (must not exist)")
    parser.add_argument("--rate-hz", type=float, default=DEFAULT_RATE_HZ,
                        help=f"arm and ellipse markers per second of bag time (default {DEFAULT_RATE_HZ:g})")
    parser.add_argument("--replace", action="store_true", help="draw again the marker topics the bag already has")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--robot-name", default=None, metavar="NAME",
                        help="a robot shipped in purpose_robot/robots (reference_arm, planar4_arm, panda); default: "
                        "the shipped robot with the bag's joint names; not with --robot, --actuators")
    parser.add_argument("--robot", type=Path, default=None, metavar="ARM.urdf",
                        help="the robot's URDF, with --actuators (a robot that is not shipped)")
    parser.add_argument("--actuators", type=Path, default=None, metavar="ARM.yaml",
                        help="the robot's actuator file, with --robot")
    args = parser.parse_args(argv)
    try:
        robot = robot_of(urdf=args.robot, actuators=args.actuators, robot_name=args.robot_name)
        s = add_markers(args.src, args.dst, rate_hz=args.rate_hz, replace=args.replace, robot=robot)
    except BagError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(s, indent=1))
    else:
        print(f"wrote {s['dst']}: {s['copied_messages']} messages of {s['copied_topics']} topics copied, "
              f"measured pose from {s['measured_source'] or 'nothing (no arm drawn)'}, robot {s['robot']} "
              f"({len(s['joint_names'])} joints)")
        for topic, n in s["added"].items():
            print(f"  + {topic}: {n}")
        if any(s["skipped"].values()):
            print(f"  skipped bad input: {s['skipped']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
