"""Two hosts as deployed: ``run_stack.py --split-hosts`` puts the planner (and the orchestrator) in
network namespace purpose_ws, driver and tracker in purpose_rt, joined by a veth pair with
unicast-only Fast DDS (purpose_tools/netns.py, purpose_ros/split_hosts.py). Needs root and iproute2;
otherwise every test here skips with the reason. Domain id 75. Every test removes the namespaces
(also on failure) and checks that none is left.

Run as a script inside a namespace (``python -m purpose_ros.split_hosts tests/test_split_hosts.py
echo|ping``) it is the latency probe: a JointTrajectory of the strong plan's size sent across the
link and echoed back.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parent.parent

from purpose_ros import split_hosts  # noqa: E402
from purpose_tools import netns as _netns  # noqa: E402

DOMAIN_ID = 75
RUN_TIMEOUT_S = 420.0
CUT_S = 2.0
TARGET_TOLERANCE_M = 0.02
PROBE_POINTS = 2963  # the strong plan's trajectory points (its message: 403 kB)
PROBE_COUNT = 20


@pytest.fixture
def netns_clean():
    """Skip without namespaces; afterwards remove ours whatever happened, and check they are gone."""
    reason = _netns.unavailable_reason()
    if reason is not None:
        pytest.skip(f"--split-hosts needs network namespaces: {reason}")
    yield
    left = _netns.teardown()
    assert not left, left
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=False).stdout
    assert "purpose_ws" not in listed and "purpose_rt" not in listed, listed


def _cut(seconds: float) -> None:
    subprocess.run(["ip", "netns", "exec", "purpose_rt", "ip", "link", "set", "veth-rt", "down"], check=True)
    try:
        time.sleep(seconds)
    finally:
        # (a run that failed on the cut may have removed its namespaces already: nothing to bring up)
        if "purpose_rt" in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout:
            subprocess.run(["ip", "netns", "exec", "purpose_rt", "ip", "link", "set", "veth-rt", "up"], check=True)


def _wait_for_text(paths: list[Path], text: str, proc: subprocess.Popen[str], timeout_s: float) -> bool:
    """Until ``text`` is in one of the logs (the tracker logs to rt_host.log in the default layout,
    to tracker.log with --separate-loops)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        if any(p.exists() and text in p.read_text(errors="replace") for p in paths):
            return True
        time.sleep(0.02)
    return False


def _start_run(tmp_path: Path, *args: str) -> tuple[subprocess.Popen[str], Path, Path]:
    out = tmp_path / "run_stack.out"
    cmd = [sys.executable, str(REPO / "scripts" / "run_stack.py"), "--split-hosts", "--sim-time",
           "--domain-id", str(DOMAIN_ID), "--summary-json", str(tmp_path / "summary.json"),
           "--log-dir", str(tmp_path / "logs"), *args]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=out.open("w"), stderr=subprocess.STDOUT, text=True)
    return proc, out, tmp_path / "logs"


def _finish(proc: subprocess.Popen[str], out: Path) -> tuple[int, str]:
    try:
        rc = proc.wait(timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        pytest.fail("run_stack --split-hosts did not finish:\n" + out.read_text())
    text = out.read_text(errors="replace")
    print(text)
    return rc, text


@pytest.mark.graph
def test_strong_task_across_the_link_survives_a_cut_during_execution(tmp_path, netns_clean):
    bag = tmp_path / "bag"  # recorded on the real-time host: complete even while the link is cut
    proc, out, logs = _start_run(tmp_path, "--task", "strong", "--bag", str(bag), "--no-analyze")
    try:
        # Cut the link for 2 s once run_stack has seen the execution start (its "executing t=" line):
        # cut at the tracker's own "accepted", the status saying so may not have crossed yet, and
        # run_stack rightly fails a wait for it on a dead link.
        accepted = _wait_for_text([out], "executing t=", proc, RUN_TIMEOUT_S)
        if accepted:
            _cut(CUT_S)
    finally:
        rc, text = _finish(proc, out)
    assert accepted, text
    assert rc == 0, text
    assert "split-hosts check:" in text  # sockets checked per namespace
    s = json.loads((tmp_path / "summary.json").read_text())
    assert "planner" in s["exit_codes"] and "recorder" in s["exit_codes"], text
    assert set(s["exit_codes"].values()) == {0}, text  # driver + tracker, or the combined rt process
    assert s["measured_final_ee_error_m"] < TARGET_TOLERANCE_M, text  # after settling, link back
    # The driver got a command for every step through the cut: the tracker kept answering.
    assert s["deadline_misses"].get("driver.watchdog_trips") == 0, text
    # The orchestrator's own view has a hole where the link was cut (its streams and the tracker's
    # statuses are keep-last on the real-time host): judge the execution from the bag instead.
    metrics = tmp_path / "bag_metrics.json"
    ana = subprocess.run([sys.executable, str(REPO / "scripts" / "analyze_bag.py"), str(bag), "--json", str(metrics)],
                         cwd=REPO, capture_output=True, text=True, timeout=300)
    assert ana.returncode == 0, ana.stdout + ana.stderr
    m = json.loads(metrics.read_text())
    T = m["planned_duration_s"]
    print(f"across a {CUT_S} s cut (bag, real-time host): executed {m['executing_s']:.3f} s of {T:.3f} s, "
          f"tracking RMS {m['tracking_rms_rad']} rad, max {m['tracking_max_abs_rad']} rad, EE error at plan end "
          f"{m['ee_error_at_plan_end_m']:.2e} m, final {m['ee_error_final_m']:.2e} m")
    assert m["executing_s"] == pytest.approx(T, abs=0.05)
    assert m["n_measured_in_plan"] > 0.95 * T * 1000  # every 1 ms state recorded through the cut
    assert max(m["tracking_max_abs_rad"]) < 0.05
    assert m["ee_error_at_plan_end_m"] < TARGET_TOLERANCE_M and m["ee_error_final_m"] < TARGET_TOLERANCE_M


@pytest.mark.graph
def test_a_cut_during_planning_stops_the_run_naming_the_link(tmp_path, netns_clean):
    proc, out, logs = _start_run(tmp_path, "--task", "strong")
    try:
        sent = _wait_for_text([out], "sent request", proc, RUN_TIMEOUT_S)
        if sent:
            _cut(CUT_S)
    finally:
        rc, text = _finish(proc, out)
    assert sent, text
    assert rc == 1, text
    assert "the link between the hosts is down" in text and "purpose_rt" in text, text
    assert "planner's trajectory cannot reach the tracker" in text
    codes = next(line for line in text.splitlines() if line.startswith("exit codes: "))
    assert "planner 0" in codes and all(c.endswith(" 0") for c in codes[12:].split(", ")), codes  # all stopped


def _probe_cmd(host: str, *args: str) -> tuple[list[str], dict[str, str]]:
    placement = _netns.Placement(DOMAIN_ID, _PROFILES[0])
    placement.hosts["probe"] = host
    return placement.place("probe", [_netns.PYTHON, *args])


_PROFILES: list[Path] = []


@pytest.mark.graph
def test_planner_serves_again_after_the_link_returns_and_latency(tmp_path, netns_clean):
    """Planner on the workstation, requests from the real-time host (across the link): ok; with the
    link cut, a request gets a clear error; after it returns, ok again. Then the latency probe."""
    _netns.setup()
    _PROFILES[:] = [tmp_path / "profiles"]
    split_hosts.write_profiles(_PROFILES[0])
    procs: list[subprocess.Popen[bytes]] = []
    try:
        cmd, env = _probe_cmd("ws", "-m", "purpose_planner.node", "--ros-args", "-p", "warm_up_tasks:=[strong]")
        planner_log = (tmp_path / "planner.log").open("wb")
        procs.append(subprocess.Popen(cmd, env=env, cwd=REPO, stdout=planner_log, stderr=subprocess.STDOUT))

        def request(timeout_s: float) -> subprocess.CompletedProcess[str]:
            cmd, env = _probe_cmd("rt", str(REPO / "scripts" / "plan_request.py"), "--task", "strong",
                                  "--timeout", str(timeout_s))
            return subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=400)

        first = request(300.0)  # waits for the planner's warm-up
        assert first.returncode == 0, first.stdout + first.stderr
        assert json.loads(first.stdout)["ok"]
        subprocess.run(["ip", "netns", "exec", "purpose_rt", "ip", "link", "set", "veth-rt", "down"], check=True)
        try:
            cut = request(5.0)
        finally:
            subprocess.run(["ip", "netns", "exec", "purpose_rt", "ip", "link", "set", "veth-rt", "up"], check=True)
        print("with the link cut:", cut.returncode, cut.stderr.strip().splitlines()[-1:])
        assert cut.returncode == 1
        assert "no planner subscribed" in cut.stderr or "no result" in cut.stderr, cut.stderr
        again = request(60.0)
        assert again.returncode == 0, again.stdout + again.stderr
        assert json.loads(again.stdout)["ok"]

        # Latency: a JointTrajectory of the strong plan's size, workstation -> real-time host -> back.
        cmd, env = _probe_cmd("rt", str(Path(__file__).resolve()), "echo")
        echo = subprocess.Popen(cmd, env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(echo)  # type: ignore[arg-type]
        cmd, env = _probe_cmd("ws", str(Path(__file__).resolve()), "ping")
        ping = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=120)
        assert ping.returncode == 0, ping.stdout + ping.stderr
        echo_out, echo_err = echo.communicate(timeout=30)
        assert echo.returncode == 0, echo_out + echo_err
        res, one_way = json.loads(ping.stdout.strip().splitlines()[-1]), json.loads(echo_out.strip().splitlines()[-1])
        assert len(res["rtt_ms"]) >= PROBE_COUNT - 2 and len(one_way["one_way_ms"]) >= PROBE_COUNT - 2
        ow, rtt = one_way["one_way_ms"], res["rtt_ms"]
        print(f"latency ws -> rt, {res['bytes']} B JointTrajectory ({PROBE_POINTS} points), n={len(ow)}: one way "
              f"median {statistics.median(ow):.2f} ms, min {min(ow):.2f}, max {max(ow):.2f}; round trip median "
              f"{statistics.median(rtt):.2f} ms, max {max(rtt):.2f}")
        assert statistics.median(ow) < 200.0
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(2)
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        # the fixture removes the namespaces (and whatever is left inside)


# ------------------------------------------------------------------------------------------------
# The probe (run inside a namespace by the test above)
# ------------------------------------------------------------------------------------------------


def _probe(role: str) -> None:
    import struct

    from purpose_ros import localhost

    localhost.configure()  # the host's profile (purpose_ros.split_hosts replaced loopback_env)
    import rclpy
    from builtin_interfaces.msg import Duration
    from rclpy.node import Node
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.serialization import serialize_message
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
    rclpy.init()
    node = Node(f"split_probe_{role}")

    def stamp_ns(raw: Any) -> int:
        sec, nsec = struct.unpack_from("<iI", raw, 4)  # after the 4-byte CDR header: header.stamp
        return sec * 1_000_000_000 + nsec

    if role == "echo":
        pong = node.create_publisher(JointTrajectory, "/split_probe/pong", qos)
        one_way: list[float] = []

        def on_ping(raw: bytes) -> None:
            one_way.append((time.time_ns() - stamp_ns(raw)) * 1e-6)
            pong.publish(raw)

        node.create_subscription(JointTrajectory, "/split_probe/ping", on_ping, qos, raw=True)
        deadline = time.monotonic() + 90.0
        while len(one_way) < PROBE_COUNT and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:  # let the last pong go out
            rclpy.spin_once(node, timeout_sec=0.05)
        print(json.dumps({"one_way_ms": one_way}))
    else:
        msg = JointTrajectory(joint_names=["joint1", "joint2", "joint3"])
        msg.points = [JointTrajectoryPoint(positions=[0.1, 0.2, 0.3], velocities=[0.1, 0.2, 0.3],
                                           accelerations=[0.1, 0.2, 0.3], effort=[1.0, 2.0, 3.0],
                                           time_from_start=Duration(sec=i // 1000, nanosec=(i % 1000) * 1_000_000))
                      for i in range(PROBE_POINTS)]
        pub = node.create_publisher(JointTrajectory, "/split_probe/ping", qos)
        rtt: list[float] = []
        got: list[int] = []
        node.create_subscription(JointTrajectory, "/split_probe/pong",
                                 lambda raw: got.append(time.time_ns() - stamp_ns(raw)), qos, raw=True)
        deadline = time.monotonic() + 30.0
        while pub.get_subscription_count() == 0 or node.count_publishers("/split_probe/pong") == 0:
            if time.monotonic() > deadline:
                raise SystemExit("probe: no echo on the real-time host")
            rclpy.spin_once(node, timeout_sec=0.05)
        time.sleep(0.5)
        size = 0
        for _ in range(PROBE_COUNT):
            now = time.time_ns()
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(now, 1_000_000_000)
            raw = serialize_message(msg)  # serialised first: the stamp is taken right before sending
            size = len(raw)
            now = time.time_ns()
            raw = raw[:4] + struct.pack("<iI", *divmod(now, 1_000_000_000)) + raw[12:]
            n = len(got)
            pub.publish(raw)
            t_end = time.monotonic() + 2.0
            while len(got) == n and time.monotonic() < t_end:
                rclpy.spin_once(node, timeout_sec=0.01)
            if len(got) > n:
                rtt.append(got[-1] * 1e-6)
            time.sleep(0.2)
        print(json.dumps({"rtt_ms": rtt, "bytes": size}))
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    _probe(sys.argv[1])
