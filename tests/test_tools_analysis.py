"""analyze_bag.py and bag_info.py on a synthetic bag written with rosbags: known plan, known
measurement, so the metrics have known answers (no ROS processes)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from purpose_robot.description import REFERENCE_ROBOT
from purpose_robot.model import arm_model

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = REPO / "scripts"

from purpose_tools import analyze_bag  # noqa: E402
from purpose_tools import bag_analysis as ba  # noqa: E402
from purpose_tools import bag_loss as loss  # noqa: E402

TS = get_typestore(Stores.ROS2_JAZZY)
T_PLAN_S = 1.0
DT_S = 1e-3
START_NS = 1_800_000_000_000_000_000  # execution start on the bag clock
Q0 = np.array([0.0, 0.2, 0.1])
QT = np.array([1.0, 1.2, 0.6])
OFFSET_RAD = np.array([0.0, 0.01, -0.015])  # measured = planned + offset
CMD_BIAS_NM = 0.5  # commanded = feedforward + bias
MEAS_GAIN = 1.1  # measured torque = gain * feedforward


def plan_at(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smoothstep rest-to-rest plan: q (n,3), qd (n,3), feedforward (n,3)."""
    s = np.clip(t_s / T_PLAN_S, 0.0, 1.0)[:, None]
    inside = ((t_s >= 0) & (t_s <= T_PLAN_S))[:, None]
    q = Q0 + (QT - Q0) * (3 * s**2 - 2 * s**3)
    qd = (QT - Q0) * (6 * s - 6 * s**2) / T_PLAN_S * inside
    tt = np.clip(t_s, 0.0, T_PLAN_S)
    tau = np.column_stack([10 + 5 * tt, -3 + 0 * tt, 2 * np.sin(np.pi * tt)])
    return q, qd, tau


def _time(t_ns: int) -> Any:
    return TS.types["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)


def _header(t_ns: int) -> Any:
    return TS.types["std_msgs/msg/Header"](stamp=_time(t_ns), frame_id="")


def write_bag(
    path: Path,
    with_status: bool = True,
    latency_ns: int = 0,
    post_s: float = 0.5,
    tracker_fields: bool = False,
) -> dict[str, int]:
    """The synthetic recording; returns the message count per topic.

    The plan arrives 0.3 s before execution starts; torque commands run the whole time (so only
    the tracker status gives the right start) unless ``with_status`` is False, in which case
    commands start with the execution. Every message is received ``latency_ns`` after its stamp.
    """
    JS = TS.types["sensor_msgs/msg/JointState"]
    JT = TS.types["trajectory_msgs/msg/JointTrajectory"]
    JTP = TS.types["trajectory_msgs/msg/JointTrajectoryPoint"]
    Dur = TS.types["builtin_interfaces/msg/Duration"]
    Str = TS.types["std_msgs/msg/String"]
    names = ["joint1", "joint2", "joint3"]
    counts: dict[str, int] = {}
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conns = {
        topic: writer.add_connection(topic, typ, typestore=TS)
        for topic, typ in (
            ("/planner/trajectory", "trajectory_msgs/msg/JointTrajectory"),
            ("/joint_states", "sensor_msgs/msg/JointState"),
            ("/sea/torque_command", "sensor_msgs/msg/JointState"),
            ("/tracker/status", "std_msgs/msg/String"),
            ("/planner/request", "std_msgs/msg/String"),
        )
    }

    def put(topic: str, t_ns: int, msg: object) -> None:
        writer.write(conns[topic], t_ns + latency_ns, TS.serialize_cdr(msg, msg.__msgtype__))  # type: ignore[attr-defined]
        counts[topic] = counts.get(topic, 0) + 1

    t_plan = np.arange(int(round(T_PLAN_S / DT_S)) + 1) * DT_S
    q, qd, tau = plan_at(t_plan)
    points = [
        JTP(
            positions=q[k],
            velocities=qd[k],
            accelerations=np.zeros(3),
            effort=tau[k],
            time_from_start=Dur(sec=int(t // 1), nanosec=int(round((t % 1) * 1e9))),
        )
        for k, t in enumerate(t_plan)
    ]
    put(
        "/planner/request",
        START_NS - 400_000_000,
        Str(data=json.dumps({"request_id": "r1", "task": "strong"})),
    )
    put(
        "/planner/trajectory", START_NS - 300_000_000, JT(header=_header(0), joint_names=names, points=points)
    )
    # Joint order in the states is scrambled on purpose: the analysis must go by name.
    order = [2, 0, 1]
    for k in range(-400, int(round((T_PLAN_S + post_s) / DT_S)) + 1):
        t_ns = START_NS + k * 1_000_000
        qk, qdk, tauk = plan_at(np.array([k * DT_S]))
        inside = 0 <= k * DT_S <= T_PLAN_S
        meas_tau = MEAS_GAIN * tauk[0] if inside else np.zeros(3)
        put(
            "/joint_states",
            t_ns,
            JS(
                header=_header(t_ns),
                name=[names[i] for i in order],
                position=(qk[0] + OFFSET_RAD)[order],
                velocity=qdk[0][order],
                effort=meas_tau[order],
            ),
        )
        if with_status or k >= 0:
            put(
                "/sea/torque_command",
                t_ns,
                JS(
                    header=_header(t_ns),
                    name=names,
                    position=np.zeros(0),
                    velocity=np.zeros(0),
                    effort=tauk[0] + CMD_BIAS_NM,
                ),
            )
        if with_status and k % 20 == (7 if tracker_fields else 0):
            state = "executing" if 0 <= k * DT_S < T_PLAN_S else ("idle" if k < 0 else "holding")
            status: dict[str, object] = {"state": state}
            if tracker_fields:  # as purpose_control's node: stamp of the state, time into the plan
                status["stamp_s"] = t_ns * 1e-9
                status["trajectory"] = {"t_s": k * DT_S} if state == "executing" else None
            put("/tracker/status", t_ns, Str(data=json.dumps(status)))
    writer.close()
    return counts


def fk(q: np.ndarray) -> np.ndarray:
    """Seed eq. (1), written out independently of purpose_robot.model."""
    lengths = [link.length_m for link in REFERENCE_ROBOT.links]
    a = np.cumsum(q, axis=-1)
    return np.stack(
        [
            sum(lengths[i] * np.sin(a[..., i]) for i in range(3)),
            -sum(lengths[i] * np.cos(a[..., i]) for i in range(3)),
        ],
        axis=-1,
    )


def ee_speed(q: np.ndarray, qd: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """|J(q) qd| by a central difference of fk along qd."""
    return np.linalg.norm((fk(q + h * qd) - fk(q - h * qd)) / (2 * h), axis=-1)


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, int]]:
    path = tmp_path_factory.mktemp("synthetic") / "bag"
    return path, write_bag(path)


def test_analyze_bag_metrics_and_plot(bag: tuple[Path, dict[str, int]], tmp_path: Path) -> None:
    path, _ = bag
    png, out_json = tmp_path / "analysis.png", tmp_path / "metrics.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(SCRIPTS / "analyze_bag.py"),
            str(path),
            "--plot",
            str(png),
            "--json",
            str(out_json),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "tracking error" in proc.stdout and "EE speed" in proc.stdout
    assert png.stat().st_size > 50_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    m = json.loads(out_json.read_text())

    assert m["task"] == "strong" and m["start_source"] == "tracker_status"
    assert m["planned_duration_s"] == pytest.approx(T_PLAN_S, abs=1e-9)
    # measured = planned + a constant offset, on the same 1 ms grid: the error is the offset.
    np.testing.assert_allclose(m["tracking_rms_rad"], np.abs(OFFSET_RAD), atol=1e-9)
    np.testing.assert_allclose(m["tracking_max_abs_rad"], np.abs(OFFSET_RAD), atol=1e-9)
    np.testing.assert_allclose(m["speed_tracking_rms_rad_s"], 0.0, atol=1e-9)
    assert m["executing_s"] == pytest.approx(T_PLAN_S, abs=1e-9)

    # Torques: tau1 = 10 + 5t, tau2 = -3, tau3 = 2 sin(pi t) on [0, 1].
    ff, cmd, meas = m["torque_feedforward"], m["torque_command"], m["torque_measured"]
    np.testing.assert_allclose(ff["peak_abs_nm"], [15.0, 3.0, 2.0], atol=1e-9)
    np.testing.assert_allclose(cmd["peak_abs_nm"], [15.5, 2.5, 2.5], atol=1e-9)
    np.testing.assert_allclose(meas["peak_abs_nm"], [16.5, 3.3, 2.2], atol=1e-9)
    rms_exact = [math.sqrt(100 + 50 + 25 / 3), 3.0, math.sqrt(2.0)]  # sqrt of the integral mean
    np.testing.assert_allclose(ff["rms_nm"], rms_exact, rtol=2e-3)
    np.testing.assert_allclose(meas["rms_nm"], MEAS_GAIN * np.array(rms_exact), rtol=2e-3)

    # EE figures against an independent forward kinematics.
    err = np.linalg.norm(fk(QT + OFFSET_RAD) - fk(QT))
    assert m["ee_error_at_plan_end_m"] == pytest.approx(err, abs=1e-9)
    assert m["ee_error_final_m"] == pytest.approx(err, abs=1e-9)
    assert err > 1e-3  # the offset is visible at the EE
    t = np.arange(0, T_PLAN_S + 1e-9, DT_S)
    q, qd, _ = plan_at(t)
    assert m["ee_speed_max_planned_m_s"] == pytest.approx(ee_speed(q, qd).max(), rel=1e-6)
    assert m["ee_speed_max_measured_m_s"] == pytest.approx(ee_speed(q + OFFSET_RAD, qd).max(), rel=1e-6)
    assert m["ee_speed_planned_at_end_m_s"] == pytest.approx(0.0, abs=1e-9)
    # Joint 3 sits 0.015 rad off (inside the 0.02 rad tolerance): it settles before the plan ends.
    assert 0.5 < m["settling_time_s"] <= T_PLAN_S


def test_start_falls_back_to_the_first_torque_command(tmp_path: Path) -> None:
    path = tmp_path / "bag"
    write_bag(path, with_status=False)
    rec = analyze_bag.build_recording(analyze_bag.read_bag(path))
    assert rec.start_source == "first_torque_command"
    assert rec.t_origin_ns == START_NS and rec.t_start_s == 0.0
    m = ba.compute_metrics(rec, arm_model())
    np.testing.assert_allclose(m["tracking_rms_rad"], np.abs(OFFSET_RAD), atol=1e-9)


def test_receive_latency_does_not_shift_the_alignment(tmp_path: Path) -> None:
    """The status is timed by the last joint state's stamp, not by its (late) receive time."""
    path = tmp_path / "bag"
    write_bag(path, latency_ns=700_000)
    rec = analyze_bag.build_recording(analyze_bag.read_bag(path))
    assert rec.start_source == "tracker_status" and rec.t_origin_ns == START_NS
    m = ba.compute_metrics(rec, arm_model())
    np.testing.assert_allclose(m["tracking_rms_rad"], np.abs(OFFSET_RAD), atol=1e-9)


def test_start_from_the_trackers_own_stamp_and_time_into_the_plan(tmp_path: Path) -> None:
    """The first "executing" status comes 7 ms into the plan; stamp_s - trajectory.t_s is the start."""
    path = tmp_path / "bag"
    write_bag(path, tracker_fields=True, latency_ns=300_000)
    rec = analyze_bag.build_recording(analyze_bag.read_bag(path))
    assert rec.start_source == "tracker_status.stamp_s-trajectory.t_s"
    assert abs(rec.t_origin_ns - START_NS) < 1_000  # float seconds since the epoch: < 1 us
    m = ba.compute_metrics(rec, arm_model())
    np.testing.assert_allclose(m["tracking_rms_rad"], np.abs(OFFSET_RAD), atol=1e-5)


def test_only_the_window_around_the_plan_is_read(tmp_path: Path) -> None:
    path = tmp_path / "bag"
    write_bag(path, post_s=4.0)
    rec = analyze_bag.build_recording(analyze_bag.read_bag(path))
    assert rec.meas_t_s[-1] == pytest.approx(T_PLAN_S + analyze_bag.ANALYSIS_POST_S, abs=1.5e-3)
    assert rec.meas_t_s[0] == pytest.approx(-0.4, abs=1e-9)  # all of the 0.4 s before the start (< 1 s)


def test_misaligned_start_shows_up_as_tracking_error(bag: tuple[Path, dict[str, int]]) -> None:
    """The alignment matters: starting the plan 0.1 s late gives a large error (the check is live)."""
    path, _ = bag
    rec = analyze_bag.build_recording(analyze_bag.read_bag(path))
    rec.t_start_s += 0.1
    m = ba.compute_metrics(rec, arm_model())
    assert max(m["tracking_rms_rad"]) > 0.05


def test_bag_without_plan_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "empty"
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    writer.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=TS)
    writer.close()
    proc = subprocess.run(
        [sys.executable, str(SCRIPTS / "analyze_bag.py"), str(path)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1
    assert "no /planner/trajectory message" in proc.stderr and "Traceback" not in proc.stderr


def test_bag_info_counts_match_what_was_written(bag: tuple[Path, dict[str, int]]) -> None:
    path, counts = bag
    proc = subprocess.run(
        [sys.executable, str(SCRIPTS / "bag_info.py"), str(path), "--verify", "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    facts = json.loads(proc.stdout)
    assert facts["storage_id"] == "mcap" and facts["messages"] == sum(counts.values())
    assert {t["topic"]: t["count"] for t in facts["topics"]} == counts
    assert facts["verify"]["ok"]
    assert facts["duration_ns"] == (int(round((T_PLAN_S + 0.5) / DT_S)) + 400) * 1_000_000


def test_loss_check_counts_missing_stamps_and_seq() -> None:
    stamps = np.arange(1000) * 1_000_000
    kept = np.delete(stamps, [10, 11, 500])  # 2 gaps, 3 messages missing
    rep = loss.sequence_gaps(kept)
    assert rep is not None and (rep.gaps, rep.missing, rep.non_increasing) == (2, 3, 0)
    assert rep.step == pytest.approx(1e6)
    rep = loss.sequence_gaps([0, 1, 2, 3, 3, 4, 5, 9, 10, 11, 12], step=1)
    assert rep is not None and (rep.gaps, rep.missing, rep.non_increasing) == (1, 3, 1)
    assert loss.sequence_gaps([1, 2, 3]) is None


def test_counter_check_compares_the_publishers_count_with_the_recorded_stamps() -> None:
    t0_ns = 1_797_000_000_123_000_000
    stamps = t0_ns + np.arange(2000) * 1_000_000
    # A report after every 10th state: stamp of that state (float seconds), states published so far.
    reports = [
        ((t0_ns + (k - 1) * 1_000_000) * 1e-9, {"steps": k, "deadline_misses": k // 500})
        for k in range(10, 2001, 10)
    ]
    check = loss.counter_check(reports, stamps)
    assert check is not None and (check.published, check.recorded, check.lost) == (1990, 1990, 0)
    assert check.other_increases == {"deadline_misses": 4}
    lost = np.delete(stamps, [5, 700, 701, 1500])  # one before the first report: not counted
    check = loss.counter_check(reports, lost)
    assert check is not None and (check.published, check.recorded, check.lost) == (1990, 1987, 3)
    assert loss.counter_check(reports[:1], stamps) is None


def test_cdr_stamp_and_string_are_read_without_deserialising() -> None:
    JS = TS.types["sensor_msgs/msg/JointState"]
    msg = JS(
        header=_header(1_234_567_890_123),
        name=["a"],
        position=np.ones(1),
        velocity=np.zeros(0),
        effort=np.zeros(0),
    )
    assert (
        loss.cdr_header_stamp_ns(bytes(TS.serialize_cdr(msg, "sensor_msgs/msg/JointState")))
        == 1_234_567_890_123
    )
    Str = TS.types["std_msgs/msg/String"]
    data = bytes(TS.serialize_cdr(Str(data='{"seq": 41, "state": "idle"}'), "std_msgs/msg/String"))
    assert loss.cdr_string(data) == '{"seq": 41, "state": "idle"}' and loss.json_seq(data) == 41
    assert loss.json_seq(bytes(TS.serialize_cdr(Str(data="not json"), "std_msgs/msg/String"))) is None


def test_analyze_bag_adds_the_markers_to_a_copy(bag: tuple[Path, dict[str, int]], tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """``--add-markers DST``: DST holds every source message plus the marker topics; a DST that
    exists already is refused with one line and exit 2 (the source is untouched)."""
    from rosbags.highlevel import AnyReader

    from purpose_viz import bag as viz_bag
    from purpose_viz import spec

    path, counts = bag
    dst = tmp_path / "with_markers"
    assert analyze_bag.main([str(path), "--no-report", "--add-markers", str(dst)]) == 0
    assert "markers:" in capsys.readouterr().out
    with AnyReader([dst]) as reader:
        per_topic: dict[str, int] = {}
        for conn, _, _ in reader.messages():
            per_topic[conn.topic] = per_topic.get(conn.topic, 0) + 1
    for topic, n in counts.items():
        assert per_topic.get(topic) == n, topic
    for topic in spec.MARKER_TOPICS:
        assert per_topic.get(topic, 0) > 0, topic
    assert set(per_topic) - set(counts) <= set(viz_bag.ADDED_TOPICS)

    assert analyze_bag.main([str(path), "--no-report", "--add-markers", str(dst)]) == 2
    err = capsys.readouterr().err
    assert "cannot add the markers" in err and "exists" in err and "Traceback" not in err
