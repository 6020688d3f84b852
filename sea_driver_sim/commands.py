"""Validation of incoming messages, ROS-free (the node passes plain lists and strings).

A torque command is a ``sensor_msgs/JointState`` carrying only ``name`` and ``effort`` (Nm).
Names are matched to ``joint1..3`` in any order; an empty ``name`` list means the efforts are
in joint order. Anything else (NaN/inf, wrong length, unknown/missing/duplicate names) raises
:class:`~sea_driver_sim.errors.InvalidCommand` and must never be applied.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

from purpose_robot.description import JOINT_NAMES
from sea_driver_sim.errors import InvalidCommand, InvalidReset
from sea_driver_sim.sim import check_payload, check_pose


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


def parse_reset(text: str) -> tuple[tuple[float, float, float], float | None]:
    """Parse a ``/sea/reset`` JSON request ``{"q_rad": [3], "payload_kg": x}`` (payload optional).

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
        raise InvalidReset(f"q_rad must be a list of 3 numbers, got {_shown(q)}")
    payload = obj.get("payload_kg")
    if payload is not None and (isinstance(payload, bool) or not isinstance(payload, int | float)):
        raise InvalidReset(f"payload_kg must be a number, got {_shown(payload)}")
    return check_pose(q), (None if payload is None else check_payload(payload))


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
