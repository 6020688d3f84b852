"""``ros2 node`` for this project's pip-installed ROS 2, built on rclpy.

Usage (from the repo root)::

    python scripts/ros2_node.py list [-a]
    python scripts/ros2_node.py info NODE

Hidden nodes (name starting with ``_``, such as these tools' own) are listed only with ``-a``.
An unknown node is an error (message, exit code 1) after the discovery wait.
"""

from __future__ import annotations

import argparse
import sys
import time

from purpose_ros import localhost  # noqa: E402

localhost.configure()

from rclpy.node import Node  # noqa: E402

from purpose_tools import introspect as ri  # noqa: E402


def _full_name(name: str, namespace: str) -> str:
    return (namespace.rstrip("/") + "/" + name) if namespace else "/" + name


def cmd_list(node: Node, args: argparse.Namespace) -> int:
    ri.wait_for_graph(node, max_s=args.wait)
    names = sorted({_full_name(n, ns) for n, ns in node.get_node_names_and_namespaces()})
    for name in names:
        if args.all or not ri.hidden(name):
            print(name)
    return 0


def _find_node(node: Node, full_name: str, max_s: float) -> tuple[str, str]:
    start = time.monotonic()
    while True:
        for n, ns in node.get_node_names_and_namespaces():
            if _full_name(n, ns) == full_name:
                ri.wait_for_graph(node, min_s=0.3, max_s=max_s)  # endpoints arrive after the node
                return n, ns
        if time.monotonic() - start > max_s:
            raise ri.ToolError(f"node {full_name} not found (waited {max_s:.1f} s for discovery)")
        ri.spin_for(node, 0.1)


def cmd_info(node: Node, args: argparse.Namespace) -> int:
    full = ri.resolve_topic(args.node)
    name, namespace = _find_node(node, full, args.wait)
    sections = [
        ("Subscribers", node.get_subscriber_names_and_types_by_node(name, namespace)),
        ("Publishers", node.get_publisher_names_and_types_by_node(name, namespace)),
        ("Service Servers", node.get_service_names_and_types_by_node(name, namespace)),
        ("Service Clients", node.get_client_names_and_types_by_node(name, namespace)),
    ]
    print(full)
    for title, entries in sections:
        print(f"  {title}:")
        for topic, types in sorted(entries):
            print(f"    {topic}: {', '.join(types)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ros2_node.py", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--wait",
        type=float,
        default=ri.DISCOVERY_MAX_S,
        help="longest discovery wait, s (default %(default)s)",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("list", help="nodes in the graph")
    p.add_argument("-a", "--all", action="store_true", help="include hidden nodes")
    p = sub.add_parser("info", help="a node's publishers, subscribers and services")
    p.add_argument("node", help="node name, e.g. /demo_publisher")
    args = parser.parse_args(argv)
    return ri.run_command("ros2_node", args, {"list": cmd_list, "info": cmd_info})


if __name__ == "__main__":
    sys.exit(main())
