"""Work done off the 1 kHz path, in a separate process: decode, validate, compute gains.

A 4 s trajectory is 4000 points; turning the message into arrays (~20 ms of Python) and the
TV-LQR pass (~0.4 s) would stall the executor thread, and in a thread they would still hold the
GIL for milliseconds at a time. So the node hands the *serialised* message to one worker
process (``multiprocessing`` spawn context) and gets back a :class:`PreparedTrajectory` or a
rejection. The worker ignores SIGINT (the node shuts it down).
"""

from __future__ import annotations

import math
import os
import signal
import struct
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from purpose_control.errors import (
    ControlError,
    GainComputationError,
    JointNameMismatch,
    MalformedTrajectory,
    TrajectoryRejected,
)
from purpose_control.reference import MAX_POINTS, Reference, UrdfArm
from purpose_control.tracker import PreparedTrajectory, TrackerOptions, prepare
from purpose_control.tvlqr import gap_fraction, reference_gap
from purpose_robot.description import JOINT_NAMES, Robot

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
    """Process initialiser: ignore SIGINT and exit with the parent. The CasADi functions are built
    by :func:`warm_up`, which the node submits first with its options (the run's robot and
    weights: another robot's worker never builds the reference arm's functions)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()

    def watch_parent() -> None:  # a SIGKILLed node cannot shut its pool down: do not outlive it
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(0)

    threading.Thread(target=watch_parent, name="parent-watch", daemon=True).start()


# The worker's instance of each robot it served, by value. A UrdfArm arrives pickled with every
# trajectory's options, without its URDF dynamics (CasADi functions, 0.4-2 s to build: the hold
# point's torque needs them); the lru caches of the linearisation hit by value anyway.
_ROBOTS: dict[UrdfArm, UrdfArm] = {}
MAX_ROBOTS = 4


def worker_robot(robot: Robot | UrdfArm) -> Robot | UrdfArm:
    """This process's instance of ``robot`` (an equal ``UrdfArm`` seen before, with its dynamics
    built), else ``robot`` itself, kept for the next trajectory; a planar ``Robot`` as it is."""
    if not isinstance(robot, UrdfArm):
        return robot
    kept = _ROBOTS.get(robot)
    if kept is not None:
        return kept
    if len(_ROBOTS) >= MAX_ROBOTS:
        _ROBOTS.pop(next(iter(_ROBOTS)))
    _ROBOTS[robot] = robot
    return robot


def warm_up_message(options: TrackerOptions) -> bytes:
    """A serialised ``JointTrajectory`` for ``options.robot`` at rest at its start pose (every joint
    at 0, clipped into its range: the driver's default start), gravity's torque as the
    feedforward at ``options.payload_kg``, two compiled Riccati chunks of steps long (at least 2)."""
    from purpose_control.reference import arm_dynamics
    from purpose_control.tvlqr import riccati_chunk_steps
    from purpose_ros import trajectory_cdr

    robot = options.robot
    n = robot.n_joints
    q = np.clip(np.zeros(n), robot.q_min, robot.q_max)
    u = np.asarray(arm_dynamics(robot).tau(q, np.zeros(n), np.zeros(n), options.payload_kg), dtype=float).ravel()
    steps = 2 * riccati_chunk_steps(2 * n)
    t_s = options.lqr.dt_s * np.arange(steps + 1)
    rest = np.zeros((steps + 1, n))
    return trajectory_cdr.encode(0, "", robot.joint_names, t_s, np.tile(q, (steps + 1, 1)), rest, rest,
                                 np.tile(u, (steps + 1, 1)))


def warm_up(options: TrackerOptions | None = None) -> float:
    """Build what the gains of ``options`` (the node's: robot, weights, payload; default the
    reference arm's defaults) will use, by preparing one short trajectory at rest through
    :func:`prepare_message`: the decoder, the robot's dynamics (a URDF robot's, kept by
    :func:`worker_robot`), its linearisation function and the compiled Riccati chunk of its state
    count and weights (loaded from the disk cache, or compiled once per machine: seconds; none
    from 14 states, where the gains take the numpy steps). Nothing of another robot is built.
    Returns the time it took, s.

    Raises:
        GainComputationError: the warm-up trajectory was rejected (its reason).
    """
    t0 = time.perf_counter()
    o = options if options is not None else TrackerOptions()
    o = replace(o, robot=worker_robot(o.robot))
    # (a robot whose start pose needs more than its continuous torques is still warmed up: the
    # torque check is numpy only, nothing to build)
    rest = replace(o, validation=replace(o.validation, torque_tolerance_nm=math.inf))
    ready = prepare_message(warm_up_message(o), rest, -1, None)
    if isinstance(ready, Rejection):
        raise GainComputationError(f"the gain worker's warm-up trajectory was rejected: {ready.code}: {ready.message}")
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


# The re-planned segment whose gains this worker last computed (not reused), and the options they
# were computed with: the next segment close to it takes them (``TrackerOptions.gain_reuse``).
_GAIN_BASE: list[tuple[TrackerOptions, PreparedTrajectory]] = []
_BASE_LOCK = threading.Lock()
# A segment that took the base's gains while this fraction of the limits away from it has its own
# computed after the answer, in a thread of this process (off the tracker's path; its GIL is this
# process's), and becomes the base: the next segments stay close to a base and take its gains
# (measured: a segment whose gains were computed in the call was ready 29 ms later, p99).
REFRESH_AT = 0.5
_REFRESH: list[threading.Thread] = []


def _refresh_base(options: TrackerOptions, ref: Reference) -> None:
    try:
        prepared = prepare(ref, replace(options, gain_reuse=None))
    except Exception:  # noqa: BLE001 - a base not refreshed only costs the next segment a computation
        return
    with _BASE_LOCK:
        _GAIN_BASE[:] = [(options, prepared)]


# the last trajectory prepared that was not a re-planned segment (the plan the re-plans start from):
# its id, options and result, until the node says when it started (:func:`seed_base`)
_LAST_PLAN: list[tuple[int, TrackerOptions, PreparedTrajectory]] = []


def seed_base(traj_id: int, start_stamp_s: float) -> bool:
    """The plan ``traj_id`` started at ``start_stamp_s`` (the states' clock; the node calls this
    when it activates a plan with no stamp of its own): it becomes the base of the re-planned
    segments that follow (the first of them took 19-22 ms for its gains and was dropped late).
    True if this worker had prepared it."""
    if not _LAST_PLAN or _LAST_PLAN[0][0] != traj_id or start_stamp_s <= 0.0:
        return False
    _, options, prepared = _LAST_PLAN[0]
    seeded = replace(prepared, reference=replace(prepared.reference, start_stamp_s=float(start_stamp_s)))
    with _BASE_LOCK:
        _GAIN_BASE[:] = [(options, seeded)]
    return True


def wait_refresh(timeout_s: float = 5.0) -> None:
    """Wait for a base refresh in progress (tests)."""
    for t in list(_REFRESH):
        t.join(timeout_s)


def prepare_message(raw: bytes, options: TrackerOptions, traj_id: int,
                    q_now_rad: np.ndarray | None) -> PreparedTrajectory | Rejection:
    """Serialised ``JointTrajectory`` -> prepared trajectory, or the reason it is rejected."""
    t0 = time.perf_counter()
    try:
        check_serialised(raw)
        options = replace(options, robot=worker_robot(options.robot))
        names = tuple(options.robot.joint_names)
        ref = _replan_reference(raw, names)
        if ref is None:
            ref = Reference.from_joint_trajectory(decode_trajectory(raw), names)
            prepared = prepare(ref, options, q_now_rad=q_now_rad, traj_id=traj_id)
            _LAST_PLAN[:] = [(traj_id, options, prepared)]
        else:   # a re-planned segment: the gains of the last one computed, where close enough
            with _BASE_LOCK:
                base = _GAIN_BASE[0][1] if _GAIN_BASE and _GAIN_BASE[0][0] == options else None
            prepared = prepare(ref, options, q_now_rad=q_now_rad, traj_id=traj_id, base=base)
            if not prepared.gains.reused and ref.start_stamp_s > 0.0:
                with _BASE_LOCK:
                    _GAIN_BASE[:] = [(options, prepared)]
            elif prepared.gains.reused and base is not None and options.gain_reuse is not None:
                gap = reference_gap(base.reference, prepared.reference, prepared.gains.dt_s)
                busy = any(t.is_alive() for t in _REFRESH)
                if gap is not None and gap_fraction(gap[1], options.gain_reuse) > REFRESH_AT and not busy:
                    t = threading.Thread(target=_refresh_base, args=(options, prepared.reference),
                                         name="gain-base-refresh", daemon=True)
                    _REFRESH[:] = [t]
                    t.start()
        object.__setattr__(prepared, "prepare_s", time.perf_counter() - t0)   # (frozen; no __post_init__ again)
        return prepared
    except TrajectoryRejected as exc:
        return Rejection(traj_id, exc.code, _clip(str(exc)))
    except ControlError as exc:
        return Rejection(traj_id, exc.code, _clip(str(exc)))
    except Exception as exc:  # noqa: BLE001 - a malformed message must never kill the node
        return Rejection(traj_id, "malformed",
                         _clip(f"could not read the trajectory: {type(exc).__name__}: {exc}"))
