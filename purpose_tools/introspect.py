"""Shared helpers of the ``ros2 topic``-style tools and the recorder (shared/docs/ros2-from-pip.md §9).

Import this module only after ``purpose_ros.localhost.configure()`` (it imports rclpy).

* Graph discovery that waits for the graph to settle (Fast DDS discovery takes up to 0.3 s with
  the project's 250 ms announcement period, endpoints a little longer).
* QoS for a subscriber that matches every publisher of a topic (endpoint QoS has history
  UNKNOWN and cannot be used as is, so a fresh profile is built).
* Message classes from type names, and the recursive ``get_fields_and_field_types`` walk that
  turns any message into plain Python (for the YAML-like echo).
"""

from __future__ import annotations

import importlib
import sys
import time
from collections.abc import Sequence
from typing import Any

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

DISCOVERY_MIN_S = 0.5  # always listen this long before trusting the graph
DISCOVERY_SETTLE_S = 0.5  # ... and until it has not changed for this long
DISCOVERY_MAX_S = 3.0  # give up waiting for a named topic / node after this long
TRUNCATE_LENGTH = 128  # like ros2 topic echo: longer sequences and strings are cut, "..." added


class ToolError(RuntimeError):
    """A user-facing failure of a tool (printed as one line, exit code 1)."""


class UnknownTopicError(ToolError):
    """The topic did not appear in the graph within the discovery wait."""


class UnknownTypeError(ToolError):
    """The topic's message type cannot be imported in this Python environment."""


def run_command(tool: str, args: Any, commands: dict[str, Any]) -> int:
    """Run ``commands[args.command](node, args)`` on a fresh, uniquely named node; its exit code.

    A :class:`ToolError` prints ``error: ...`` and exits 1; Ctrl-C or an external shutdown exits 0.
    """
    import os

    from rclpy.executors import ExternalShutdownException

    rclpy.init()
    node = rclpy.create_node(f"_{tool}_{args.command}_{os.getpid()}")
    code = 0
    try:
        code = commands[args.command](node, args)
    except ToolError as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return code


def hidden(name: str) -> bool:
    """ROS convention: a name whose last token starts with ``_`` is hidden from listings."""
    return name.rsplit("/", 1)[-1].startswith("_")


def spin_for(node: Node, duration_s: float) -> None:
    """Process discovery and callbacks of ``node`` for ``duration_s`` seconds of wall time."""
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        end = time.monotonic() + duration_s
        while rclpy.ok() and time.monotonic() < end:
            executor.spin_once(timeout_sec=min(0.05, max(0.0, end - time.monotonic())))
    finally:
        executor.remove_node(node)
        executor.shutdown()


def _graph_snapshot(node: Node) -> tuple[Any, ...]:
    topics = tuple(sorted((n, tuple(t)) for n, t in node.get_topic_names_and_types()))
    nodes = tuple(sorted(node.get_node_names_and_namespaces()))
    pubs = tuple(len(node.get_publishers_info_by_topic(n)) for n, _ in topics)
    subs = tuple(len(node.get_subscriptions_info_by_topic(n)) for n, _ in topics)
    return topics, nodes, pubs, subs


def wait_for_graph(
    node: Node,
    min_s: float = DISCOVERY_MIN_S,
    settle_s: float = DISCOVERY_SETTLE_S,
    max_s: float = DISCOVERY_MAX_S,
) -> None:
    """Spin until the graph (topics, nodes, endpoint counts) has been stable for ``settle_s``."""
    start = time.monotonic()
    spin_for(node, min_s)
    last = _graph_snapshot(node)
    stable_since = time.monotonic()
    while time.monotonic() - start < max_s and time.monotonic() - stable_since < settle_s:
        spin_for(node, 0.1)
        snap = _graph_snapshot(node)
        if snap != last:
            last, stable_since = snap, time.monotonic()


def wait_for_topic(
    node: Node, topic: str, max_s: float = DISCOVERY_MAX_S, need_publisher: bool = False
) -> str:
    """Wait until ``topic`` is in the graph (and has a publisher if asked); return its type.

    Raises:
        UnknownTopicError: not seen within ``max_s``.
    """
    start = time.monotonic()
    while True:
        types = dict(node.get_topic_names_and_types()).get(topic)
        if types and (not need_publisher or node.get_publishers_info_by_topic(topic)):
            # Give the remaining publishers a moment so the QoS match sees all of them.
            spin_for(node, 0.2)
            return str(types[0])
        if time.monotonic() - start > max_s:
            what = "has no publisher" if types else "not found"
            raise UnknownTopicError(f"topic {topic} {what} (waited {max_s:.1f} s for discovery)")
        spin_for(node, 0.1)


def resolve_topic(name: str) -> str:
    """``joint_states`` -> ``/joint_states`` (the tools run in the root namespace)."""
    return name if name.startswith("/") else "/" + name


def load_msg_class(type_name: str) -> Any:
    """Import a message class from ``pkg/msg/Type`` (or ``pkg/Type``).

    Raises:
        UnknownTypeError: the package or type is not installed.
    """
    parts = type_name.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3:
        raise UnknownTypeError(f"not a message type name: {type_name}")
    try:
        module = importlib.import_module(f"{parts[0]}.{parts[1]}")
        return getattr(module, parts[2])
    except (ImportError, AttributeError) as exc:
        raise UnknownTypeError(f"message type {type_name} is not installed: {exc}") from exc


def matching_qos(
    node: Node, topic: str, depth: int = 10, keep_all: bool = False
) -> tuple[QoSProfile, list[Any]]:
    """A subscriber QoS compatible with every current publisher of ``topic``.

    Reliable only if every publisher is reliable (a reliable reader does not match a best-effort
    writer); transient local only if every publisher is (so latched topics deliver their last
    messages). History is ours to choose: keep-last ``depth``, or keep-all.

    Returns:
        The profile and the publishers' endpoint infos (whose QoS is the *offered* QoS).
    """
    infos = list(node.get_publishers_info_by_topic(topic))
    reliable = bool(infos) and all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
    latched = bool(infos) and all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
    qos = QoSProfile(
        history=HistoryPolicy.KEEP_ALL if keep_all else HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable or not infos else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )
    return qos, infos


def message_to_plain(msg: Any, truncate_length: int | None = TRUNCATE_LENGTH) -> Any:
    """Any rclpy message (or field value) as dicts, lists and scalars, in field order.

    Walks ``get_fields_and_field_types()`` recursively, so it handles every message type.
    Sequences and strings longer than ``truncate_length`` are cut and end in ``"..."``.
    """
    if hasattr(msg, "get_fields_and_field_types"):
        return {
            name: message_to_plain(getattr(msg, name), truncate_length)
            for name in msg.get_fields_and_field_types()
        }
    if isinstance(msg, str):
        if truncate_length is not None and len(msg) > truncate_length:
            return msg[:truncate_length] + "..."
        return msg
    if isinstance(msg, bytes | bytearray):
        msg = list(msg)
    if hasattr(msg, "tolist") and not isinstance(msg, list):  # numpy arrays and array.array
        msg = msg.tolist()
    if isinstance(msg, Sequence):
        items = list(msg)
        cut = truncate_length is not None and len(items) > truncate_length
        if cut:
            items = items[:truncate_length]
        out = [message_to_plain(v, truncate_length) for v in items]
        return out + ["..."] if cut else out
    if hasattr(msg, "item"):  # numpy scalar
        return msg.item()
    return msg


def get_field(msg: Any, path: str) -> Any:
    """``msg.header.stamp`` for ``path = "header.stamp"``; list items with ``points.0.positions``.

    Raises:
        ToolError: a part of the path does not exist.
    """
    value = msg
    for part in path.split("."):
        if part.isdigit() and not hasattr(value, "get_fields_and_field_types"):
            try:
                value = value[int(part)]
                continue
            except (IndexError, TypeError) as exc:
                raise ToolError(f"field {path!r}: no element {part}") from exc
        if not hasattr(value, "get_fields_and_field_types") or part not in value.get_fields_and_field_types():
            raise ToolError(f"field {path!r}: {type(value).__name__} has no field {part!r}")
        value = getattr(value, part)
    return value


def check_field_path(msg_class: Any, path: str) -> None:
    """Check the named fields of ``path`` exist in ``msg_class`` (up to the first list index).

    Raises:
        ToolError: a field does not exist.
    """
    parts = path.split(".")
    prefix = parts[: next((i for i, p in enumerate(parts) if p.isdigit()), len(parts))]
    if prefix:
        get_field(msg_class(), ".".join(prefix))


def to_yaml(value: Any) -> str:
    """Block-style YAML in field order, the way ``ros2 topic echo`` prints (trailing newline)."""
    import yaml

    if not isinstance(value, dict | list):
        return yaml.safe_dump(
            value, default_flow_style=False, sort_keys=False, width=10**6, allow_unicode=True
        ).removesuffix("...\n")
    return yaml.safe_dump(value, default_flow_style=False, sort_keys=False, width=10**6, allow_unicode=True)


def format_message(
    msg: Any, type_name: str, field: str | None = None, truncate_length: int | None = TRUNCATE_LENGTH
) -> str:
    """The echo text of one message (without the ``---`` separator).

    ``std_msgs/msg/String`` carries the project's JSON messages: its data is printed as is
    (``data: {...}``, or just the JSON with ``--field data``), not YAML-quoted and folded.
    """
    if type_name == "std_msgs/msg/String" and field in (None, "data"):
        return (msg.data if field else f"data: {msg.data}") + "\n"
    value = get_field(msg, field) if field else msg
    return to_yaml(message_to_plain(value, truncate_length))
