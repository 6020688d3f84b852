"""The numpy JointTrajectory CDR codec writes what rclpy writes and reads it back exactly."""

from __future__ import annotations

import numpy as np
import pytest

from purpose_ros import localhost

localhost.configure()

from builtin_interfaces.msg import Duration  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402

from purpose_ros import trajectory_cdr  # noqa: E402


def arrays(m: int, seed: int = 1) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"t_s": 1e-3 * np.arange(m), **{f: rng.standard_normal((m, 3)) for f in trajectory_cdr.FIELDS}}


def rclpy_message(a: dict[str, np.ndarray], stamp_ns: int, frame_id: str, names: list[str]) -> JointTrajectory:
    msg = JointTrajectory()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.header.frame_id = frame_id
    msg.joint_names = names
    for i, t in enumerate(a["t_s"]):
        p = JointTrajectoryPoint()
        for f in trajectory_cdr.FIELDS:
            setattr(p, f, a[f][i].tolist())
        ns = round(t * 1e9)
        p.time_from_start = Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        msg.points.append(p)
    return msg


@pytest.mark.parametrize("frame_id", ["", "replan:12:1797611841183300096", "abc"])
@pytest.mark.parametrize("names", [["joint1", "joint2", "joint3"], ["j3", "joint_1", "x"]])
def test_encode_equals_rclpy_and_decode_inverts_it(frame_id: str, names: list[str]) -> None:
    a = arrays(1234)
    stamp = 1_797_611_841_683_300_096
    ours = trajectory_cdr.encode(stamp, frame_id, names, a["t_s"], *(a[f] for f in trajectory_cdr.FIELDS))
    theirs = serialize_message(rclpy_message(a, stamp, frame_id, names))
    back = deserialize_message(ours, JointTrajectory)  # rclpy reads ours
    assert back.header.frame_id == frame_id and list(back.joint_names) == names
    assert len(back.points) == 1234
    np.testing.assert_array_equal(np.array(back.points[777].effort), a["effort"][777])
    d = trajectory_cdr.decode(theirs)  # we read rclpy's
    assert d.stamp_ns == stamp and d.frame_id == frame_id and list(d.joint_names) == names
    for f in trajectory_cdr.FIELDS:
        np.testing.assert_array_equal(getattr(d, f), a[f])
    np.testing.assert_array_equal(d.time_from_start_ns, np.round(a["t_s"] * 1e9).astype(np.int64))
    assert len(ours) == len(theirs)


def test_irregular_points_are_refused() -> None:
    a = arrays(3)
    msg = rclpy_message(a, 5, "", ["joint1", "joint2", "joint3"])
    msg.points[1].accelerations = []
    with pytest.raises(trajectory_cdr.IrregularTrajectory):
        trajectory_cdr.decode(serialize_message(msg))
    with pytest.raises(trajectory_cdr.IrregularTrajectory):
        trajectory_cdr.decode(b"\x00\x01\x00\x00" + b"\x00" * 3)


def test_the_gain_worker_reads_a_replan_segment_as_the_rclpy_path_does() -> None:
    from purpose_control import gain_worker
    from purpose_control.reference import Reference

    a = arrays(500, seed=3)
    names = ["joint3", "joint1", "joint2"]
    stamp = 1_797_611_841_683_300_096
    raw = trajectory_cdr.encode(stamp, "replan:3:1797611841183300096", names, a["t_s"],
                                *(a[f] for f in trajectory_cdr.FIELDS))
    fast = gain_worker._replan_reference(raw)
    slow = Reference.from_joint_trajectory(deserialize_message(raw, JointTrajectory))
    assert fast is not None
    assert fast.source == slow.source == "replan:3:1797611841183300096"
    assert fast.start_stamp_s == slow.start_stamp_s
    for f in ("t_s", "q", "qd", "qdd", "u_ff"):
        np.testing.assert_array_equal(getattr(fast, f), getattr(slow, f))
    # anything but a re-planned segment goes the usual way
    plain = trajectory_cdr.encode(stamp, "", names, a["t_s"], *(a[f] for f in trajectory_cdr.FIELDS))
    assert gain_worker._replan_reference(plain) is None
