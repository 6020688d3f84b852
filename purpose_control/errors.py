"""Named exceptions of the tracker (never a bare ``Exception``).

Every rejection of a trajectory raises a :class:`TrajectoryRejected` subclass whose ``code`` is a
stable machine-readable word (it goes into ``/tracker/status`` as ``reason``) and whose message
says what was wrong, where, and by how much.
"""

from __future__ import annotations


class ControlError(Exception):
    """Base class of every error of ``purpose_control``."""

    code = "control_error"


class TrajectoryRejected(ControlError, ValueError):
    """A trajectory failed validation; it is not executed and the tracker keeps its state."""

    code = "rejected"


class MalformedTrajectory(TrajectoryRejected):
    """Missing points, fields of the wrong length, or fewer than two points."""

    code = "malformed"


class JointNameMismatch(TrajectoryRejected):
    """``joint_names`` differ from the robot's (``joint1..3``, in any order, each once)."""

    code = "joint_names"


class NonIncreasingTime(TrajectoryRejected):
    """``time_from_start`` is not strictly increasing (or does not start at >= 0)."""

    code = "time_not_increasing"


class NonFiniteValue(TrajectoryRejected):
    """A NaN or infinity in times, positions, velocities, accelerations or efforts."""

    code = "non_finite"


class PositionLimitViolation(TrajectoryRejected):
    """A position outside the joint range (beyond the tolerance)."""

    code = "position_limit"


class SpeedLimitViolation(TrajectoryRejected):
    """A velocity above the joint's speed cap (beyond the tolerance)."""

    code = "speed_limit"


class TorqueLimitViolation(TrajectoryRejected):
    """A feedforward torque (``effort``) above the joint's torque limit (beyond the tolerance)."""

    code = "torque_limit"


class StartMismatch(TrajectoryRejected):
    """The trajectory does not start close to the measured state."""

    code = "start_mismatch"


class NoCurrentState(TrajectoryRejected):
    """No recent measured state to check the start against."""

    code = "no_state"


class GainComputationError(ControlError):
    """The Riccati pass failed (non-finite or non-positive-definite matrices)."""

    code = "gains_failed"
