"""Work done off the 1 kHz path, in a separate process: decode, validate, compute gains.

A 4 s trajectory is 4000 points; turning the message into arrays (~20 ms of Python) and the
TV-LQR pass (~0.4 s) would stall the executor thread, and in a thread they would still hold the
GIL for milliseconds at a time. So the node hands the *serialised* message to one worker
process (``multiprocessing`` spawn context) and gets back a :class:`PreparedTrajectory` or a
rejection. The worker ignores SIGINT (the node shuts it down).
"""

from __future__ import annotations

import os
import signal
import struct
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from purpose_control.errors import ControlError, JointNameMismatch, MalformedTrajectory, TrajectoryRejected
from purpose_control.reference import MAX_POINTS, Reference
from purpose_control.tracker import PreparedTrajectory, TrackerOptions, prepare
from purpose_robot.description import JOINT_NAMES

# Largest serialised trajectory read: MAX_POINTS full 1 ms points are ~8 MB of CDR.
MAX_TRAJECTORY_BYTES = 16 << 20
MAX_JOINT_NAMES = 64  # more names than this are refused before they are read
MAX_MESSAGE_CHARS = 500  # a rejection's message is clipped to this (it goes out in every status)


@dataclass(frozen=True)
class Rejection:
    """Why a trajectory was not accepted: ``code`` (errors' ``code``) and a readable message."""

    traj_id: int
    code: str
    message: str


def init_worker() -> None:
    """Process initialiser: ignore SIGINT, exit with the parent, build the CasADi functions once."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()

    def watch_parent() -> None:  # a SIGKILLed node cannot shut its pool down: do not outlive it
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(0)

    threading.Thread(target=watch_parent, name="parent-watch", daemon=True).start()
    warm_up()


def warm_up(lqr: Any = None) -> float:
    """Build the linearisation function, the compiled gain functions (``lqr``'s weights, default
    the node's defaults: loaded from the disk cache, or compiled once per machine, seconds) and the
    serialisation support; returns the time it took, s."""
    t0 = time.perf_counter()
    import numpy as np

    from purpose_control.tvlqr import (
        LqrOptions,
        fast_linearization_function,
        linearization_function,
        riccati_chunk_function,
        riccati_chunk_steps,
    )

    linearization_function()
    fast_linearization_function()
    o = lqr if lqr is not None else LqrOptions()
    # the chunk the gains will use for this state count (a 16-step chunk of the Panda's 14 states
    # took 2.5-15 min of gcc); at 1 step (14 states) compute_gains takes the numpy steps: none
    steps = riccati_chunk_steps(o.Q.shape[0])
    if steps > 1:
        riccati_chunk_function(tuple(float(v) for v in np.diag(o.Q)), tuple(float(v) for v in np.diag(o.R)), steps)
    from rclpy.serialization import deserialize_message  # noqa: F401
    from trajectory_msgs.msg import JointTrajectory  # noqa: F401
    return time.perf_counter() - t0


def check_serialised(raw: bytes) -> int:
    """Check a serialised ``JointTrajectory``'s size and point count before it is deserialised.

    Deserialising costs ~15 us and ~1 kB per point even for empty points (a 10 MB message of
    them: 4 s and 300 MB in the worker), so the count is read from the CDR first: header stamp,
    ``frame_id``, ``joint_names``, then the points' sequence length.

    Returns:
        the number of points.

    Raises:
        MalformedTrajectory: too large, not CDR, truncated, or more than ``MAX_POINTS`` points;
        JointNameMismatch: more than ``MAX_JOINT_NAMES`` names.
    """
    if len(raw) > MAX_TRAJECTORY_BYTES:
        raise MalformedTrajectory(f"message of {len(raw)} bytes is larger than the {MAX_TRAJECTORY_BYTES} accepted")
    if len(raw) < 4 or raw[0] != 0 or raw[1] not in (0, 1):
        raise MalformedTrajectory(f"not a CDR message (encapsulation {bytes(raw[:4])!r})")
    u32 = struct.Struct("<I" if raw[1] else ">I")
    base = 4  # CDR alignment counts from the end of the encapsulation header

    def read_u32(off: int) -> tuple[int, int]:
        off = base + ((off - base + 3) & ~3)
        return u32.unpack_from(raw, off)[0], off + 4

    try:
        n_frame, off = read_u32(base + 8)  # after header.stamp (sec, nanosec)
        n_names, off = read_u32(off + n_frame)
        if n_names > MAX_JOINT_NAMES:
            raise JointNameMismatch(f"{n_names} joint names are more than the {MAX_JOINT_NAMES} accepted")
        for _ in range(n_names):
            n_chars, off = read_u32(off)
            off += n_chars
        n_points, off = read_u32(off)
    except struct.error as exc:
        raise MalformedTrajectory(f"truncated JointTrajectory ({len(raw)} bytes)") from exc
    if n_points > MAX_POINTS:
        raise MalformedTrajectory(f"{n_points} points are more than the {MAX_POINTS} accepted")
    return int(n_points)


def _clip(message: str) -> str:
    if len(message) <= MAX_MESSAGE_CHARS:
        return message
    return f"{message[:MAX_MESSAGE_CHARS]}... ({len(message)} characters)"


def decode_trajectory(raw: bytes) -> Any:
    from rclpy.serialization import deserialize_message
    from trajectory_msgs.msg import JointTrajectory

    return deserialize_message(raw, JointTrajectory)


def _replan_reference(raw: bytes, joint_names: Sequence[str] = JOINT_NAMES) -> Reference | None:
    """A re-planned segment (``frame_id`` "replan:...") read by the numpy CDR codec (ms instead of
    0.16 s for 3400 points: ``purpose_ros.trajectory_cdr``), as ``Reference.from_joint_trajectory``
    reads it; None for anything else (read the usual way, exactly as before)."""
    from purpose_ros import trajectory_cdr

    try:
        d = trajectory_cdr.decode(raw)
    except trajectory_cdr.IrregularTrajectory:
        return None
    names = list(d.joint_names)
    if (not d.frame_id.startswith("replan:") or len(d.frame_id) > 64 or len(set(names)) != len(names)
            or set(names) != set(joint_names) or len(d.time_from_start_ns) < 2):
        return None
    order = [names.index(j) for j in joint_names]
    sec, nsec = np.divmod(d.time_from_start_ns, 1_000_000_000)
    t = sec.astype(float) + 1e-9 * nsec.astype(float)
    stamp = float(d.stamp_ns // 1_000_000_000) + 1e-9 * float(d.stamp_ns % 1_000_000_000)
    return Reference(t_s=t, q=d.positions[:, order], qd=d.velocities[:, order], qdd=d.accelerations[:, order],
                     u_ff=d.effort[:, order], start_stamp_s=stamp, source=d.frame_id)


def prepare_message(raw: bytes, options: TrackerOptions, traj_id: int,
                    q_now_rad: np.ndarray | None) -> PreparedTrajectory | Rejection:
    """Serialised ``JointTrajectory`` -> prepared trajectory, or the reason it is rejected."""
    try:
        check_serialised(raw)
        names = tuple(options.robot.joint_names)
        ref = _replan_reference(raw, names)
        if ref is None:
            ref = Reference.from_joint_trajectory(decode_trajectory(raw), names)
        return prepare(ref, options, q_now_rad=q_now_rad, traj_id=traj_id)
    except TrajectoryRejected as exc:
        return Rejection(traj_id, exc.code, _clip(str(exc)))
    except ControlError as exc:
        return Rejection(traj_id, exc.code, _clip(str(exc)))
    except Exception as exc:  # noqa: BLE001 - a malformed message must never kill the node
        return Rejection(traj_id, "malformed",
                         _clip(f"could not read the trajectory: {type(exc).__name__}: {exc}"))
