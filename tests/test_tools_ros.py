"""The ros2-style tools and the recorder against a live publisher process (purpose_tools.demo_publisher).

Every process runs on loopback DDS in its own domain (66: inspection, 67: recording) so it never
sees another test's graph.
"""

from __future__ import annotations

import json
import queue
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from _child_lines import ChildLines
from _child_lines import stop_child as _stop
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from purpose_ros import localhost

pytestmark = pytest.mark.graph

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = REPO / "scripts"
PY = sys.executable
INSPECT_DOMAIN = 66
RECORD_DOMAIN = 67
N_RECORDED = 3000  # joint states published at 1 kHz during the recording test


def _start(args: list[str], domain: int) -> tuple[subprocess.Popen[str], ChildLines]:
    proc = subprocess.Popen(
        [PY, *args],
        cwd=REPO,
        env=localhost.child_env(domain_id=domain),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    return proc, ChildLines(proc)


def tool(
    script: str, *args: str, domain: int = INSPECT_DOMAIN, timeout_s: float = 30.0
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [PY, str(SCRIPTS / script), *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        env=localhost.child_env(domain_id=domain),
        timeout=timeout_s,
    )


@pytest.fixture(scope="module")
def publisher() -> Iterator[subprocess.Popen[str]]:
    proc, out = _start(["-m", "purpose_tools.demo_publisher"], INSPECT_DOMAIN)
    try:
        out.wait_for("ready", 20.0)
        yield proc
    finally:
        assert _stop(proc) == 0


def test_topic_list_shows_the_publishers_topics_with_types(publisher: subprocess.Popen[str]) -> None:
    res = tool("ros2_topic.py", "list", "-t")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    for expected in (
        "/joint_states [sensor_msgs/msg/JointState]",
        "/demo/status [std_msgs/msg/String]",
        "/demo/trajectory [trajectory_msgs/msg/JointTrajectory]",
        "/rosout [rcl_interfaces/msg/Log]",
    ):
        assert expected in lines
    assert lines == sorted(lines)


def test_topic_info_verbose_names_the_node_and_qos(publisher: subprocess.Popen[str]) -> None:
    res = tool("ros2_topic.py", "info", "/demo/trajectory", "-v")
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("Type: trajectory_msgs/msg/JointTrajectory")
    assert "Publisher count: 1" in res.stdout and "Node name: demo_publisher" in res.stdout
    assert "Durability: TRANSIENT_LOCAL" in res.stdout and "Reliability: RELIABLE" in res.stdout


def test_echo_once_prints_every_field_as_yaml(publisher: subprocess.Popen[str]) -> None:
    res = tool("ros2_topic.py", "echo", "/joint_states", "--once")
    assert res.returncode == 0, res.stderr
    assert res.stdout.endswith("---\n") and res.stdout.count("---\n") == 1
    msg = yaml.safe_load(res.stdout.removesuffix("---\n"))
    assert list(msg) == ["header", "name", "position", "velocity", "effort"]
    assert msg["name"] == ["joint1", "joint2", "joint3"]
    assert msg["header"]["stamp"]["sec"] > 1_600_000_000 and len(msg["position"]) == 3
    # The demo's position is (sin t, cos t, ...): a point on the unit circle.
    assert msg["position"][0] ** 2 + msg["position"][1] ** 2 == pytest.approx(1.0, abs=1e-9)


def test_echo_gets_the_latched_trajectory_and_a_nested_field(publisher: subprocess.Popen[str]) -> None:
    res = tool("ros2_topic.py", "echo", "/demo/trajectory", "--once", "--field", "points.1.positions")
    assert res.returncode == 0, res.stderr
    assert yaml.safe_load(res.stdout.removesuffix("---\n")) == [0.1, 0.2, 0.3]


def test_echo_json_string_prints_the_json_as_is(publisher: subprocess.Popen[str]) -> None:
    res = tool("ros2_topic.py", "echo", "/demo/status", "--count", "2")
    assert res.returncode == 0, res.stderr
    blocks = res.stdout.split("---\n")
    assert len(blocks) == 3 and blocks[2] == ""
    first, second = (json.loads(b.removeprefix("data: ")) for b in blocks[:2])
    assert first["state"] == "idle" and second["seq"] == first["seq"] + 1


def test_hz_reads_the_publishers_rate(publisher: subprocess.Popen[str]) -> None:
    res = tool("ros2_topic.py", "hz", "/joint_states", "--duration", "3")
    assert res.returncode == 0, res.stderr
    rates = re.findall(
        r"average rate: ([0-9.]+)\n\tmin: [0-9.]+s max: [0-9.]+s std dev: [0-9.]+s window: (\d+)", res.stdout
    )
    assert len(rates) >= 2
    rate, window = float(rates[-1][0]), int(rates[-1][1])
    # The demo publishes every due 1 kHz tick by the wall clock, so the mean over 3 s is ~1000 Hz
    # even if single ticks come late; the bounds only reject a wrong computation (1 Hz, 1e6 Hz).
    assert 700.0 < rate < 1300.0
    assert window > 1500


def test_unknown_topic_is_a_clear_error(publisher: subprocess.Popen[str]) -> None:
    res = tool("ros2_topic.py", "--wait", "1", "echo", "/no/such/topic", "--once")
    assert res.returncode == 1
    assert "error: topic /no/such/topic not found" in res.stderr and "Traceback" not in res.stderr


def test_node_list_and_info(publisher: subprocess.Popen[str]) -> None:
    res = tool("ros2_node.py", "list")
    assert res.returncode == 0, res.stderr
    assert "/demo_publisher" in res.stdout.splitlines()
    assert "_ros2" not in res.stdout  # the tool's own hidden node is not listed
    res = tool("ros2_node.py", "info", "/demo_publisher")
    assert res.returncode == 0, res.stderr
    assert "    /joint_states: sensor_msgs/msg/JointState" in res.stdout
    assert res.stdout.index("Publishers:") < res.stdout.index("/demo/trajectory")
    res = tool("ros2_node.py", "--wait", "1", "info", "/nobody")
    assert res.returncode == 1 and "error: node /nobody not found" in res.stderr


def test_recorder_loses_nothing_and_the_bag_is_complete_after_sigint(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    # The publisher starts first: its latched trajectory must still reach the late recorder.
    pub, pub_out = _start(
        ["-m", "purpose_tools.demo_publisher", "--count", str(N_RECORDED), "--wait-subscriber"], RECORD_DOMAIN
    )
    rec = None
    try:
        pub_out.wait_for("ready", 20.0)
        rec, rec_out = _start([str(SCRIPTS / "record.py"), "--out", str(bag)], RECORD_DOMAIN)
        rec_out.wait_for("recording /joint_states", 20.0)
        line = pub_out.wait_for("published /joint_states", 30.0)
        assert line.split()[-1] == str(N_RECORDED)
        # The last messages may still be in flight: wait (with a deadline) until the recorder has
        # written them all to its bag (it closes a chunk and hands it to the OS every 0.5 s), read
        # from the live file the way bag_recover reads it, then stop it.
        seen = _wait_for_recorded(bag, "/joint_states", N_RECORDED, timeout_s=15.0)
        assert seen == N_RECORDED, f"the recorder's bag holds {seen} of {N_RECORDED} /joint_states after 15 s"
        assert _stop(rec) == 0
        rec_out.wait_for(" closed: ", 5.0)
        report = "".join(rec_out.seen) + "".join(iter_queue(rec_out.lines))
    finally:
        if rec is not None and rec.poll() is None:
            _stop(rec)
        assert _stop(pub) == 0

    counts = dict(re.findall(r"^\s+(/\S+)\s+\S+\s+(\d+)$", report, flags=re.M))
    assert int(counts["/joint_states"]) == N_RECORDED
    assert int(counts["/demo/trajectory"]) == 1
    assert f"/joint_states: {N_RECORDED} stamps, step 1.000 ms: 0 gaps, 0 missing" in report
    # The publisher's own count (its /sea/diagnostics counters.steps, as the driver reports it).
    found = re.search(
        r"counters.steps: (\d+) published between its first and last report, (\d+) recorded "
        r"\((-?\d+) lost\)",
        report,
    )
    assert found is not None, report
    assert int(found[1]) == int(found[2]) > N_RECORDED // 2 and found[3] == "0"

    info = tool("bag_info.py", str(bag), "--verify", "--json", domain=RECORD_DOMAIN)
    assert info.returncode == 0, info.stderr
    facts = json.loads(info.stdout)
    by_topic = {t["topic"]: t for t in facts["topics"]}
    assert facts["storage_id"] == "mcap" and facts["verify"]["ok"]
    assert by_topic["/joint_states"]["count"] == N_RECORDED and by_topic["/demo/trajectory"]["count"] == 1
    assert by_topic["/demo/status"]["count"] >= 20  # 10 Hz for over 3 s
    assert all(t["offered_qos_profiles"] >= 1 for t in facts["topics"])

    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        conns = {c.topic: c for c in reader.connections}
        ext: Any = conns["/demo/trajectory"].ext
        assert ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"
        assert "float64[] position" in conns["/joint_states"].msgdef.data  # definitions are embedded
        stamps, effort = [], []
        for conn, _t, data in reader.messages(connections=[conns["/joint_states"]]):
            msg: Any = reader.deserialize(data, conn.msgtype)
            stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
            effort.append(msg.effort[0])
    # The demo's effort[0] is its message counter: every one arrived, in order.
    np.testing.assert_array_equal(effort, np.arange(N_RECORDED, dtype=float))
    assert np.all(np.diff(stamps) == 1_000_000)


def _recorded(bag: Path, topic: str) -> int:
    """Messages of ``topic`` in the flushed chunks of a bag still being written (0 before any)."""
    from purpose_tools import bag_recover

    files = list(bag.glob("*.mcap"))
    if len(files) != 1:
        return 0
    scan = bag_recover.Scan(files[0])
    n = 0
    for item in scan.items():
        if isinstance(item, bag_recover.Message) and scan.channels[item.channel_id].topic == topic:
            n += 1
    return n


def _wait_for_recorded(bag: Path, topic: str, n: int, timeout_s: float) -> int:
    """Poll until the bag holds ``n`` messages of ``topic`` or ``timeout_s`` passes; the count seen."""
    end = time.monotonic() + timeout_s
    seen = _recorded(bag, topic)
    while seen < n and time.monotonic() < end:
        time.sleep(0.1)
        seen = _recorded(bag, topic)
    return seen


def iter_queue(q: queue.Queue[str]) -> Iterator[str]:
    while True:
        try:
            yield q.get(timeout=0.5)
        except queue.Empty:
            return
