"""ROS parameters declared once: name, default, unit, range or choices, read-only, description.

One table per node (as ros2_control's joint_trajectory_controller generates its parameters from
one YAML): the node declares it with :func:`declare_all`, which gives rclpy the ranges and the
read-only flag (``ros2 param describe`` shows them; ``ros2 param set`` on a running node is
refused with the reason, never accepted and ignored), checks every start value (range, choices,
list length, NaN), and refuses a ``-p name:=value`` for a name the node does not have (rclpy would
drop it silently, so a typo went unnoticed). ``docs/parameters.md`` is generated from the tables
(``scripts/parameter_docs.py``).

Kept free of rclpy imports at module level so the tables can be read (docs, tests, run_stack's
checks) without a ROS context.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

# Parameters every rclpy node declares itself: never "unknown".
BUILTIN_PARAMETERS = frozenset({"use_sim_time", "start_type_description_service"})


class InvalidParameter(ValueError):
    """A parameter value the node cannot run with, or a name it does not have (the message names it)."""


@dataclass(frozen=True)
class Param:
    """One node parameter.

    Attributes:
        name: the ROS name.
        default: the default; its type is the parameter's (bool, int, float, str or a list of them).
        description: what it does, with its unit.
        low, high: inclusive range of a number, or of every element of a list of numbers.
        choices: the values a string (or number) may take.
        length: the number of elements a list must have.
        read_only: applied at start only (True for every parameter the node cannot change live):
            a set on the running node is refused with the reason.
    """

    name: str
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[Any, ...] | None = None
    length: int | None = None
    read_only: bool = True

    def constraint(self) -> str:
        """The rule in words ('' if none): for the descriptor and the docs."""
        parts = []
        if self.low is not None and self.high is not None:
            parts.append(f"in [{self.low:g}, {self.high:g}]")
        elif self.low is not None:
            parts.append(f">= {self.low:g}")
        elif self.high is not None:
            parts.append(f"<= {self.high:g}")
        if self.choices is not None:
            parts.append("one of " + ", ".join(repr(c) for c in self.choices))
        if self.length is not None:
            parts.append(f"{self.length} values")
        return "; ".join(parts)

    def check(self, value: Any, node_name: str = "") -> Any:
        """``value`` if this parameter can take it; raises :class:`InvalidParameter` naming it."""
        where = f"{node_name}:{self.name}" if node_name else self.name
        items: Sequence[Any] = value if isinstance(value, (list, tuple)) else [value]
        if isinstance(value, (list, tuple)) and self.length is not None and len(value) != self.length:
            raise InvalidParameter(f"parameter {where} needs {self.length} values, got {len(value)}: {list(value)!r}")
        for v in items:
            if isinstance(v, float) and not math.isfinite(v):
                raise InvalidParameter(f"parameter {where} must be finite, got {value!r}")
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                if self.low is not None and v < self.low or self.high is not None and v > self.high:
                    raise InvalidParameter(f"parameter {where} must be {self.constraint()}, got {value!r}")
        if self.choices is not None and value not in self.choices:
            raise InvalidParameter(f"parameter {where} must be {self.constraint()}, got {value!r}")
        return value


def descriptor(p: Param) -> Any:
    """The rclpy ``ParameterDescriptor`` of ``p`` (range for scalar numbers, read-only, rule)."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    d = ParameterDescriptor(description=p.description, read_only=p.read_only,
                            additional_constraints=p.constraint())
    scalar = isinstance(p.default, (int, float)) and not isinstance(p.default, bool)
    if scalar and p.low is not None and p.high is not None:
        if isinstance(p.default, float):
            d.floating_point_range = [FloatingPointRange(from_value=float(p.low), to_value=float(p.high), step=0.0)]
        else:
            d.integer_range = [IntegerRange(from_value=int(p.low), to_value=int(p.high), step=1)]
    return d


def declare_all(node: Any, params: Iterable[Param], check_unknown: bool = True) -> dict[str, Any]:
    """Declare every parameter of ``params`` on an rclpy ``node`` and check its start value.

    Args:
        check_unknown: refuse overrides (``-p name:=value``) of names not in ``params``; False
            where several nodes share a process's global overrides (the rt host checks them
            together with :func:`unknown_overrides`).

    Returns:
        the checked values by name.

    Raises:
        InvalidParameter: a value out of its range, a wrong type, or an unknown name.
    """
    from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException

    params = tuple(params)
    values: dict[str, Any] = {}
    name = node.get_name()
    for p in params:
        try:
            value = node.declare_parameter(p.name, p.default, descriptor(p)).value
        except InvalidParameterValueException as exc:  # rclpy's range check of the descriptor
            given = getattr(node, "_parameter_overrides", {}).get(p.name)
            got = given.value if given is not None else "?"
            raise InvalidParameter(f"parameter {name}:{p.name} must be {p.constraint()}, got {got!r}") from exc
        except InvalidParameterTypeException as exc:
            raise InvalidParameter(f"parameter {name}:{p.name} expects {type(p.default).__name__} "
                                   f"(e.g. {p.default!r}): {exc}") from exc
        values[p.name] = p.check(value, name)
    if check_unknown:
        unknown = unknown_overrides(node, {p.name for p in params})
        if unknown:
            raise InvalidParameter(unknown_message(name, unknown, params))
    return values


def unknown_overrides(node: Any, declared: Iterable[str]) -> list[str]:
    """Names given to ``node`` on its command line (``-p``, parameter files) that it does not declare."""
    known = set(declared) | BUILTIN_PARAMETERS
    return sorted(n for n in getattr(node, "_parameter_overrides", {}) if n not in known)


def unknown_message(node_name: str, unknown: Iterable[str], params: Iterable[Param]) -> str:
    """The refusal of unknown names, with the nearest declared names as a hint."""
    import difflib

    names = [p.name for p in params]
    parts = []
    for n in unknown:
        near = difflib.get_close_matches(n, names, n=1)
        parts.append(f"{n!r}" + (f" (did you mean {near[0]!r}?)" if near else ""))
    return f"{node_name}: unknown parameter(s) {', '.join(parts)}"


def table(params: Iterable[Param]) -> dict[str, Param]:
    """The parameters by name."""
    return {p.name: p for p in params}


def check_override(params: Iterable[Param], name: str, text: str, node_name: str = "") -> Any:
    """Check one ``-p name:=text`` against a node's table without ROS (run_stack's children):
    the name must exist, the text must parse to the parameter's type (YAML, as rclpy reads it)
    and satisfy its rule. Returns the value; raises :class:`InvalidParameter`."""
    import yaml

    by_name = table(params)
    if name in BUILTIN_PARAMETERS:
        return yaml.safe_load(text)
    if name not in by_name:
        raise InvalidParameter(unknown_message(node_name or "node", [name], by_name.values()))
    p = by_name[name]
    value = yaml.safe_load(text)
    # rclpy's typing: a parameter keeps its default's type (an int for a float is refused)
    kind = type(p.default)
    if isinstance(p.default, list):
        elem = type(p.default[0]) if p.default else None
        ok = isinstance(value, list) and (elem is None or all(type(v) is elem for v in value))
    elif kind is str:
        value = "" if text == "" else value
        ok = isinstance(value, str)
    else:
        ok = type(value) is kind
    if not ok:
        raise InvalidParameter(f"parameter {node_name + ':' if node_name else ''}{name} expects "
                               f"{kind.__name__} (e.g. {p.default!r}), got {text!r}")
    return p.check(value, node_name)
