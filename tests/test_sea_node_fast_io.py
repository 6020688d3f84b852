"""The 1 kHz message path without an executor (``purpose_ros.fast_io``), used by the driver's
command intake, the tracker's state intake and run_stack's monitor: the CDR codec against
rclpy's own serialisation (known answers), and a polled subscription that no executor touches."""

from __future__ import annotations

import math
import threading
import time

import pytest

from purpose_ros import localhost

localhost.configure()

import rclpy  # noqa: E402
from rclpy.duration import Duration  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from purpose_ros.fast_io import CdrError, JointStateEncoder, PolledSubscription, decode_joint_state  # noqa: E402

DOMAIN_ID = 122  # this file's own (tests/test_domain_ids.py checks that no other file uses it)


def _msg(stamp_ns: int, frame: str, names: list[str], pos: list[float], vel: list[float],
         eff: list[float]) -> JointState:
    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000
    m.header.frame_id = frame
    m.name, m.position, m.velocity, m.effort = names, pos, vel, eff
    return m


@pytest.mark.parametrize("frame", ["", "a", "base_link", "abcdefg"])
@pytest.mark.parametrize("shape", [
    (["joint1", "joint2", "joint3"], [0.1, -2.5, 3.0], [1e-9, 0.0, -7.25], [65.0, -36.0, 1.5]),
    (["joint1", "joint2", "joint3"], [], [], [1.0, 2.0, 3.0]),          # a torque command
    ([], [], [], [1.0, 2.0]),                                            # wrong length: decoded as sent
    (["j", "joint22", "wrist_3"], [1.0], [2.0, 3.0], []),
    (["joint1", "joint2", "joint3"], [math.nan, math.inf, -math.inf], [0.0] * 3, [0.0] * 3),
])
def test_decode_matches_rclpy_serialisation(frame, shape):
    names, pos, vel, eff = shape
    stamp = 1_797_090_144_123_456_789
    d = decode_joint_state(serialize_message(_msg(stamp, frame, names, pos, vel, eff)))
    assert d.stamp_ns == stamp and d.name == tuple(names)
    for got, want in ((d.position, pos), (d.velocity, vel), (d.effort, eff)):
        assert len(got) == len(want)
        assert all((math.isnan(a) and math.isnan(b)) or a == b for a, b in zip(got, want, strict=True))


@pytest.mark.parametrize("with_pv", [True, False])
def test_encoder_output_is_what_rclpy_deserialises(with_pv):
    enc = JointStateEncoder(["joint1", "joint2", "joint3"], with_position=with_pv, with_velocity=with_pv)
    for stamp, values in ((0, [0.0, 0.0, 0.0]), (3_000_000, [1.5, -2.0, 1e300]),
                          (1_797_090_144_999_999_999, [-0.0, 7.0, 9.0])):
        m = deserialize_message(enc.encode(stamp, [1.0, 2.0, 3.0], [4.0, 5.0, 6.0], values), JointState)
        assert m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec == stamp
        assert m.header.frame_id == "" and list(m.name) == ["joint1", "joint2", "joint3"]
        assert list(m.effort) == values
        assert list(m.position) == ([1.0, 2.0, 3.0] if with_pv else [])
        assert list(m.velocity) == ([4.0, 5.0, 6.0] if with_pv else [])


def test_decode_refuses_truncated_or_foreign_bytes():
    good = serialize_message(_msg(5, "", ["joint1", "joint2", "joint3"], [], [], [1.0, 2.0, 3.0]))
    with pytest.raises(CdrError):
        decode_joint_state(good[:60])  # cut inside the efforts
    with pytest.raises(CdrError):
        decode_joint_state(b"\x00\x00" + good[2:])  # big-endian encapsulation
    with pytest.raises(CdrError):
        decode_joint_state(good[:10])


def test_polled_subscription_is_never_dispatched_by_the_executor_and_takes_the_newest():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    node = rclpy.create_node("fast_io_test", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    try:
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2, reliability=ReliabilityPolicy.RELIABLE)
        polled = PolledSubscription(node, JointState, "/fast_io_test", qos)
        pub = node.create_publisher(JointState, "/fast_io_test", qos)
        enc = JointStateEncoder(["joint1", "joint2", "joint3"], False, False)
        deadline = time.monotonic() + 10.0
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert pub.get_subscription_count() == 1, "the polled subscription did not match the publisher in 10 s"
        assert polled.take() is None
        assert polled.wait(0.05) is False  # nothing published: times out
        # a message published from another thread wakes a blocked wait
        threading.Timer(0.2, lambda: pub.publish(enc.encode(1_000_000, None, None, [1.0, 0.0, 0.0]))).start()
        t0 = time.monotonic()
        assert polled.wait(5.0) is True
        assert time.monotonic() - t0 < 4.0
        # the executor spins but never takes it (its callback would raise)
        for _ in range(20):
            ex.spin_once(timeout_sec=0.01)
        raw = polled.take()
        assert raw is not None and decode_joint_state(raw).stamp_ns == 1_000_000
        # keep-last 2: of 5 waiting, the two newest are taken, the newest returned
        for k in range(5):
            pub.publish(enc.encode((k + 2) * 1_000_000, None, None, [float(k), 0.0, 0.0]))
        # (reliable: once the reader has acknowledged all five they are in its keep-last-2 history)
        assert pub.wait_for_all_acked(Duration(seconds=10)), "the 5 messages were not acknowledged in 10 s"
        latest, n = polled.take_latest()
        assert n == 2 and latest is not None
        assert decode_joint_state(latest).stamp_ns == 6_000_000
        assert polled.take_latest() == (None, 0)
    finally:
        ex.shutdown()
        node.destroy_node()
        ctx.try_shutdown()
