"""Bad input at volume (issue 11, item 7): generated malformed messages on the three input topics.

Each node runs as it is started today (``python -m purpose_planner.node``, ``python -m
sea_driver_sim``, ``python -m purpose_control`` with a driver playing the arm), on a loopback
domain of its own (77: driver alone, 78: driver + tracker, 79: planner). For each topic:

1. at least 500 generated malformed messages (deterministic seed): wrong types and lengths,
   NaN/inf, truncated and deeply nested JSON (100 000 brackets), 10 MB strings, unknown, empty
   and duplicate names, non-increasing times, absurd point counts, and raw CDR bytes that are not
   the message (published as ``bytes``: rclpy's ``Publisher.publish`` sends them unserialised).
   They go out with a small window of unanswered messages, so every one must be rejected and
   counted: planner results (one ``invalid_request`` per request) and status counters
   (``invalid``), tracker status counters (``rejected``) and ``last_rejection``, driver
   diagnostics counters (``commands_rejected``);
2. a flood at 1 kHz of the same kind (the nodes' readers keep the last 2-10 messages, so some are
   dropped by design: every message *taken* must be counted, none accepted);
3. a valid request / trajectory / command afterwards is served correctly;

with no crash (the process alive, no traceback in its log) and bounded memory (RSS of each node,
with the tracker's gain worker, before and after: < RSS_BOUND_MB growth once the 10 MB messages
are gone). ``-s`` prints the counts (``FUZZ`` lines) for the README's reliability section.
"""

from __future__ import annotations

import json
import math
import random
import signal
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytestmark = pytest.mark.graph

REPO = Path(__file__).resolve().parents[1]
SEED = 20261211
DOMAIN_DRIVER, DOMAIN_TRACKER, DOMAIN_PLANNER = 77, 78, 79
N_PACED = 520  # malformed messages per topic, each one accounted for
N_FLOOD = {"request": 1000, "trajectory": 500, "command": 1000}  # at 1 kHz
N_HUGE = 3  # 10 MB messages per topic (inside the paced set)
HUGE = 10_000_000
# RSS bounds. Fast DDS keeps a reader's payload buffers at the size of the largest samples it held
# (measured on the planner: +19 MB per 10 MB request up to 3, no more after 10, given back as small
# messages replace them), so the 10 MB messages leave up to ~50-60 MB behind: the bound on the
# growth is 100 MB, and the 1 kHz flood after them (500-1000 more messages) may add at most 10 MB.
RSS_BOUND_MB = 100.0
RSS_FLOOD_BOUND_MB = 10.0
# The driver's flood carries no fragmented samples (over Fast DDS's 64 KB fragment size): its
# "long_sequence" commands have 65 or 1000 efforts (8 KB, refused by the decoder's 64-item limit
# like the 100 000-effort ones, which stay in the paced set under RSS_BOUND_MB). Measured
# 2026-12-23 (load 4-5, driver alone on domain 77, paced set then 10 floods of 1000 at 1 kHz):
# with 65/1000 efforts the driver's RSS stayed at 180.9 MB over all 10 floods (4429 commands
# taken and rejected), 0.0 MB per flood against the 10 MB bound; with the 100 000-effort (800 KB)
# ones mixed in it grew 4-16 MB per flood and did not level off (no paced set: 142 -> 351 MB over
# 25 floods, 8.4 MB per flood), and floods of only 65/100 000 efforts alternating grew it 55-58 MB
# per flood (4 floods, 142 -> 370 MB), while 100 000 efforts alone did not grow it at all.
# heaptrack places that memory in Fast DDS 2.14's reader payload pool
# (TopicPayloadPool::do_get_payload from StatefulReader::processDataFragMsg, received by
# SharedMemChannelResource; 85 MB live at the peak, freed at exit), not in the driver's Python
# code; with the driver on UDP loopback only (the profile without its SHM transport) the same
# 800 KB mix levelled off at +10 MB after 4 floods (140.8 -> 150.8 MB, floods 5-8 +0.0). A
# middleware limitation (shared memory + fragmented samples of mixed sizes, as in
# ros2/rosbag2#2366), not measured by this bound.
FLOOD_LONG_LENGTHS = (65, 1000)
NAMES = ["joint1", "joint2", "joint3"]
STARTUP_S = 60.0  # the planner's warm-up (strong) is the slowest
REPORT: list[str] = []
REFUSED = {"invalid_request", "infeasible_target"}  # the planner's refusals at validation


# ------------------------------------------------------------------------------------ processes
class NodeProcess:
    """A node as a child process (own session), its log in a temp file."""

    def __init__(self, name: str, domain: int, module: str, *params: str) -> None:
        from purpose_ros.localhost import child_env

        self.name = name
        self.log = tempfile.NamedTemporaryFile("w+", prefix=f"fuzz_{name}_", suffix=".log", delete=False)
        args = [sys.executable, "-m", module, "--ros-args"]
        for p in params:
            args += ["-p", p]
        self.proc = subprocess.Popen(args, cwd=REPO, env=child_env(domain_id=domain), stdout=self.log,
                                     stderr=subprocess.STDOUT, start_new_session=True)

    def output(self) -> str:
        return Path(self.log.name).read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def rss_mb(self) -> float:
        """Resident set of the process and its children (the tracker's gain worker), MB."""
        total = 0
        pids = [self.proc.pid]
        while pids:
            pid = pids.pop()
            try:
                with open(f"/proc/{pid}/status") as f:
                    total += next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
                with open(f"/proc/{pid}/task/{pid}/children") as f:
                    pids += [int(c) for c in f.read().split()]
            except (OSError, StopIteration):
                continue
        return total / 1024.0

    def stop(self) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode

    def assert_healthy(self) -> None:
        out = self.output()
        assert self.alive(), f"{self.name} died (exit {self.proc.returncode}):\n{out[-4000:]}"
        assert "Traceback" not in out, f"{self.name} logged a traceback:\n{out[-4000:]}"


class Client:
    """An rclpy node of the test in its own context on ``domain``."""

    def __init__(self, domain: int, name: str) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node(name, context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)

    def spin_until(self, cond: Callable[[], bool], timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if cond():
                return True
            self.executor.spin_once(timeout_sec=0.002)
        return cond()

    def flood(self, pub: Any, messages: list[Any], rate_hz: float = 1000.0) -> float:
        """Publish ``messages`` at ``rate_hz`` (spinning in between); returns the achieved rate."""
        t0 = time.monotonic()
        for k, msg in enumerate(messages):
            due = t0 + k / rate_hz
            while time.monotonic() < due:
                self.executor.spin_once(timeout_sec=0.0)
            pub.publish(msg)
        return len(messages) / max(time.monotonic() - t0, 1e-9)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.ctx.try_shutdown()


def text(msg: Any) -> str:
    """The data of a std_msgs/String."""
    return str(msg.data)


def qos(depth: int = 1000, latched: bool = False) -> Any:
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def paced_send(client: Client, pub: Any, messages: list[Any], answered: Callable[[], int], window: int,
               timeout_s: float = 30.0) -> None:
    """Publish with at most ``window`` messages unanswered, then wait until all are answered."""
    base = answered()
    for k, msg in enumerate(messages):
        def room(k: int = k) -> bool:
            return k - (answered() - base) < window

        assert client.spin_until(room, timeout_s), \
            f"message {k - window} not answered: {answered() - base} of {k}"
        pub.publish(msg)
    assert client.spin_until(lambda: answered() - base >= len(messages), timeout_s), \
        f"{answered() - base} of {len(messages)} answered"


def settle(client: Client, count: Callable[[], int], quiet_s: float = 1.0, timeout_s: float = 30.0) -> int:
    """Spin until ``count()`` has not changed for ``quiet_s``; return it."""
    end = time.monotonic() + timeout_s
    last, since = count(), time.monotonic()
    while time.monotonic() < end and time.monotonic() - since < quiet_s:
        client.executor.spin_once(timeout_sec=0.01)
        if count() != last:
            last, since = count(), time.monotonic()
    return last


def check_rss(name: str, stages: list[float]) -> None:
    """``stages``: RSS before, after the paced set, after the flood, after the valid message (MB)."""
    assert max(stages) - stages[0] < RSS_BOUND_MB, (name, stages)
    assert stages[2] - stages[1] < RSS_FLOOD_BOUND_MB, (name, stages)


def report(topic: str, sent: int, counted: int, flood_sent: int, flood_taken: int, flood_counted: int,
           rate_hz: float, served: str, rss: list[float], seconds: float) -> None:
    line = (f"FUZZ {topic}: paced {sent} sent / {counted} rejected and counted; flood {flood_sent} at "
            f"{rate_hz:.0f} Hz / {flood_taken} taken / {flood_counted} rejected and counted; "
            f"accepted 0; crashes 0; valid after: {served}; RSS MB before / after paced / after flood / "
            f"after valid: {' / '.join(f'{r:.1f}' for r in rss)}; {seconds:.1f} s")
    REPORT.append(line)
    print(line)


@pytest.fixture(scope="module")
def nodes() -> Iterator[dict[str, NodeProcess]]:
    """All four processes at once: their start-up (imports, PyBullet, CasADi) overlaps."""
    procs = {
        "planner": NodeProcess("planner", DOMAIN_PLANNER, "purpose_planner.node", "warm_up_tasks:=[strong]"),
        "driver": NodeProcess("driver", DOMAIN_DRIVER, "sea_driver_sim"),
        "arm": NodeProcess("arm", DOMAIN_TRACKER, "sea_driver_sim", "payload_kg:=6.0"),
        "tracker": NodeProcess("tracker", DOMAIN_TRACKER, "purpose_control"),
    }
    try:
        yield procs
    finally:
        for p in procs.values():
            p.stop()
        print("\n".join(REPORT))


# ------------------------------------------------------------------------------- raw CDR garbage
def garbage(rng: random.Random, valid_cdr: bytes) -> bytes:
    """Bytes that are not a valid message of the topic's type (structured so none decodes as valid)."""
    kind = rng.randrange(6)
    if kind == 0:  # random bytes behind a random (mostly non-CDR) header
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 120)))
    if kind == 1:  # a valid message cut short
        return valid_cdr[:rng.randrange(1, len(valid_cdr) - 8)]
    if kind == 2:  # big-endian / unknown encapsulation
        return rng.choice([b"\x00\x00", b"\x00\x02", b"\x01\x01", b"\xff\xff"]) + valid_cdr[2:]
    if kind == 3:  # a sequence / string length made huge
        b = bytearray(valid_cdr)
        struct.pack_into("<I", b, 4 + 4 * rng.randrange(2, min(12, (len(b) - 8) // 4)),
                         rng.choice([2**31, 2**32 - 1, 10**6, 65_537]))
        return bytes(b)
    if kind == 4:  # only the header, or nothing after the stamp
        return valid_cdr[:rng.choice([4, 8, 12])]
    return b"\x00\x01\x00\x00" + b"\xff" * rng.randrange(4, 64)  # lengths all 0xffffffff


# -------------------------------------------------------------------------------------- driver
def bad_commands(rng: random.Random, n: int, huge: int = N_HUGE, long_lengths: tuple[int, ...] = (65, 1000, 100_000)
                 ) -> list[Any]:
    """JointStates (or raw bytes) on /sea/torque_command, each checked here to be invalid
    (``long_lengths``: the effort lengths of the "long_sequence" kind)."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    from purpose_ros.fast_io import CdrError, decode_joint_state
    from sea_driver_sim.commands import parse_torque_command
    from sea_driver_sim.errors import InvalidCommand

    def js(names: list[str], effort: list[float]) -> Any:
        m = JointState()
        m.name, m.effort = names, effort
        return m

    garbage_base = serialize_message(js(NAMES, [math.nan, 2.0, 3.0]))  # mutations that decode stay invalid
    out: list[Any] = [js(["x" * HUGE, "joint2", "joint3"], [0.0, 0.0, 0.0]) for _ in range(huge)]
    kinds = ["length", "non_finite", "unknown", "empty_name", "duplicate", "name_count", "raw", "long_sequence"]
    while len(out) < n:
        kind = kinds[len(out) % len(kinds)]
        if kind == "length":
            names = rng.choice([NAMES, []])
            # (the joint names with no effort at all is the tracker's valid "no command" answer)
            msg: Any = js(names, [0.5] * rng.choice([1, 2, 4, 5, 7] if names else [0, 1, 2, 4, 5, 7]))
        elif kind == "non_finite":
            e = [0.1, -0.2, 0.3]
            e[rng.randrange(3)] = rng.choice([math.nan, math.inf, -math.inf])
            msg = js(rng.choice([NAMES, []]), e)
        elif kind == "unknown":
            msg = js([rng.choice(["joint0", "joint4", "Joint1", "joint1 ", "é", "x" * 300]), "joint2", "joint3"],
                     [0.0, 0.0, 0.0])
        elif kind == "empty_name":
            names = list(NAMES)
            names[rng.randrange(3)] = ""
            msg = js(names, [0.0, 0.0, 0.0])
        elif kind == "duplicate":
            msg = js(rng.choice([["joint1", "joint1", "joint3"], ["joint2", "joint2", "joint2"]]), [0.0, 0.0, 0.0])
        elif kind == "name_count":
            msg = js(rng.choice([NAMES[:2], NAMES + ["joint4"], NAMES * 30]), [0.0, 0.0, 0.0])
        elif kind == "long_sequence":
            msg = js(NAMES, [0.0] * rng.choice(long_lengths))
        else:
            msg = garbage(rng, garbage_base)
        raw = msg if isinstance(msg, bytes) else serialize_message(msg)
        try:
            d = decode_joint_state(raw)
            parse_torque_command(d.name, d.effort)
        except (CdrError, InvalidCommand):
            out.append(msg)
            continue
        raise AssertionError(f"generated command is valid: {kind} {msg!r}")  # the generator is wrong
    return out


def test_driver_command_fuzz(nodes: dict[str, NodeProcess]) -> None:
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    t0 = time.monotonic()
    driver = nodes["driver"]
    messages = bad_commands(random.Random(SEED), N_PACED)
    flood = bad_commands(random.Random(SEED + 1), N_FLOOD["command"], huge=0, long_lengths=FLOOD_LONG_LENGTHS)
    c = Client(DOMAIN_DRIVER, "fuzz_driver")
    try:
        diags: list[dict[str, Any]] = []
        c.node.create_subscription(String, "/sea/diagnostics", lambda m: diags.append(json.loads(text(m))), qos(100))
        pub = c.node.create_publisher(JointState, "/sea/torque_command", qos(100))
        assert c.spin_until(lambda: pub.get_subscription_count() > 0 and bool(diags), STARTUP_S), \
            driver.output()[-3000:]
        c.spin_until(lambda: False, 0.3)
        rss_before = driver.rss_mb()

        def counter(name: str) -> int:
            return int(diags[-1]["counters"][name])

        acc0, rej0 = counter("commands_accepted"), counter("commands_rejected")
        # 1. paced (the driver's reader keeps 2; diagnostics come at 100 Hz): all counted
        paced_send(c, pub, messages, lambda: counter("commands_rejected"), window=2)
        assert counter("commands_rejected") - rej0 == len(messages)
        assert counter("commands_accepted") == acc0
        assert diags[-1]["mode"] == "hold"  # nothing accepted: the safe mode holds the arm
        last = diags[-1]["last_rejection"]
        assert last.startswith("command: ") and len(last) < 1000, last
        assert all(len(d["last_rejection"] or "") < 1000 for d in diags)
        driver.assert_healthy()
        counted = counter("commands_rejected") - rej0
        stages = [rss_before, driver.rss_mb()]

        # 2. flood at 1 kHz: every command taken is rejected, none applied
        rej1 = counter("commands_rejected")
        rate = c.flood(pub, flood)
        flood_counted = settle(c, lambda: counter("commands_rejected")) - rej1
        assert counter("commands_accepted") == acc0 and 0 < flood_counted <= len(flood)
        driver.assert_healthy()
        stages.append(driver.rss_mb())

        # 3. valid commands afterwards are applied (tracking mode, counted as accepted)
        good = [JointState(name=NAMES, effort=[0.0, 0.0, 0.0]) for _ in range(300)]
        c.flood(pub, good[:-1])
        pub.publish(JointState(name=list(reversed(NAMES)), effort=[0.0, 0.0, 0.0]))  # names in any order
        assert c.spin_until(lambda: diags[-1]["mode"] == "tracking", 2.0)
        accepted = settle(c, lambda: counter("commands_accepted")) - acc0
        # the driver's reader keeps the newest 2, so how many are taken depends on the CPU its loop
        # gets: 55-60 % with five processes on two cores; 2026-12-23 at load 4-10 on the shared
        # two cores 88-173 of 300 (29-58 %, 9 runs; 88 at load 9 failed the former bound of 1/3),
        # so the bound is 1/5 (60), a third under the lowest measured; a driver that stopped
        # taking commands after the flood would accept ~0
        assert accepted >= len(good) // 5, accepted
        assert counter("commands_rejected") == rej1 + flood_counted
        c.spin_until(lambda: False, 0.3)
        stages.append(driver.rss_mb())
        driver.assert_healthy()
        check_rss("driver", stages)
        report("/sea/torque_command", len(messages), counted, len(flood), flood_counted, flood_counted, rate,
               f"{accepted} of {len(good)} commands at 1 kHz accepted, tracking", stages, time.monotonic() - t0)
    finally:
        c.close()


# ------------------------------------------------------------------------------------- tracker
def trajectory(t: Any, q: Any, qd: Any, u: Any, names: list[str] = NAMES) -> Any:
    """A JointTrajectory (stamp 0: start on receipt) of these samples (s, rad, rad/s, Nm)."""
    from builtin_interfaces.msg import Duration
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    m = JointTrajectory()
    m.joint_names = names
    pts = []
    for i in range(len(t)):
        ns = int(round(float(t[i]) * 1e9))
        pts.append(JointTrajectoryPoint(positions=[float(v) for v in q[i]], velocities=[float(v) for v in qd[i]],
                                        accelerations=[], effort=[float(v) for v in u[i]],
                                        time_from_start=Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)))
    m.points = pts
    return m


def bad_trajectories(rng: random.Random, n: int, huge: int = N_HUGE) -> list[Any]:
    """JointTrajectories (or raw bytes) on /planner/trajectory that the tracker must reject."""
    from rclpy.serialization import serialize_message
    from trajectory_msgs.msg import JointTrajectory

    from purpose_control.evaluation import quintic_reference

    ref = quintic_reference(np.array([0.2, 0.1, 0.1]), 0.05, 6.0)  # 51 points from the hanging pose

    def traj(t: Any = None, q: Any = None, qd: Any = None, u: Any = None, names: list[str] = NAMES) -> Any:
        return trajectory(ref.t_s if t is None else t, ref.q if q is None else q, ref.qd if qd is None else qd,
                          ref.u_ff if u is None else u, names)

    # garbage is made from a trajectory starting 1 rad away: bytes a mutation leaves decodable stay invalid
    garbage_base = serialize_message(traj(q=ref.q + 1.0))
    empty = JointTrajectory()
    empty.joint_names = NAMES
    empty_cdr = serialize_message(empty)
    points_offset = 60  # header, stamp, frame_id "", 3 names of 6 characters
    assert struct.unpack_from("<I", empty_cdr, points_offset) == (0,)
    out: list[Any] = [traj(names=["x" * HUGE, "joint2", "joint3"]) for _ in range(huge)]
    kinds = ["names", "points", "field_length", "non_finite", "time", "limits", "duration", "start", "raw",
             "point_count"]
    while len(out) < n:
        kind = kinds[len(out) % len(kinds)]
        if kind == "names":
            msg: Any = traj(names=rng.choice([[], ["joint1", "joint2"], NAMES + ["joint4"],
                                              ["joint1", "joint1", "joint3"], ["", "joint2", "joint3"],
                                              ["joint0", "joint2", "joint3"], ["é"] * 3]))
        elif kind == "points":
            k = rng.choice([0, 1])
            m = traj()
            m.points = m.points[:k]
            msg = m
        elif kind == "field_length":
            m = traj()
            p = m.points[rng.randrange(len(m.points))]
            f = rng.choice(["positions", "velocities", "effort", "accelerations"])
            setattr(p, f, [0.0] * rng.choice([1, 2, 4] + ([0] if f != "accelerations" else [])))
            msg = m
        elif kind == "non_finite":
            arrs: dict[str, Any] = {"q": ref.q.copy(), "qd": ref.qd.copy(), "u": ref.u_ff.copy()}
            name = rng.choice(list(arrs))
            arrs[name][rng.randrange(len(ref.t_s)), rng.randrange(3)] = rng.choice([math.nan, math.inf, -math.inf])
            msg = traj(**arrs)
        elif kind == "time":
            t = ref.t_s.copy()
            i = rng.randrange(1, len(t))
            t[i] = t[i - 1] - rng.choice([0.0, 1e-3, 1.0])  # equal or decreasing
            if rng.random() < 0.2:
                t = t[::-1].copy()
            msg = traj(t=t)
        elif kind == "limits":
            arrs = {"q": ref.q.copy(), "qd": ref.qd.copy(), "u": ref.u_ff.copy()}
            name, value = rng.choice([("q", 10.0), ("q", -10.0), ("qd", 100.0), ("u", 1e4), ("u", -500.0)])
            arrs[name][rng.randrange(1, len(ref.t_s)), rng.randrange(3)] = value
            msg = traj(**arrs)
        elif kind == "duration":  # two points a long time apart: would be millions of 1 ms samples
            n_pts = 2
            msg = traj(t=np.array([0.0, rng.choice([120.0, 3600.0, 2.0e9])]), q=np.zeros((n_pts, 3)),
                       qd=np.zeros((n_pts, 3)), u=np.zeros((n_pts, 3)))
        elif kind == "start":
            msg = traj(q=ref.q + rng.choice([0.3, -0.5, 1.0]))
        elif kind == "point_count":  # more points than accepted (empty points: ~3 MB of CDR)
            raw = bytearray(empty_cdr)
            struct.pack_into("<I", raw, points_offset, rng.choice([60_001, 2**31, 2**32 - 1]))
            msg = bytes(raw)
        else:
            msg = garbage(rng, garbage_base)
        out.append(msg)
    return out


def test_tracker_trajectory_fuzz(nodes: dict[str, NodeProcess]) -> None:
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory

    import msgs_json
    from purpose_control.evaluation import quintic_reference
    from purpose_control.tracker import TrackerOptions

    t0 = time.monotonic()
    tracker, arm = nodes["tracker"], nodes["arm"]
    messages = bad_trajectories(random.Random(SEED), N_PACED)
    flood = bad_trajectories(random.Random(SEED + 1), N_FLOOD["trajectory"], huge=0)
    q_goal = np.array([0.3, 0.2, 0.1])
    good_ref = quintic_reference(q_goal, 1.0, TrackerOptions().payload_kg)
    c = Client(DOMAIN_TRACKER, "fuzz_tracker")
    try:
        status: list[dict[str, Any]] = []
        states: list[Any] = []
        c.node.create_subscription(String, "/tracker/status",
                                   lambda m: status.append(msgs_json.decode("tracker_status", text(m))), qos(100))
        c.node.create_subscription(JointState, "/joint_states", states.append, qos(10))
        pub = c.node.create_publisher(JointTrajectory, "/planner/trajectory", qos(10, latched=True))

        def up() -> bool:
            return (pub.get_subscription_count() > 0 and bool(status) and status[-1]["gains"]["worker_ready"]
                    and status[-1]["counters"]["ticks"] > 100)

        assert c.spin_until(up, STARTUP_S), tracker.output()[-3000:] + arm.output()[-2000:]
        c.spin_until(lambda: False, 0.3)
        rss_before = tracker.rss_mb()

        def counter(name: str) -> int:
            return int(status[-1]["counters"][name])

        rej0, recv0 = counter("rejected"), counter("trajectories_received")
        # 1. paced: every trajectory rejected and counted, with its reason
        paced_send(c, pub, messages, lambda: counter("rejected"), window=3)
        assert counter("rejected") - rej0 == len(messages)
        assert counter("trajectories_received") - recv0 == len(messages)
        assert counter("accepted") == 0
        assert all(s["last_rejection"] is None or len(s["last_rejection"]["message"]) < 1000 for s in status)
        seen = {s["last_rejection"]["reason"] for s in status if s["last_rejection"] is not None}
        assert {"malformed", "joint_names", "time_not_increasing", "non_finite"} <= seen and len(seen) >= 6, seen
        tracker.assert_healthy()
        counted = counter("rejected") - rej0
        stages = [rss_before, tracker.rss_mb()]

        # 2. flood at 1 kHz: every trajectory the node took is rejected (superseded ones too)
        rej1, recv1 = counter("rejected"), counter("trajectories_received")
        rate = c.flood(pub, flood)
        settle(c, lambda: counter("rejected") + counter("trajectories_received"), quiet_s=1.5)
        taken = counter("trajectories_received") - recv1
        flood_counted = counter("rejected") - rej1
        assert 0 < taken <= len(flood) and flood_counted == taken, (taken, flood_counted)
        assert counter("accepted") == 0
        tracker.assert_healthy()
        stages.append(tracker.rss_mb())

        # 3. a valid trajectory afterwards is accepted and executed: the arm ends at its goal
        pub.publish(trajectory(good_ref.t_s, good_ref.q, good_ref.qd, good_ref.u_ff))
        assert c.spin_until(lambda: status[-1]["state"] == "executing", 10.0), status[-1]
        assert c.spin_until(lambda: status[-1]["state"] == "holding", 10.0), status[-1]
        c.spin_until(lambda: False, 0.3)
        q_end = np.array(states[-1].position)
        assert np.all(np.abs(q_end - q_goal) < 0.02), q_end
        assert counter("accepted") == 1 and counter("rejected") == rej1 + flood_counted
        stages.append(tracker.rss_mb())
        tracker.assert_healthy()
        arm.assert_healthy()
        check_rss("tracker", stages)
        report("/planner/trajectory", len(messages), counted, len(flood), taken, flood_counted, rate,
               f"accepted, executed, arm within {np.max(np.abs(q_end - q_goal)):.4f} rad of the goal",
               stages, time.monotonic() - t0)
    finally:
        c.close()


# ------------------------------------------------------------------------------------- planner
def bad_requests(rng: random.Random, n: int) -> list[tuple[str, Any]]:
    """(kind, String or bytes): every one must be refused with status invalid_request."""
    from std_msgs.msg import String

    valid = {"request_id": "r", "task": "strong", "payload_kg": 6.0, "start_q_rad": [0.0, 0.0, 0.0],
             "target_m": [0.0, 0.86], "grid": 20, "weights": {"R_t": 5.0, "R_u": [5.0, 5.0, 5.0]}}
    wrong_values: list[Any] = [None, True, "x", [], {}, [1, 2], {"a": 1}, -1, 0, 1e308, "NaN", [None] * 3]
    fields = ["task", "payload_kg", "start_q_rad", "target_m", "grid", "external_force_n", "weights",
              "max_duration_s", "initial_guess", "warm_start", "request_id"]
    from rclpy.serialization import serialize_message

    # garbage is made from an invalid request (grid 2): bytes a mutation leaves decodable stay invalid
    garbage_base = serialize_message(String(data=json.dumps({**valid, "grid": 2})))
    out: list[tuple[str, Any]] = []
    for k in range(N_HUGE):  # 10 MB strings: refused by length before any decoding
        out.append(("huge", String(data=json.dumps({**valid, "request_id": f"h{k}", "task": "x" * HUGE}))))
    kinds = ["truncated", "nested", "wrong_type", "wrong_length", "non_finite", "unknown_field", "bad_id",
             "not_object", "range", "raw", "not_utf8", "long"]
    while len(out) < n:
        kind = kinds[len(out) % len(kinds)]
        rid = f"f{len(out)}"
        d = dict(valid, request_id=rid)
        if kind == "truncated":
            text = json.dumps(d)
            text = text[:rng.randrange(1, len(text) - 1)]
        elif kind == "nested":
            depth = rng.choice([100_000, 100_000, 5000, 1100])
            opener, closer = rng.choice([("[", "]"), ('{"a":', "}")])
            inner = opener * depth + "1" + closer * (depth if rng.random() < 0.5 else 0)
            text = rng.choice([inner, f'{{"request_id": "{rid}", "weights": {inner}}}',
                               f'{{"request_id": "{rid}", "payload_kg": NaN, "x": {inner}}}'])
        elif kind == "wrong_type":
            f = rng.choice(fields)
            v = rng.choice(wrong_values)
            if f == "warm_start" and isinstance(v, bool):
                v = "yes"
            if f == "request_id" and isinstance(v, str):
                v = 7
            if f in ("payload_kg",) and v == 0:
                v = -1
            if f in ("weights", "initial_guess") and v == {}:
                v = {"R_x": 1}
            text = json.dumps({**d, f: v})
        elif kind == "wrong_length":
            f = rng.choice(["start_q_rad", "target_m", "external_force_n"])
            size = rng.choice([0, 1, 4, 7, 100])
            if f != "start_q_rad" and size == 4:
                size = 3
            text = json.dumps({**d, f: [0.1] * size})
        elif kind == "non_finite":
            token = rng.choice(["NaN", "Infinity", "-Infinity", "1e999", "-1e999"])
            f = rng.choice(["payload_kg", "max_duration_s", "start_q_rad", "target_m"])
            value = {"target_m": f"[0.0, {token}]", "start_q_rad": f"[0.0, 0.0, {token}]"}.get(f, token)
            text = json.dumps({**d, f: "__X__"}).replace('"__X__"', value)
        elif kind == "unknown_field":
            text = json.dumps({**d, rng.choice(["colour", "", "x" * 300, "\u00e9", "Task"]): 1})
        elif kind == "bad_id":
            v = rng.choice(["", "x" * 129, None])
            no_id = {k: w for k, w in d.items() if k != "request_id"}
            text = json.dumps(no_id if v is None else {**d, "request_id": v})
        elif kind == "not_object":
            text = rng.choice(["", " ", "null", "42", '"strong"', "[]", "[1, 2, 3]", "true", "{", "}", "\x00", "{}"])
        elif kind == "range":
            f, v = rng.choice([("grid", 2), ("grid", 81), ("grid", 100_000), ("payload_kg", -1.0),
                               ("payload_kg", 1e6), ("task", "jump"), ("max_duration_s", 0.0),
                               ("max_duration_s", 1e6), ("target_m", [5.0, 5.0]),
                               ("start_q_rad", [10.0, 0.0, 0.0]), ("weights", {"R_t": -1.0}),
                               ("weights", {"R_u": [1.0, 2.0]}), ("initial_guess", {"duration_s": 1e9}),
                               ("initial_guess", {"bend_rad": [4.0, 0.0]})])
            text = json.dumps({**d, f: v})
        elif kind == "raw":
            out.append((kind, garbage(rng, garbage_base)))
            continue
        elif kind == "not_utf8":
            body = json.dumps(d).encode()
            cut = rng.randrange(len(body))
            bad_utf8 = rng.choice([b"\xff", b"\xc3\x28", b"\xed\xa0\x80", b"\xf8\x88\x80\x80\x80"])
            body = body[:cut] + bad_utf8 + body[cut:]
            out.append((kind, b"\x00\x01\x00\x00" + struct.pack("<I", len(body) + 1) + body + b"\x00"))
            continue
        else:  # long: over the 1 MiB limit (but not 10 MB)
            text = json.dumps({**d, "task": "y" * rng.choice([1 << 20, 2 << 20])})
        out.append((kind, String(data=text)))
    return out


def test_planner_request_fuzz(nodes: dict[str, NodeProcess]) -> None:
    from std_msgs.msg import String

    import msgs_json
    from purpose_planner.node import LATCHED_QOS

    t0 = time.monotonic()
    planner = nodes["planner"]
    messages = bad_requests(random.Random(SEED), N_PACED)
    # no 10 MB or 1-2 MB strings at 1 kHz (they are in the paced set)
    flood = [m for m in bad_requests(random.Random(SEED + 1), 2 * N_FLOOD["request"]) if m[0] not in ("huge", "long")]
    flood = flood[:N_FLOOD["request"]]
    c = Client(DOMAIN_PLANNER, "fuzz_planner")
    try:
        results: list[dict[str, Any]] = []
        status: list[dict[str, Any]] = []
        trajectories: list[Any] = []
        from trajectory_msgs.msg import JointTrajectory

        c.node.create_subscription(String, "/planner/result",
                                   lambda m: results.append(msgs_json.decode("planning_result", text(m))), qos())
        c.node.create_subscription(String, "/planner/status",
                                   lambda m: status.append(msgs_json.decode("node_status", text(m))), qos(100))
        c.node.create_subscription(JointTrajectory, "/planner/trajectory", trajectories.append, LATCHED_QOS)
        pub = c.node.create_publisher(String, "/planner/request", LATCHED_QOS)
        assert c.spin_until(lambda: pub.get_subscription_count() > 0 and bool(status)
                            and status[-1]["state"] == "ready", STARTUP_S), planner.output()[-3000:]
        rss_before = planner.rss_mb()
        counters0 = dict(status[-1]["counters"])

        # 1. paced: every request answered with invalid_request, counted
        paced_send(c, pub, [m for _, m in messages], lambda: len(results), window=8)
        assert len(results) == len(messages)
        bad = [(kind, r) for (kind, _), r in zip(messages, results, strict=True)
               if r["ok"] or r["status"] not in REFUSED]
        assert not bad, bad[:5]
        planner.assert_healthy()
        assert c.spin_until(lambda: status[-1]["counters"]["invalid"] - counters0["invalid"] == len(messages), 5.0)
        assert status[-1]["counters"]["received"] - counters0["received"] == len(messages)
        assert all(len(r["message"]) < 1000 and len(r["request_id"]) <= 128 for r in results)
        counted = status[-1]["counters"]["invalid"] - counters0["invalid"]
        stages = [rss_before, planner.rss_mb()]

        # 2. flood at 1 kHz: whatever was taken is answered and counted, nothing queued
        n0, c0 = len(results), dict(status[-1]["counters"])
        rate = c.flood(pub, [m for _, m in flood])
        settle(c, lambda: len(results))
        assert c.spin_until(lambda: status[-1]["counters"]["received"] - c0["received"] == len(results) - n0, 5.0)
        taken = len(results) - n0
        assert all(not r["ok"] and r["status"] in REFUSED for r in results[n0:])
        c1 = status[-1]["counters"]
        assert c1["invalid"] - c0["invalid"] == taken and c1["ok"] == c0["ok"] and c1["failed"] == c0["failed"]
        planner.assert_healthy()
        stages.append(planner.rss_mb())

        # 3. a valid request afterwards is solved and its trajectory published
        pub.publish(String(data=json.dumps({"request_id": "valid-after", "task": "strong"})))
        assert c.spin_until(lambda: any(r["request_id"] == "valid-after" for r in results), 60.0)
        res = next(r for r in results if r["request_id"] == "valid-after")
        assert res["ok"] and res["status"] == "ok" and res["n_points"] > 1000, res
        assert c.spin_until(lambda: bool(trajectories), 5.0)
        assert len(trajectories[-1].points) == res["n_points"]
        c.spin_until(lambda: False, 0.5)
        stages.append(planner.rss_mb())
        planner.assert_healthy()
        check_rss("planner", stages)
        report("/planner/request", len(messages), counted, len(flood), taken, c1["invalid"] - c0["invalid"],
               rate, f"ok, {res['n_points']} points, solve {res['solve_time_s']:.2f} s",
               stages, time.monotonic() - t0)
    finally:
        c.close()


def test_nodes_exit_cleanly_after_the_fuzz(nodes: dict[str, NodeProcess]) -> None:
    for name, p in nodes.items():
        p.assert_healthy()
        rc = p.stop()
        assert rc == 0, f"{name} exited {rc}:\n{p.output()[-3000:]}"
        assert "Traceback" not in p.output(), p.output()[-3000:]
