"""Process level: `run_stack.py --markers --bag` records the marker node's topics, and every
marker message in the bag decodes with an independent reader (rosbags) into the arm the driver
measured: the arm's last link ends at the EE the bag's joint states put there (issue 17, item 1)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from purpose_ros.localhost import child_env

pytestmark = pytest.mark.graph

REPO = Path(__file__).resolve().parents[1]
DOMAIN_ID = 24  # this file's own


def test_run_stack_records_markers_that_decode_into_the_measured_arm(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader

    from purpose_robot.description import REFERENCE_ROBOT

    bag, summary = tmp_path / "bag", tmp_path / "summary.json"
    proc = subprocess.run([sys.executable, "scripts/run_stack.py", "--sim-time", "--markers", "--bag", str(bag),
                           "--no-analyze", "--summary-json", str(summary), "--domain-id", str(DOMAIN_ID)],
                          cwd=REPO, env=child_env(domain_id=DOMAIN_ID), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert json.loads(summary.read_text())["final_ee_error_m"] < 0.02
    counts: dict[str, int] = {}
    arms: list[tuple[int, np.ndarray]] = []
    states: list[tuple[int, np.ndarray]] = []
    urdf = ""
    with AnyReader([bag]) as reader:
        for conn, _stamp, raw in reader.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic == "/joint_states":
                if counts[conn.topic] % 20 == 0:  # a sample of the states is enough to compare with
                    msg = reader.deserialize(raw, conn.msgtype)
                    states.append((msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec, np.array(msg.position)))
                continue
            if not conn.topic.startswith("/purpose/markers/") and conn.topic != "/robot_description":
                continue
            msg = reader.deserialize(raw, conn.msgtype)  # every marker message decodes
            if conn.topic == "/robot_description":
                urdf = msg.data
            for m in getattr(msg, "markers", []):
                assert m.header.frame_id in ("world", "")  # DELETEALL carries no frame
                pts = np.array([[p.x, p.y, p.z] for p in m.points])
                assert np.all(np.isfinite(pts))
                if conn.topic == "/purpose/markers/arm" and m.ns == "arm_links":
                    arms.append((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, pts))
    for topic in ("/purpose/markers/arm", "/purpose/markers/ellipses", "/purpose/markers/plan", "/robot_description"):
        assert counts.get(topic, 0) >= 1, (topic, counts)
    assert "<robot" in urdf
    assert counts["/purpose/markers/arm"] >= 20  # 30 Hz over a run of several seconds
    # the last arm drawn (the arm at rest at the end) ends where the last measured state puts the EE
    _, pts = arms[-1]
    _, q_last = states[-1]
    # the planar arm's forward kinematics written out (q = 0 hangs along -y), not the code's
    angles = np.cumsum(q_last)
    lengths = np.array([link.length_m for link in REFERENCE_ROBOT.links])
    ee = np.array([np.sum(lengths * np.sin(angles)), -np.sum(lengths * np.cos(angles))])
    assert np.linalg.norm(pts[-1, :2] - ee) < 2e-3, (pts[-1], ee)
    assert abs(pts[0, 0]) < 1e-12 and abs(pts[0, 1]) < 1e-12  # the base at the origin of world
