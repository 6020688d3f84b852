"""Send one planning request to a running planner node and print its result (a service call).

Usage (from the repo root, with a planner node up, e.g. ``python -m purpose_planner.node``)::

    python scripts/plan_request.py --task strong
    python scripts/plan_request.py --task strong --target 0.02 0.84 --warm-start   # re-plan
    python scripts/plan_request.py --task strong --start current   # from where the arm is now
    python scripts/plan_request.py --request my_request.json --out result.json

Publishes a ``planning_request`` on ``/planner/request`` (``request_id`` added), waits for the
result with that id on ``/planner/result`` and prints it as one JSON line. Exit code 0 if the
plan is ok, 1 if the planner refused or failed it (or no planner answered in time), 2 for a bad
request (nothing sent). DDS stays on loopback (``ROS_DOMAIN_ID`` from the environment, default 42).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from purpose_ros import localhost  # noqa: E402

localhost.configure()

import rclpy  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from std_msgs.msg import String  # noqa: E402

import msgs_json  # noqa: E402
from purpose_planner.node import LATCHED_QOS  # noqa: E402
from purpose_tools import stack as run_stack  # noqa: E402  (its request building: the same options, the same checks)

DISCOVERY_TIMEOUT_S = 10.0  # the planner's request subscription must appear within this


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", choices=("strong", "fast", "blend"), default="strong")
    p.add_argument("--payload", type=float, metavar="KG")
    p.add_argument("--target", type=float, nargs=2, metavar=("X", "Y"), help="EE target, m (strong, blend)")
    p.add_argument("--grid", type=int, help="collocation intervals (default: the planner's, 20)")
    p.add_argument("--start", nargs="+", metavar="Q",
                   help='"current" (plan from the arm\'s measured pose, at rest: the planner reads '
                   "/joint_states; result no_current_state / arm_moving otherwise) or three joint angles, rad")
    p.add_argument("--warm-start", action="store_true",
                   help="re-plan from the node's last ok plan of the same task and grid")
    p.add_argument("--request", type=Path, metavar="FILE",
                   help="the request as JSON (planning_request schema, request_id optional); "
                   "overrides the options above but --warm-start")
    p.add_argument("--id", dest="request_id", help="request_id (default: unique per call)")
    p.add_argument("--timeout", type=float, default=300.0, metavar="S", help="wait for the result (default 300 s)")
    p.add_argument("--out", type=Path, metavar="FILE", help="also write the result JSON here")
    return p.parse_args(argv)


def build_request(args: argparse.Namespace) -> dict[str, Any]:
    """The request dict, schema-checked (raises msgs_json.MessageError naming the field)."""
    req = run_stack.build_request(args, args.request_id or f"plan_request-{os.getpid()}-{time.time_ns()}")
    if args.warm_start:
        req["warm_start"] = True
    return req


def call(req: dict[str, Any], timeout_s: float) -> dict[str, Any] | None:
    """Publish ``req`` once the planner listens; its result, or None after ``timeout_s``."""
    rclpy.init()
    node = Node("plan_request")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    answer: list[dict[str, Any]] = []

    def on_result(msg: String) -> None:
        try:
            result = msgs_json.decode("planning_result", msg.data)
        except msgs_json.MessageError as exc:
            node.get_logger().warning(f"ignoring a malformed result: {exc}")
            return
        if result["request_id"] == req["request_id"]:  # the latched topic also replays older ones
            answer.append(result)

    try:
        node.create_subscription(String, "/planner/result", on_result, LATCHED_QOS)
        pub = node.create_publisher(String, "/planner/request", LATCHED_QOS)
        deadline = time.monotonic() + DISCOVERY_TIMEOUT_S
        while pub.get_subscription_count() == 0:
            if time.monotonic() > deadline:
                print(f"no planner subscribed to /planner/request within {DISCOVERY_TIMEOUT_S:.0f} s "
                      f"(ROS_DOMAIN_ID {os.environ.get('ROS_DOMAIN_ID')})", file=sys.stderr)
                return None
            executor.spin_once(timeout_sec=0.05)
        pub.publish(String(data=msgs_json.encode("planning_request", req)))
        deadline = time.monotonic() + timeout_s
        while not answer and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        if not answer:
            print(f"no result for {req['request_id']!r} within {timeout_s:.0f} s", file=sys.stderr)
        return answer[0] if answer else None
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        req = build_request(args)
    except (msgs_json.MessageError, OSError) as exc:
        print(f"plan_request: bad request: {exc}", file=sys.stderr)
        return 2
    result = call(req, args.timeout)
    if result is None:
        return 1
    print(json.dumps(result))
    if args.out is not None:
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
