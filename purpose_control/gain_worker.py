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
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from purpose_control.errors import ControlError, TrajectoryRejected
from purpose_control.reference import Reference
from purpose_control.tracker import PreparedTrajectory, TrackerOptions, prepare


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


def warm_up() -> float:
    """Build the linearisation function and the serialisation support; returns a dummy figure."""
    from purpose_control.tvlqr import linearization_function

    linearization_function()
    from rclpy.serialization import deserialize_message  # noqa: F401
    from trajectory_msgs.msg import JointTrajectory  # noqa: F401
    return 0.0


def decode_trajectory(raw: bytes) -> Any:
    from rclpy.serialization import deserialize_message
    from trajectory_msgs.msg import JointTrajectory

    return deserialize_message(raw, JointTrajectory)


def prepare_message(raw: bytes, options: TrackerOptions, traj_id: int,
                    q_now_rad: np.ndarray | None) -> PreparedTrajectory | Rejection:
    """Serialised ``JointTrajectory`` -> prepared trajectory, or the reason it is rejected."""
    try:
        ref = Reference.from_joint_trajectory(decode_trajectory(raw))
        return prepare(ref, options, q_now_rad=q_now_rad, traj_id=traj_id)
    except TrajectoryRejected as exc:
        return Rejection(traj_id, exc.code, str(exc))
    except ControlError as exc:
        return Rejection(traj_id, exc.code, str(exc))
    except Exception as exc:  # noqa: BLE001 - a malformed message must never kill the node
        return Rejection(traj_id, "malformed", f"could not read the trajectory: {type(exc).__name__}: {exc}")
