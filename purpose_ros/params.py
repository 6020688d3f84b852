"""ROS parameters declared once: name, default, unit, range or choices, read-only, description.

One table per node (as ros2_control's joint_trajectory_controller generates its parameters from
one YAML): the node declares it with :func:`declare_all`, which gives rclpy the ranges (``ros2
param describe`` shows them with the rule and whether the parameter is read-only), checks every
start value (range, choices, list length, NaN), and refuses a ``-p name:=value`` for a name the
node does not have (rclpy would drop it silently, so a typo went unnoticed). ``docs/parameters.md``
is generated from the tables (``scripts/parameter_docs.py``).

The node's core reads a frozen, typed options object, not loose ``get_parameter`` calls: a
dataclass per node checked against its table by :func:`options_of` (same names in the same order,
types, defaults; its docstring lists each field with the table's description and unit), built
from the declared values by :func:`build`.

``ros2 param set`` on a running node (:func:`watch_live`): a read-only parameter is refused with
"read-only: restart the node to change <name>"; a live one (``read_only=False`` in the table) is
checked like a start value (rclpy refuses a wrong type and a scalar outside its range first, with
the range; an int for a float parameter is taken as that float) and, once accepted, applied: the
node gets the new options object and the old one.

Kept free of rclpy imports at module level so the tables can be read (docs, tests, run_stack's
checks) without a ROS context.
"""

from __future__ import annotations

import math
import sys
import typing
from array import array
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import MISSING, dataclass, fields, is_dataclass, replace
from typing import Any, TypeVar

T = TypeVar("T")

# Parameters every rclpy node declares itself: never "unknown".
BUILTIN_PARAMETERS = frozenset({"use_sim_time", "start_type_description_service"})


class InvalidParameter(ValueError):
    """A parameter value the node cannot run with, or a name it does not have (the message names it)."""


def robot_parameters(urdf_path: str, actuators_path: str) -> Any:
    """The robot of a node's ``robot_urdf`` + ``robot_actuators`` (a ``RobotModel``; None when both
    are empty: the reference arm), as ``purpose_robot.robot_files.robot_from_parameters``.

    Raises:
        InvalidParameter: only one given, or a file the robot loader refuses (its message)."""
    from purpose_robot.robot_files import RobotFileError, robot_from_parameters

    try:
        return robot_from_parameters(urdf_path, actuators_path)
    except RobotFileError as exc:
        raise InvalidParameter(str(exc)) from None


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
            a set on the running node is refused with the reason; False: ``ros2 param set``
            applies it to the running node (:func:`watch_live`).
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
        if isinstance(value, array):  # rclpy's array parameters
            value = list(value)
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

    # read_only stays False for rclpy: rclpy would refuse a set of a read-only parameter before
    # the node's callback with its own words; the callback of watch_live refuses it with the fix
    # ("restart the node"), and the rule says it
    rule = "; ".join(x for x in (p.constraint(), "read-only: set at start (restart the node to change it)"
                                 if p.read_only else "live: ros2 param set applies it") if x)
    d = ParameterDescriptor(description=p.description, read_only=False, additional_constraints=rule)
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


# ------------------------------------------------------------------ one typed options object


def field_type(p: Param) -> Any:
    """The options field type of ``p``: its default's type; a list is a tuple of its elements' type."""
    if isinstance(p.default, list):
        elem = type(p.default[0]) if p.default else str
        return tuple[elem, ...]  # type: ignore[valid-type]
    return type(p.default)


def field_default(p: Param) -> Any:
    """The options field default of ``p`` (a list as a tuple: the options object is frozen)."""
    return tuple(p.default) if isinstance(p.default, list) else p.default


def _type_name(t: Any) -> str:
    return t.__name__ if isinstance(t, type) and not typing.get_args(t) else str(t)


def options_of(params: Iterable[Param]) -> Callable[[type[T]], type[T]]:
    """Class decorator: check a frozen dataclass against a parameter table and document its fields.

    The class must have exactly the table's names, in its order, each annotated with
    :func:`field_type` and defaulting to :func:`field_default`; anything else raises
    ``TypeError`` when the module is imported (the two cannot drift). The docstring gets one line
    per field: type, description with unit, rule, live or read-only.
    """
    table_ = tuple(params)

    def check(cls: type[T]) -> type[T]:
        if not is_dataclass(cls) or not cls.__dataclass_params__.frozen:  # type: ignore[attr-defined]
            raise TypeError(f"{cls.__name__}: options_of needs a frozen dataclass")
        hints = typing.get_type_hints(cls, vars(sys.modules[cls.__module__]))
        got = [f.name for f in fields(cls)]
        want = [p.name for p in table_]
        if got != want:
            raise TypeError(f"{cls.__name__} fields {got} are not the parameter table's {want}")
        lines = []
        for f, p in zip(fields(cls), table_, strict=True):
            if hints[f.name] != field_type(p):
                raise TypeError(f"{cls.__name__}.{f.name} is {_type_name(hints[f.name])}, the table's type is "
                                f"{_type_name(field_type(p))}")
            if f.default is MISSING or f.default != field_default(p) or type(f.default) is not type(field_default(p)):
                raise TypeError(f"{cls.__name__}.{f.name} defaults to {f.default!r}, the table to {p.default!r}")
            rule = p.constraint()
            lines.append(f"    {p.name} ({_type_name(field_type(p))}): {p.description}"
                         + (f" [{rule}]" if rule else "") + (" (read-only)" if p.read_only else " (live)"))
        cls.__doc__ = (cls.__doc__ or cls.__name__).rstrip() + "\n\nFields (the parameter table):\n" + "\n".join(lines)
        return cls

    return check


def _as_field(p: Param, value: Any) -> Any:
    """``value`` as the options field holds it: a tuple for a list, a float for a float parameter."""
    if isinstance(p.default, list):
        floats = bool(p.default) and isinstance(p.default[0], float)
        return tuple(float(v) if floats else v for v in value)
    if isinstance(p.default, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def build(cls: type[T], values: Mapping[str, Any], params: Iterable[Param]) -> T:
    """An options object of ``cls`` (checked by :func:`options_of`) from checked values by name
    (``declare_all``'s result); lists become tuples."""
    by_name = table(params)
    return cls(**{name: _as_field(by_name[name], v) for name, v in values.items()})


# ------------------------------------------------------------------ live set


def read_only_reason(name: str) -> str:
    """The reason a set of a read-only parameter is refused."""
    return f"read-only: restart the node to change {name}"


def watch_live(node: Any, params: Iterable[Param], cls: type[T], get: Callable[[], T],
               apply: Callable[[T, T], None]) -> None:
    """Take ``ros2 param set`` on a running ``node`` (after :func:`declare_all`).

    An on-set callback refuses a read-only parameter (:func:`read_only_reason`) and checks a live
    one like a start value (the reason names the parameter and its rule); rclpy refuses a wrong
    type and a scalar out of its descriptor's range (NaN too) before it, with the range. A
    pre-set callback takes an int for a float parameter as that float (``ros2 param set`` types
    ``20`` as an integer). After an accepted set, ``apply(old, new)`` gets the options object
    before and after (``cls``, built with :func:`build`; ``get`` returns the current one); it
    runs on the executor thread. Names not in ``params`` (``use_sim_time``) are left to rclpy.
    """
    from rcl_interfaces.msg import SetParametersResult
    from rclpy.parameter import Parameter

    by_name = table(params)
    node_name = node.get_name()

    def coerce(parameters: list[Any]) -> list[Any]:
        out = []
        for prm in parameters:
            p = by_name.get(prm.name)
            if (p is not None and isinstance(p.default, float) and prm.type_ == Parameter.Type.INTEGER):
                prm = Parameter(prm.name, Parameter.Type.DOUBLE, float(prm.value))
            out.append(prm)
        return out

    def on_set(parameters: list[Any]) -> Any:
        for prm in parameters:
            p = by_name.get(prm.name)
            if p is None:
                continue
            if p.read_only:
                return SetParametersResult(successful=False, reason=read_only_reason(prm.name))
            try:
                p.check(prm.value, node_name)
            except InvalidParameter as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def post_set(parameters: list[Any]) -> None:
        changes = {prm.name: _as_field(by_name[prm.name], prm.value) for prm in parameters if prm.name in by_name}
        if changes:
            old = get()
            apply(old, replace(old, **changes))  # type: ignore[type-var]

    node.add_pre_set_parameters_callback(coerce)
    node.add_on_set_parameters_callback(on_set)
    node.add_post_set_parameters_callback(post_set)


# ------------------------------------------------------------------ log verbosity

LOG_LEVELS = ("debug", "info", "warn", "error", "fatal")
DEFAULT_LOG_LEVEL = "info"


def log_level_param() -> Param:
    """The ``log_level`` row every node's table ends with (live)."""
    return Param("log_level", DEFAULT_LOG_LEVEL,
                 "severity of this node's log: messages below it are dropped (rclpy's logger and the "
                 "node's Python logger; at start only if given, so --log-level still works)",
                 choices=LOG_LEVELS, read_only=False)


def apply_log_level(node: Any, level: str, *python_loggers: Any) -> None:
    """Set ``node``'s rclpy logger (and ``python_loggers``, ``logging.Logger``s) to ``level``."""
    import logging

    from rclpy.logging import LoggingSeverity

    node.get_logger().set_level(getattr(LoggingSeverity, level.upper()))
    for lg in python_loggers:
        lg.setLevel({"warn": logging.WARNING, "fatal": logging.CRITICAL}.get(level, getattr(logging, level.upper())))


# ------------------------------------------------------------------ the mains


def refuse_start(program: str, exc: Exception, shutdown: bool = True) -> int:
    """A node's main refusing its parameters: one line on stderr, no traceback, exit code 2.

    ``exc``: the refusal (:class:`InvalidParameter`: a value out of range, a wrong type, an
    unknown name; or a node's own configuration error). ``shutdown``: also shut rclpy down
    (``rclpy.try_shutdown``; False where the main's ``finally`` does it).

    Usage: ``except InvalidParameter as exc: return refuse_start("tracker", exc)``.
    """
    print(f"{program}: invalid parameter: {exc}", file=sys.stderr)
    if shutdown:
        import rclpy

        rclpy.try_shutdown()
    return 2
