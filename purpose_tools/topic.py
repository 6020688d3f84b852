"""``ros2 topic`` for this project's pip-installed ROS 2 (no ros2cli on PyPI), built on rclpy.

Usage (from the repo root)::

    python scripts/ros2_topic.py list [-t]
    python scripts/ros2_topic.py info TOPIC [-v]
    python scripts/ros2_topic.py echo TOPIC [--once] [--field F] [--count N] [--full-length]
    python scripts/ros2_topic.py hz TOPIC [--window N] [--duration S]

The output has the shape ``ros2 topic`` prints. DDS stays on loopback (``ROS_DOMAIN_ID`` from the
environment, default 42). A topic that does not appear within the discovery wait is an error
(message, exit code 1).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections import deque

from purpose_ros import localhost  # noqa: E402

localhost.configure()

import rclpy  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from purpose_tools import introspect as ri  # noqa: E402

HZ_WINDOW = 10000  # messages in the rate window (ros2 topic hz's default)
HZ_PRINT_PERIOD_S = 1.0  # a rate line every second


def cmd_list(node: Node, args: argparse.Namespace) -> int:
    ri.wait_for_graph(node, max_s=args.wait)
    for name, types in sorted(node.get_topic_names_and_types()):
        if ri.hidden(name) and not args.include_hidden_topics:
            continue
        print(f"{name} [{', '.join(types)}]" if args.show_types else name)
    return 0


def cmd_info(node: Node, args: argparse.Namespace) -> int:
    topic = ri.resolve_topic(args.topic)
    type_name = ri.wait_for_topic(node, topic, max_s=args.wait)
    ri.wait_for_graph(node, min_s=0.2, max_s=args.wait)
    pubs = node.get_publishers_info_by_topic(topic)
    subs = node.get_subscriptions_info_by_topic(topic)
    types = dict(node.get_topic_names_and_types()).get(topic, [type_name])
    print(f"Type: {', '.join(types)}")
    if args.verbose:
        print(f"\nPublisher count: {len(pubs)}\n")
        for info in pubs:
            print(f"{info}\n")
        print(f"Subscription count: {len(subs)}\n")
        for info in subs:
            print(f"{info}\n")
    else:
        print(f"Publisher count: {len(pubs)}")
        print(f"Subscription count: {len(subs)}")
    return 0


class _Echo:
    def __init__(self, type_name: str, args: argparse.Namespace) -> None:
        self.type_name = type_name
        self.field = args.field
        self.limit = 1 if args.once else args.count
        self.truncate = None if args.full_length else ri.TRUNCATE_LENGTH
        self.received = 0

    @property
    def done(self) -> bool:
        return self.limit is not None and self.received >= self.limit

    def __call__(self, msg: object) -> None:
        if self.done:
            return
        self.received += 1
        sys.stdout.write(ri.format_message(msg, self.type_name, self.field, self.truncate) + "---\n")
        sys.stdout.flush()


def cmd_echo(node: Node, args: argparse.Namespace) -> int:
    topic = ri.resolve_topic(args.topic)
    type_name = ri.wait_for_topic(node, topic, max_s=args.wait, need_publisher=True)
    msg_class = ri.load_msg_class(type_name)
    if args.field:  # fail before waiting for data if the field cannot exist
        ri.check_field_path(msg_class, args.field)
    qos, _ = ri.matching_qos(node, topic, depth=100)
    echo = _Echo(type_name, args)
    node.create_subscription(msg_class, topic, echo, qos)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    end = time.monotonic() + args.duration if args.duration else math.inf
    while rclpy.ok() and not echo.done and time.monotonic() < end:
        executor.spin_once(timeout_sec=0.1)
    return 0


class _Rate:
    """Inter-arrival statistics over the last ``window`` messages (wall clock)."""

    def __init__(self, window: int) -> None:
        self.times_s: deque[float] = deque(maxlen=window + 1)
        self.total = 0

    def __call__(self, _data: bytes) -> None:
        self.times_s.append(time.monotonic())
        self.total += 1

    def line(self) -> str | None:
        if len(self.times_s) < 2:
            return None
        t = list(self.times_s)
        dts = [b - a for a, b in zip(t[:-1], t[1:], strict=True)]
        mean = sum(dts) / len(dts)
        std = math.sqrt(sum((d - mean) ** 2 for d in dts) / len(dts))
        rate = 1.0 / mean if mean > 0 else math.inf
        return (
            f"average rate: {rate:.3f}\n\tmin: {min(dts):.3f}s max: {max(dts):.3f}s "
            f"std dev: {std:.5f}s window: {len(dts) + 1}"
        )


def cmd_hz(node: Node, args: argparse.Namespace) -> int:
    topic = ri.resolve_topic(args.topic)
    type_name = ri.wait_for_topic(node, topic, max_s=args.wait, need_publisher=True)
    msg_class = ri.load_msg_class(type_name)
    qos, _ = ri.matching_qos(node, topic, depth=1000)
    rate = _Rate(args.window)
    node.create_subscription(msg_class, topic, rate, qos, raw=True)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    start = time.monotonic()
    next_print = start + HZ_PRINT_PERIOD_S
    end = start + args.duration if args.duration else math.inf
    while rclpy.ok() and time.monotonic() < end:
        executor.spin_once(timeout_sec=0.02)
        if time.monotonic() >= next_print and next_print < end - 1e-3:
            next_print += HZ_PRINT_PERIOD_S
            line = rate.line()
            print(line if line else "no new messages", flush=True)
    line = rate.line()
    if args.duration:
        print(line if line else f"no messages on {topic} in {args.duration:.1f} s", flush=True)
    return 0 if rate.total > 0 else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ros2_topic.py", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--wait",
        type=float,
        default=ri.DISCOVERY_MAX_S,
        help="longest discovery wait, s (default %(default)s)",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("list", help="topics in the graph")
    p.add_argument("-t", "--show-types", action="store_true", help="also print each topic's type")
    p.add_argument("--include-hidden-topics", action="store_true")
    p = sub.add_parser("info", help="type, publisher and subscription counts of a topic")
    p.add_argument("topic")
    p.add_argument("-v", "--verbose", action="store_true", help="nodes, type hash and QoS of every endpoint")
    p = sub.add_parser("echo", help="print messages as YAML")
    p.add_argument("topic")
    p.add_argument("--once", action="store_true", help="print one message and exit")
    p.add_argument("--count", type=int, default=None, help="exit after N messages")
    p.add_argument("--field", default=None, help="print only this field (dotted path, e.g. header.stamp)")
    p.add_argument(
        "--full-length",
        action="store_true",
        help=f"do not cut sequences and strings at {ri.TRUNCATE_LENGTH} items",
    )
    p.add_argument("--duration", type=float, default=None, help="exit after S seconds")
    p = sub.add_parser("hz", help="receive rate of a topic")
    p.add_argument("topic")
    p.add_argument(
        "--window", "-w", type=int, default=HZ_WINDOW, help="messages in the window (default %(default)s)"
    )
    p.add_argument(
        "--duration", type=float, default=None, help="print the final rate and exit after S seconds"
    )
    return parser


COMMANDS = {"list": cmd_list, "info": cmd_info, "echo": cmd_echo, "hz": cmd_hz}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return ri.run_command("ros2_topic", args, COMMANDS)


if __name__ == "__main__":
    sys.exit(main())
