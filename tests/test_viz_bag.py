"""Markers added to a recorded bag (purpose_viz.bag), the shipped Foxglove layout, and the rendered
scene (purpose_viz.render), on a synthetic recording written here with rosbags (no ROS processes).

The bag written by ``add_markers`` (rosbags' MCAP writer) is read back with an independent reader,
``mcap`` + ``mcap_ros2``, and every marker is checked against geometry computed here: the arm's
points are the test's own forward kinematics of the joint state the marker's stamp names (the
latest received at or before the marker's bag time), the ellipses' radii along every drawn
vertex are the planner's alpha and beta of a finite-difference Jacobian, the plan's path and arms
are the kinematics of the trajectory's samples."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from purpose_planner.manipulability import alpha_np, beta_np
from purpose_robot.description import REFERENCE_ROBOT
from purpose_viz import bag as vbag
from purpose_viz import markers, render, spec

REPO = Path(__file__).resolve().parents[1]
TS = get_typestore(Stores.ROS2_JAZZY)
L = np.array([link.length_m for link in REFERENCE_ROBOT.links])
NAMES = ["joint1", "joint2", "joint3"]
T0_NS = 1_800_000_000_000_000_000  # first joint state's stamp
LATENCY_NS = 300_000  # bag time = stamp + latency
STATES_S = 2.0  # joint states for this long, 1 kHz
PLAN_AT_S, EXEC_S, PLAN_S = 0.2, 0.5, 1.0  # trajectory received, execution start, plan duration
STATUS_EVERY = 20  # a tracker status every 20 states (50 Hz)
Q0 = np.array([0.0, 0.3, 0.2])
QT = np.array([1.2, 1.0, -0.6])
OFFSET = np.array([0.01, -0.02, 0.015])  # measured = planned + offset


def plan_q(t_s: np.ndarray) -> np.ndarray:
    s = np.clip(np.asarray(t_s) / PLAN_S, 0.0, 1.0)[..., None]
    return Q0 + (QT - Q0) * (3 * s**2 - 2 * s**3)


def fk_chain(q: np.ndarray) -> np.ndarray:
    """Seed eq. (1) written out: base, joint 2, joint 3, EE (4, 2); q = 0 hangs along -y."""
    a = np.cumsum(q)
    pts = [np.zeros(2)]
    for i in range(3):
        pts.append(pts[-1] + L[i] * np.array([math.sin(a[i]), -math.cos(a[i])]))
    return np.array(pts)


def jacobian_fd(q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    cols = []
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        cols.append((fk_chain(q + e)[-1] - fk_chain(q - e)[-1]) / (2 * h))
    return np.stack(cols, axis=1)


def _t(t_ns: int) -> Any:
    return TS.types["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)


def write_source(path: Path, storage: StoragePlugin = StoragePlugin.MCAP, states_s: float = STATES_S) -> None:
    """A recording like the graph's: plan, 1 kHz states and commands, 50 Hz tracker status, others."""
    T = TS.types
    JS, Str, H = T["sensor_msgs/msg/JointState"], T["std_msgs/msg/String"], T["std_msgs/msg/Header"]
    JT, JTP, Dur = (T["trajectory_msgs/msg/JointTrajectory"], T["trajectory_msgs/msg/JointTrajectoryPoint"],
                    T["builtin_interfaces/msg/Duration"])
    w = Writer(path, version=9, storage_plugin=storage)
    w.open()
    conns = {t: w.add_connection(t, ty, typestore=TS) for t, ty in (
        ("/planner/request", "std_msgs/msg/String"), ("/planner/result", "std_msgs/msg/String"),
        ("/planner/trajectory", "trajectory_msgs/msg/JointTrajectory"), ("/joint_states", "sensor_msgs/msg/JointState"),
        ("/sea/torque_command", "sensor_msgs/msg/JointState"), ("/tracker/status", "std_msgs/msg/String"),
        ("/sea/diagnostics", "std_msgs/msg/String"))}

    def put(topic: str, stamp_ns: int, msg: Any) -> None:
        w.write(conns[topic], stamp_ns + LATENCY_NS, TS.serialize_cdr(msg, msg.__msgtype__))

    put("/planner/request", T0_NS + 100_000_000, Str(data=json.dumps({"request_id": "r1", "task": "strong"})))
    t_plan = np.arange(int(round(PLAN_S * 1000)) + 1) * 1e-3
    qp = plan_q(t_plan)
    pts = [JTP(positions=qp[k], velocities=np.zeros(3), accelerations=np.zeros(3), effort=np.full(3, 0.5 * k),
               time_from_start=Dur(sec=0, nanosec=int(round(t * 1e9))) if t < 1 else Dur(sec=1, nanosec=0))
           for k, t in enumerate(t_plan)]
    put("/planner/trajectory", T0_NS + int(PLAN_AT_S * 1e9),
        JT(header=H(stamp=_t(T0_NS + int(EXEC_S * 1e9)), frame_id=""), joint_names=NAMES, points=pts))
    put("/planner/result", T0_NS + int(PLAN_AT_S * 1e9) + 1000,
        Str(data=json.dumps({"request_id": "r1", "status": "ok", "ok": True, "message": "", "solve_time_s": 1.0,
                             "metrics": {"duration_s": PLAN_S}})))
    for k in range(int(round(states_s * 1000))):
        stamp = T0_NS + k * 1_000_000
        t_rel = k * 1e-3 - EXEC_S
        q = plan_q(np.array(t_rel)) + OFFSET
        put("/joint_states", stamp, JS(header=H(stamp=_t(stamp), frame_id=""), name=NAMES, position=q,
                                       velocity=np.full(3, 0.1 * k), effort=np.array([3.0, 2.0, 1.0]) + k * 1e-3))
        put("/sea/torque_command", stamp + 200_000, JS(header=H(stamp=_t(stamp), frame_id=""), name=NAMES,
                                                       position=np.zeros(0), velocity=np.zeros(0),
                                                       effort=np.array([3.1, 2.1, 1.1])))
        if k % STATUS_EVERY == 0:
            executing = 0 <= t_rel <= PLAN_S
            ref = ({"q_rad": plan_q(np.array(t_rel)).tolist(), "qd_rad_s": [0.1, 0.2, 0.3],
                    "tau_ff_nm": [1.0 + t_rel, 2.0, 3.0]} if executing else None)
            status = {"stamp_s": stamp * 1e-9, "state": "executing" if executing else "idle",
                      "measured": {"q_rad": q.tolist(), "qd_rad_s": [0.0, 0.0, 0.0]}, "reference": ref}
            put("/tracker/status", stamp + 500_000, Str(data=json.dumps(status)))
        if k % 100 == 0:
            put("/sea/diagnostics", stamp, Str(data=json.dumps({"stamp_s": stamp * 1e-9})))
    w.close()


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, Any]]:
    d = tmp_path_factory.mktemp("vizbag")
    src, dst = d / "src", d / "dst"
    write_source(src)
    summary = vbag.add_markers(src, dst)
    return src, dst, summary


def _all(path: Path) -> list[tuple[str, str, int, bytes]]:
    with AnyReader([path]) as r:
        return [(c.topic, c.msgtype, t, bytes(raw)) for c, t, raw in r.messages()]


def mcap_decoded(dst: Path, topics: list[str] | None = None) -> list[tuple[str, str, int, Any]]:
    """(topic, schema name, log time ns, decoded) of the MCAP file, by mcap + mcap_ros2 (not rosbags)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    (f,) = sorted(dst.glob("*.mcap"))
    with f.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        return [(ch.topic, sc.name, msg.log_time, dec)
                for sc, ch, msg, dec in reader.iter_decoded_messages(topics=topics, log_time_order=True)]


def test_the_copy_is_exact_and_only_the_marker_topics_are_added(bags: tuple[Path, Path, dict[str, Any]]) -> None:
    src, dst, summary = bags
    s_msgs, d_msgs = _all(src), _all(dst)
    copied = [m for m in d_msgs if m[0] not in vbag.ADDED_TOPICS]
    assert sorted(copied) == sorted(s_msgs)  # same topics, types, bag times and bytes
    assert summary["copied_messages"] == len(s_msgs)
    with AnyReader([src]) as rs, AnyReader([dst]) as rd:
        for cs in rs.connections:
            (cd,) = [c for c in rd.connections if c.topic == cs.topic]
            assert (cd.msgtype, cd.digest, cd.msgdef.data) == (cs.msgtype, cs.digest, cs.msgdef.data)
            assert cd.ext.offered_qos_profiles == cs.ext.offered_qos_profiles
        added = {c.topic: c for c in rd.connections if c.topic in vbag.ADDED_TOPICS}
        assert set(added) == set(vbag.ADDED_TOPICS)
        durability = {t: c.ext.offered_qos_profiles[0].durability.name for t, c in added.items()}
        assert durability[spec.TOPIC_PLAN] == durability[spec.TOPIC_DESCRIPTION] == "TRANSIENT_LOCAL"
        assert durability[spec.TOPIC_ARM] == "VOLATILE"
    assert summary["measured_source"] == "/joint_states"
    assert summary["skipped"] == {"state_bad": 0, "status_bad": 0, "plan_bad": 0}


def test_every_marker_decodes_with_mcap_into_the_recorded_geometry(bags: tuple[Path, Path, dict[str, Any]]) -> None:
    src, dst, summary = bags
    # the source's joint states and statuses, decoded with mcap too
    states = [(t, dec) for topic, _, t, dec in mcap_decoded(src, ["/joint_states"])]
    by_stamp = {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec: np.array(m.position) for _, m in states}
    state_times = np.array([t for t, _ in states])
    state_stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in states]
    statuses = [(t, json.loads(d.data)) for _, _, t, d in mcap_decoded(src, ["/tracker/status"])]
    ((_, _, plan_t, traj),) = mcap_decoded(src, ["/planner/trajectory"])
    traj_q = np.array([list(p.positions) for p in traj.points])
    traj_fk = np.array([fk_chain(q) for q in traj_q])  # (n, 4, 2)

    msgs = mcap_decoded(dst, list(vbag.ADDED_TOPICS))
    counts: dict[str, int] = {}
    arm_times: list[int] = []
    checked_force = 0
    for topic, schema, t_log, dec in msgs:
        counts[topic] = counts.get(topic, 0) + 1
        if topic == spec.TOPIC_DESCRIPTION:
            assert schema == "std_msgs/msg/String" and "<robot" in dec.data
            continue
        if topic == vbag.TOPIC_PLANNED_STATES:
            assert schema == "sensor_msgs/msg/JointState"
            stamp = dec.header.stamp.sec * 10**9 + dec.header.stamp.nanosec
            (st,) = [s for t, s in statuses if t == t_log]  # written at its status' bag time
            assert abs(stamp - st["stamp_s"] * 1e9) < 1e3
            np.testing.assert_allclose(dec.position, st["reference"]["q_rad"], atol=1e-12)
            np.testing.assert_allclose(dec.effort, st["reference"]["tau_ff_nm"], atol=1e-12)
            assert list(dec.name) == NAMES
            continue
        assert schema == "visualization_msgs/msg/MarkerArray"
        for m in dec.markers:
            assert m.header.frame_id == spec.FRAME_ID
            pts = np.array([[p.x, p.y, p.z] for p in m.points]).reshape(-1, 3)
            assert np.all(pts[:, 2] == 0.0)
            xy = pts[:, :2]
            if topic == spec.TOPIC_PLAN:
                continue
            stamp = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
            q = by_stamp[stamp]  # the stamp names a recorded joint state ...
            i = int(np.searchsorted(state_times, t_log, side="right")) - 1
            assert state_stamps[i] == stamp  # ... the latest received at or before the marker's bag time
            if m.ns in ("arm_links", "arm_joints"):
                np.testing.assert_allclose(xy, fk_chain(q), atol=1e-12)
                assert m.type == (spec.LINE_STRIP if m.ns == "arm_links" else spec.SPHERE_LIST)
                continue
            assert m.ns in ("velocity_ellipse", "force_ellipse") and m.type == spec.LINE_STRIP
            ee = fk_chain(q)[-1]
            d = xy - ee
            np.testing.assert_allclose(xy[0], xy[-1], atol=1e-12)  # closed
            r = np.linalg.norm(d, axis=1)
            J = jacobian_fd(q)
            if m.ns == "velocity_ellipse":
                expected = spec.DEFAULT_STYLE.velocity_scale_m_per_mps * alpha_np(J, d / r[:, None], eps=0.0)
                assert (m.color.b, m.color.r) == pytest.approx((1.0, 0.1))
            else:
                expected = spec.DEFAULT_STYLE.force_scale_m_per_n * beta_np(J, d / r[:, None], eps=0.0)
                assert (m.color.r, m.color.b) == pytest.approx((0.9, 0.1))
                if np.max(expected) >= spec.DEFAULT_STYLE.max_axis_m:
                    continue  # a capped axis: drawn shorter than the ellipse
                checked_force += 1
            np.testing.assert_allclose(r, expected, rtol=1e-6)
        if topic == spec.TOPIC_ARM:
            arm_times.append(t_log)
    for topic, n in summary["added"].items():
        assert counts.get(topic, 0) == n, topic
    assert checked_force >= counts[spec.TOPIC_ELLIPSES] // 2
    # 30 Hz of bag time from the first state to the end of the bag
    with AnyReader([src]) as r:
        end = r.end_time
    first = int(state_times[0])
    assert arm_times[0] == first
    np.testing.assert_allclose(np.diff(arm_times), 1e9 / 30, atol=1.0)
    assert len(arm_times) == math.floor((end - first) / (1e9 / 30)) + 1
    assert counts[spec.TOPIC_ELLIPSES] == len(arm_times)
    assert counts[vbag.TOPIC_PLANNED_STATES] == sum(1 for _, s in statuses if s["reference"] is not None) > 10
    # the plan: one array at the trajectory's bag time, DELETEALL, the path and 8 arms from its samples
    (plan,) = [dec for topic, _, t, dec in msgs if topic == spec.TOPIC_PLAN and t == plan_t]
    kinds = [(m.ns, m.action) for m in plan.markers]
    assert kinds[0][1] == spec.DELETEALL and kinds[1] == ("plan_path", spec.ADD)
    path = np.array([[p.x, p.y] for p in plan.markers[1].points])
    np.testing.assert_allclose(path[0], traj_fk[0, -1], atol=1e-12)
    np.testing.assert_allclose(path[-1], traj_fk[-1, -1], atol=1e-12)
    assert np.min(np.linalg.norm(traj_fk[None, :, -1, :] - path[:, None, :], axis=2), axis=1).max() < 1e-12
    arms = [m for m in plan.markers if m.ns == "plan_arms"]
    assert len(arms) == spec.DEFAULT_STYLE.plan_arm_poses
    for a in arms:
        xy = np.array([[p.x, p.y] for p in a.points])
        assert np.min(np.abs(traj_fk - xy[None]).max(axis=(1, 2))) < 1e-12  # the arm at one of the samples
    np.testing.assert_allclose([[p.x, p.y] for p in arms[-1].points], traj_fk[-1], atol=1e-12)


def _walk(msg: Any, path: str) -> Any:
    """Follow a Foxglove message path's fields and indices (``.a.b[2]``) through a decoded message."""
    value = msg
    for part in path.strip(".").split("."):
        name, _, index = part.partition("[")
        value = getattr(value, name)
        if index:
            value = value[int(index.rstrip("]"))]
    return value


def test_the_layout_names_only_topics_and_paths_of_a_bag_with_markers(
        bags: tuple[Path, Path, dict[str, Any]]) -> None:
    _, dst, _ = bags
    layout = json.loads(spec.LAYOUT_FILE.read_text())
    panels = layout["configById"]

    def ids(node: Any) -> list[str]:
        return [node] if isinstance(node, str) else ids(node["first"]) + ids(node["second"])

    assert sorted(ids(layout["layout"])) == sorted(panels)  # every panel placed, none missing
    decoded: dict[str, tuple[str, Any]] = {}
    for topic, schema, _, dec in mcap_decoded(dst):
        decoded.setdefault(topic, (schema, dec))  # the first message of each topic
    (scene,) = [v for k, v in panels.items() if k.startswith("3D!")]
    assert scene["followTf"] == spec.FRAME_ID
    assert sorted(scene["topics"]) == sorted(spec.MARKER_TOPICS)
    for topic in scene["topics"]:
        assert decoded[topic][0] == "visualization_msgs/msg/MarkerArray"
    types = {"/joint_states": "sensor_msgs/msg/JointState", "/sea/torque_command": "sensor_msgs/msg/JointState",
             vbag.TOPIC_PLANNED_STATES: "sensor_msgs/msg/JointState", "/planner/result": "std_msgs/msg/String"}
    n_paths = 0
    for key, cfg in panels.items():
        if key.startswith("Plot!"):
            paths = [(p["value"], float) for p in cfg["paths"]]
        elif key.startswith("RawMessages!"):
            paths = [(cfg["topicPath"], str)]
        else:
            continue
        for path, leaf in paths:
            topic = max((t for t in decoded if path == t or path.startswith(t + ".")), key=len)
            schema, msg = decoded[topic]
            assert schema == types[topic], path
            assert isinstance(_walk(msg, path[len(topic):]), leaf), path
            n_paths += 1
    assert n_paths == 6 + 9 + 1  # q planned/measured, tau planned/commanded/measured per joint, the result


def test_the_rendered_scene_shows_the_arm_and_both_ellipses(bags: tuple[Path, Path, dict[str, Any]],
                                                           tmp_path: Path) -> None:
    import matplotlib.image as mpimg

    _, dst, _ = bags
    out = tmp_path / "scene.png"
    at = EXEC_S + 0.5 * PLAN_S  # mid-motion
    info = render.render(dst, out, at_s=at)
    assert (info["n_arm"], info["n_ellipses"], info["n_plan"]) == (2, 2, 1 + spec.DEFAULT_STYLE.plan_arm_poses)
    assert info["arm_t_s"] <= info["at_s"] < info["arm_t_s"] + 1 / 30 + 1e-6
    img = mpimg.imread(out)[..., :3]
    h, w = img.shape[:2]
    assert 500 < h < 900 and 500 < w < 900, (h, w)

    def near(rgb: tuple[float, float, float, float]) -> int:
        return int(np.count_nonzero(np.all(np.abs(img - np.array(rgb[:3])) < 0.12, axis=-1)))

    blue, red = near(spec.VELOCITY_COLOR), near(spec.FORCE_COLOR)
    dark = int(np.count_nonzero(np.all(img < 0.25, axis=-1)))
    assert blue > 300 and red > 300, (blue, red)
    assert dark > 300
    assert blue + red < 0.2 * h * w  # lines, not filled areas
    # several times: panels side by side, each the markers of its own time
    two = render.render(dst, tmp_path / "two.png", at_s=[0.1, at])
    assert [round(pn["at_s"], 6) for pn in two["panels"]] == [0.1, at]
    assert two["panels"][0]["n_plan"] == 0  # before the trajectory arrived (bag time 0.2 s)
    assert mpimg.imread(tmp_path / "two.png").shape[1] > 1.8 * w


def test_bad_input_gives_one_line_errors(bags: tuple[Path, Path, dict[str, Any]], tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    _, dst, _ = bags
    for main, args, what in (
        (vbag.main, [str(tmp_path / "nope"), str(tmp_path / "out")], "no such bag"),
        (vbag.main, [str(dst), str(dst)], "exists already"),
        (vbag.main, [str(dst), str(tmp_path / "again")], "already has"),
        (vbag.main, [str(dst), str(tmp_path / "r"), "--rate-hz", "0"], "rate_hz"),
        (vbag.main, [str(REPO / "README.md"), str(tmp_path / "r")], "cannot read bag"),
        (render.main, [str(REPO / "README.md"), str(tmp_path / "x.png")], "cannot read bag"),
        (render.main, [str(dst), str(tmp_path / "x.png"), "--at", "99"], "outside the bag"),
        (render.main, [str(bags[0]), str(tmp_path / "x.png")], "has no /purpose/markers/arm"),
    ):
        assert main(args) == 2, args
        err = capsys.readouterr().err
        assert what in err and err.count("\n") == 1, (args, err)
    assert not (tmp_path / "again").exists() and not (tmp_path / "r").exists()
    # the installed entry point: the same one line, no traceback
    p = subprocess.run([sys.executable, "-m", "purpose_viz.bag", str(tmp_path / "nope"), str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert p.returncode == 2 and "no such bag" in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_replace_redraws_and_an_sqlite_source_converts(bags: tuple[Path, Path, dict[str, Any]],
                                                       tmp_path: Path) -> None:
    _, dst, summary = bags
    again = vbag.add_markers(dst, tmp_path / "again", replace=True)
    assert again["replaced_topics"] == sorted(vbag.ADDED_TOPICS)
    assert again["added"] == summary["added"]
    # an sqlite3 source (ros2 bag's default storage) becomes an MCAP bag with the same messages
    src = tmp_path / "sqlite_src"
    write_source(src, StoragePlugin.SQLITE3, states_s=0.3)
    s = vbag.add_markers(src, tmp_path / "from_sqlite")
    assert sorted(m for m in _all(tmp_path / "from_sqlite") if m[0] not in vbag.ADDED_TOPICS) == sorted(_all(src))
    assert s["added"][spec.TOPIC_ARM] == math.floor((0.3 - 1e-3) * 30) + 1


def test_a_bag_without_joint_states_draws_the_status_pose(tmp_path: Path) -> None:
    Str = TS.types["std_msgs/msg/String"]
    src = tmp_path / "status_only"
    w = Writer(src, version=9, storage_plugin=StoragePlugin.MCAP)
    w.open()
    c = w.add_connection("/tracker/status", "std_msgs/msg/String", typestore=TS)
    q = np.array([0.4, -0.3, 0.9])
    for k, measured in enumerate([None, q.tolist(), q.tolist(), "bad"]):
        text = json.dumps({"stamp_s": 100.0 + k, "measured": None if measured is None else
                           ({"q_rad": measured} if measured != "bad" else {"q_rad": [1, 2]})})
        w.write(c, T0_NS + k * 10**9, TS.serialize_cdr(Str(data=text), "std_msgs/msg/String"))
    w.close()
    s = vbag.add_markers(src, tmp_path / "dst", rate_hz=1.0)
    assert s["measured_source"] == "/tracker/status"
    assert s["skipped"]["status_bad"] == 1  # the last pose (2 angles) is refused and skipped
    arms = [(t, d) for topic, _, t, d in mcap_decoded(tmp_path / "dst", [spec.TOPIC_ARM])]
    assert [t for t, _ in arms] == [T0_NS + 10**9, T0_NS + 2 * 10**9]
    for _, d in arms:
        np.testing.assert_allclose([[p.x, p.y] for p in d.markers[0].points], fk_chain(q), atol=1e-12)
    assert arms[0][1].markers[0].header.stamp.sec == 101  # the status' stamp_s


def test_joint_order_goes_by_name() -> None:
    q = np.array([0.1, 0.2, 0.3])
    np.testing.assert_array_equal(vbag._ordered(["joint3", "joint1", "joint2"], q[[2, 0, 1]]), q)
    with pytest.raises(markers.InvalidPose):
        vbag._ordered(["a", "b", "c"], q)
