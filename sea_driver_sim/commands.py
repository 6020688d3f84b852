"""Validation of incoming messages, ROS-free (the node passes plain lists and strings).

A torque command is a ``sensor_msgs/JointState`` carrying only ``name`` and ``effort`` (Nm).
Names are matched to the robot's joints (``joint1..3`` for the reference arm; any robot's from its
URDF) in any order; an empty ``name`` list means the efforts are
in joint order. Anything else (NaN/inf, wrong length, unknown/missing/duplicate names) raises
:class:`~sea_driver_sim.errors.InvalidCommand` and must never be applied.

The simulated world's inputs (``/sim/external_wrench``, ``/sim/external_push``, ``/sim/payload``)
raise :class:`~sea_driver_sim.errors.InvalidSimInput` instead, and are never applied either.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

import msgs_json
from purpose_robot.description import JOINT_NAMES
from sea_driver_sim.errors import InvalidCommand, InvalidReset, InvalidSimInput
from sea_driver_sim.sim import (
    check_external_force,
    check_payload,
    check_pose,
    check_push_duration,
    check_sim_payload,
)

# frame_id values of /sim/external_wrench taken as the world frame (the arm's base frame: x to the
# right, y up, the arm in the x-y plane)
WORLD_FRAME_IDS = ("", "world")


def parse_torque_command(names: Sequence[str], efforts: Sequence[float],
                         joint_names: Sequence[str] = JOINT_NAMES) -> list[float]:
    """Efforts reordered to ``joint_names`` (Nm).

    Raises:
        InvalidCommand: see module docstring; the message says what is wrong.
    """
    n = len(joint_names)
    efforts = list(efforts)
    names = list(names)
    if len(efforts) != n:
        raise InvalidCommand(f"expected {n} efforts, got {len(efforts)}")
    if names and len(names) != n:
        raise InvalidCommand(f"expected {n} names (or none), got {len(names)}")
    try:
        values = [float(v) for v in efforts]
    except (TypeError, ValueError) as exc:
        raise InvalidCommand(f"effort is not numeric: {exc}") from exc
    bad = [i for i, v in enumerate(values) if not math.isfinite(v)]
    if bad:
        raise InvalidCommand(f"non-finite effort at index {bad}: {values}")
    if not names:
        return values
    unknown = sorted(set(names) - set(joint_names))
    if unknown:
        raise InvalidCommand(f"unknown joint names {_clip(repr(unknown))}; expected {list(joint_names)}")
    if len(set(names)) != n:
        raise InvalidCommand(f"duplicate joint names: {_clip(repr(names))}")
    index = {name: i for i, name in enumerate(names)}
    return [values[index[j]] for j in joint_names]


def parse_reset(text: str, n_joints: int = len(JOINT_NAMES)) -> tuple[tuple[float, ...], float | None]:
    """Parse a ``/sea/reset`` JSON request ``{"q_rad": [n], "payload_kg": x}`` (payload optional).

    Raises:
        InvalidReset: not JSON, not an object, or bad pose / payload.
    """
    if len(text) > MAX_RESET_CHARS:
        raise InvalidReset(f"reset of {len(text)} characters is longer than the {MAX_RESET_CHARS} accepted")
    try:
        obj: Any = json.loads(text, parse_constant=_reject_constant)
    except (ValueError, TypeError) as exc:
        raise InvalidReset(f"reset is not valid JSON: {_clip(str(exc))}") from exc
    except RecursionError as exc:  # json raises this, not ValueError, for deep nesting
        raise InvalidReset("reset is not valid JSON: nested too deeply") from exc
    if not isinstance(obj, dict) or "q_rad" not in obj:
        raise InvalidReset('reset must be a JSON object {"q_rad": [q1, q2, q3], "payload_kg": x}')
    extra = sorted(set(obj) - {"q_rad", "payload_kg"})
    if extra:
        raise InvalidReset(f"unknown reset fields {extra}")
    q = obj["q_rad"]
    if not isinstance(q, list) or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in q):
        raise InvalidReset(f"q_rad must be a list of {n_joints} numbers, got {_shown(q)}")
    payload = obj.get("payload_kg")
    if payload is not None and (isinstance(payload, bool) or not isinstance(payload, int | float)):
        raise InvalidReset(f"payload_kg must be a number, got {_shown(payload)}")
    return check_pose(q, "q_rad", n_joints), (None if payload is None else check_payload(payload))


def _reject_constant(token: str) -> float:
    raise ValueError(f"non-finite number {token}")


MAX_SHOWN_CHARS = 200  # a rejection quotes at most this much of the offending value (diagnostics)
MAX_RESET_CHARS = 4096  # a reset is under 100 characters; longer ones are refused unparsed


def _clip(text: str) -> str:
    return text if len(text) <= MAX_SHOWN_CHARS else f"{text[:MAX_SHOWN_CHARS]}... ({len(text)} characters)"


def _shown(value: Any) -> str:
    """``repr(value)``, clipped; a structure nested too deeply for repr is named by its type."""
    try:
        return _clip(repr(value))
    except RecursionError:
        return f"a {type(value).__name__} nested too deeply"


def parse_external_wrench(frame_id: str, force: Sequence[float], torque: Sequence[float],
                          dims: int = 2) -> tuple[float, ...]:
    """The planar force (fx, fy) N of a ``/sim/external_wrench`` (``geometry_msgs/WrenchStamped``);
    ``dims`` 3 (a spatial robot): (fx, fy, fz).

    The force acts at the end effector in the world frame (``header.frame_id`` "" or "world": the
    arm's base frame); a planar arm takes only a planar force, so ``force.z`` must be 0; the torque
    must be 0.

    Raises:
        InvalidSimInput: another frame, a non-zero force.z or torque, a non-finite value or a
            force above ``sim.MAX_EXTERNAL_FORCE_N``.
    """
    if frame_id not in WORLD_FRAME_IDS:
        raise InvalidSimInput(f"external wrench in frame {_clip(repr(frame_id))}: only the world frame "
                              f"('' or 'world') is simulated")
    values = [float(v) for v in (*force, *torque)]
    if not all(math.isfinite(v) for v in values):
        raise InvalidSimInput(f"external wrench has a non-finite value: force {list(force)}, torque {list(torque)}")
    if dims == 3 and any(v != 0.0 for v in values[3:]):
        raise InvalidSimInput(f"external wrench: only a force is simulated (the torque must be 0), got torque "
                              f"{values[3:]}")
    if dims == 2 and (values[2] != 0.0 or any(v != 0.0 for v in values[3:])):
        raise InvalidSimInput(f"external wrench: only a planar force is simulated (force.z and torque must be 0), "
                              f"got force.z {values[2]}, torque {values[3:]}")
    return check_external_force(values[:dims], dims)


def parse_push(text: str, dims: int = 2) -> tuple[tuple[float, ...], float]:
    """A ``/sim/external_push`` JSON request ``{"force_n": [fx, fy], "duration_s": d}``
    (schema ``msgs_json/sim_push.schema.json``): the force (N, world frame) and its duration (s);
    ``dims`` 3 (a spatial robot): ``"force_n": [fx, fy, fz]``.

    Raises:
        InvalidSimInput: not JSON, not the schema, or out of range.
    """
    try:
        obj = msgs_json.decode("sim_push", text, max_chars=MAX_RESET_CHARS)
    except msgs_json.MessageError as exc:
        raise InvalidSimInput(f"push: {exc}") from exc
    return check_external_force(obj["force_n"], dims), check_push_duration(obj["duration_s"])


def parse_sim_payload(value: float) -> float:
    """A ``/sim/payload`` (``std_msgs/Float64``, kg), checked.

    Raises:
        InvalidSimInput: NaN/inf, negative or above ``sim.MAX_SIM_PAYLOAD_KG``.
    """
    return check_sim_payload(value)
