"""Record every topic of the graph into a rosbag2 bag (MCAP storage, message definitions embedded).

Usage (from the repo root)::

    python scripts/record.py --out DIR [--topics /joint_states /planner/trajectory ...]

* Topics are discovered every ``DISCOVERY_PERIOD_S`` (late publishers are caught); a topic is
  subscribed once it has a publisher, with the publishers' reliability and durability (transient
  local for latched topics, so their last message is recorded) and a deep history
  (keep-last ``--depth``, default 1000, or ``--keep-all``) so a 1 kHz stream loses nothing.
* Subscriptions are raw: the CDR bytes as received are what rosbag2 stores (no re-serialising).
  The receive time ``time.time_ns()`` is the bag timestamp. A writer thread drains a queue, so
  the executor never waits on the disk.
* The bag is a rosbag2 version 9 directory written by ``rosbags`` with ``StoragePlugin.MCAP``;
  each topic carries its type's message definition and the publishers' offered QoS, so
  Foxglove, PlotJuggler and ``ros2 bag play`` open it.
* SIGINT/SIGTERM (or ``--duration``): stop, drain the queue, close the bag (MCAP index and
  metadata.yaml written), then print the per-topic counts and the loss check (gaps in
  ``header.stamp`` of stamped streams, gaps in the ``"seq"`` of JSON strings, and the driver's
  ``counters.steps`` in ``/sea/diagnostics`` against the recorded ``/joint_states``).
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import sys
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from purpose_ros import localhost  # noqa: E402

localhost.configure()

import _bag_loss as loss  # noqa: E402
import _ros_introspect as ri  # noqa: E402
import rclpy  # noqa: E402
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rosbags.interfaces import (  # noqa: E402
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

DISCOVERY_PERIOD_S = 0.25  # look for new topics this often
# The driver's diagnostics carry counters.steps = joint states published so far (see _bag_loss).
DIAGNOSTICS_TOPIC, COUNTED_TOPIC, COUNTER = "/sea/diagnostics", "/joint_states", "steps"
DEFAULT_DEPTH = 1000  # keep-last depth of every subscription (a 1 s stall at 1 kHz)
TYPESTORE = Stores.ROS2_JAZZY
_INFINITE_NS = 2**63 - 1
_RMW_INFINITE = QosTime(sec=2147483647, nsec=4294967295)  # how rosbag2 writes "infinite"


class RecorderError(RuntimeError):
    """The bag cannot be created (path exists and is not empty, ...)."""


def _qos_time(duration: Any) -> QosTime:
    ns = int(duration.nanoseconds)
    if ns >= _INFINITE_NS or ns < 0:
        return _RMW_INFINITE
    return QosTime(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def offered_qos(endpoint_infos: list[Any]) -> list[Qos]:
    """The publishers' QoS as rosbags ``Qos`` records (what rosbag2 stores as offered QoS)."""
    out = []
    for info in endpoint_infos:
        q = info.qos_profile
        out.append(
            Qos(
                history=QosHistory[q.history.name],
                depth=int(q.depth),
                reliability=QosReliability[q.reliability.name],
                durability=QosDurability[q.durability.name],
                deadline=_qos_time(q.deadline),
                lifespan=_qos_time(q.lifespan),
                liveliness=QosLiveliness[q.liveliness.name],
                liveliness_lease_duration=_qos_time(q.liveliness_lease_duration),
                avoid_ros_namespace_conventions=bool(q.avoid_ros_namespace_conventions),
            )
        )
    return out


@dataclass
class TopicStats:
    """What the writer thread saw of one topic."""

    type_name: str
    count: int = 0
    stamps_ns: list[int] = field(default_factory=list)
    seqs: list[int] = field(default_factory=list)


class BagWriter(threading.Thread):
    """Owns the rosbags ``Writer``; everything reaches it through a queue, in order.

    Args:
        path: bag directory to create.
    """

    def __init__(self, path: Path) -> None:
        super().__init__(name="bag-writer", daemon=True)
        self.path = path
        self.queue: queue.SimpleQueue[tuple[Any, ...] | None] = queue.SimpleQueue()
        self.stats: dict[str, TopicStats] = {}
        self.reports: list[tuple[float, dict[str, int]]] = []  # driver diagnostics (stamp_s, counters)
        self.error: BaseException | None = None
        self.typestore = get_typestore(TYPESTORE)

    def knows_type(self, type_name: str) -> bool:
        return type_name in self.typestore.fielddefs

    def add_topic(self, topic: str, type_name: str, qos: list[Qos], stamped: bool) -> None:
        self.queue.put(("topic", topic, type_name, qos, stamped))

    def put(self, topic: str, t_ns: int, data: bytes) -> None:
        self.queue.put(("msg", topic, t_ns, data))

    def finish(self) -> None:
        """Write what is queued, close the bag and end the thread."""
        self.queue.put(None)
        self.join()

    def run(self) -> None:
        writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        try:
            writer.open()
        except BaseException as exc:
            self.error = exc
            return
        conns: dict[str, Any] = {}
        stamped: dict[str, bool] = {}
        json_topics: set[str] = set()
        try:
            while (item := self.queue.get()) is not None:
                if item[0] == "topic":
                    _, topic, type_name, qos, is_stamped = item
                    conns[topic] = writer.add_connection(
                        topic, type_name, typestore=self.typestore, offered_qos_profiles=qos
                    )
                    self.stats[topic] = TopicStats(type_name)
                    stamped[topic] = is_stamped
                    if type_name == "std_msgs/msg/String":
                        json_topics.add(topic)
                    continue
                _, topic, t_ns, data = item
                writer.write(conns[topic], t_ns, data)
                st = self.stats[topic]
                st.count += 1
                if stamped[topic]:
                    st.stamps_ns.append(loss.cdr_header_stamp_ns(data))
                elif topic in json_topics and (seq := loss.json_seq(data)) is not None:
                    st.seqs.append(seq)
                if topic == DIAGNOSTICS_TOPIC and (report := loss.json_counters(data)) is not None:
                    self.reports.append(report)
        except BaseException as exc:  # keep the bag readable whatever happened
            self.error = exc
        finally:
            writer.close()


class Recorder(Node):
    """Subscribes to every (or every listed) topic with a publisher, raw, and queues the bytes."""

    def __init__(self, bag: BagWriter, topics: list[str] | None, depth: int, keep_all: bool) -> None:
        super().__init__("purpose_recorder")
        self.bag = bag
        self.wanted = {ri.resolve_topic(t) for t in topics} if topics else None
        self.depth = depth
        self.keep_all = keep_all
        self.subscribed: dict[str, Any] = {}
        self.skipped: set[str] = set()
        self.create_timer(DISCOVERY_PERIOD_S, self.discover)
        self.discover()

    def discover(self) -> None:
        for topic, types in self.get_topic_names_and_types():
            if topic in self.subscribed or topic in self.skipped:
                continue
            if self.wanted is not None and topic not in self.wanted:
                continue
            if not self.get_publishers_info_by_topic(topic):
                continue  # wait for a publisher: its QoS decides ours
            self._subscribe(topic, str(types[0]))

    def _subscribe(self, topic: str, type_name: str) -> None:
        if not self.bag.knows_type(type_name):
            print(f"skipping {topic}: type {type_name} not in the {TYPESTORE.name} typestore", flush=True)
            self.skipped.add(topic)
            return
        try:
            msg_class = ri.load_msg_class(type_name)
        except ri.UnknownTypeError as exc:
            print(f"skipping {topic}: {exc}", flush=True)
            self.skipped.add(topic)
            return
        qos, infos = ri.matching_qos(self, topic, depth=self.depth, keep_all=self.keep_all)
        fields = msg_class.get_fields_and_field_types()
        stamped = next(iter(fields.items()), ("", ""))[1] == "std_msgs/Header"
        self.bag.add_topic(topic, type_name, offered_qos(infos), stamped)

        def callback(data: bytes, topic: str = topic) -> None:
            self.bag.put(topic, time.time_ns(), data)

        self.subscribed[topic] = self.create_subscription(msg_class, topic, callback, qos, raw=True)
        print(
            f"recording {topic} [{type_name}] ({qos.reliability.name.lower()}, "
            f"{qos.durability.name.lower()})",
            flush=True,
        )


def counter_line(bag: BagWriter) -> str | None:
    """The driver's count of published joint states against the recorded ones, if both exist."""
    st = bag.stats.get(COUNTED_TOPIC)
    check = loss.counter_check(bag.reports, st.stamps_ns if st else [], COUNTER)
    if check is None:
        return None
    others = ", ".join(f"{k} +{v}" for k, v in sorted(check.other_increases.items()) if v)
    return (
        f"{COUNTED_TOPIC} vs {DIAGNOSTICS_TOPIC} counters.{COUNTER}: {check.published} published between "
        f"its first and last report, {check.recorded} recorded ({check.lost} lost)"
        + (f"; {others}" if others else "")
    )


def loss_lines(stats: dict[str, TopicStats]) -> list[str]:
    """One line per topic with evidence (stamps or seq numbers) about lost messages."""
    lines = []
    for topic, st in sorted(stats.items()):
        if st.stamps_ns:
            rep = loss.sequence_gaps(st.stamps_ns)
            if rep is not None and rep.step > 0:
                lines.append(
                    f"{topic}: {rep.n} stamps, step {rep.step / 1e6:.3f} ms: {rep.gaps} gaps, "
                    f"{rep.missing} missing, {rep.non_increasing} non-increasing"
                )
        if st.seqs:
            rep = loss.sequence_gaps(st.seqs, step=1)
            if rep is not None:
                lines.append(
                    f"{topic}: seq {st.seqs[0]}..{st.seqs[-1]}: {rep.gaps} gaps, "
                    f"{rep.missing} missing, {rep.non_increasing} non-increasing"
                )
    return lines


def summary(bag: BagWriter) -> dict[str, Any]:
    """Counts and loss evidence, JSON-ready."""
    out: dict[str, Any] = {"bag": str(bag.path), "topics": {}}
    for topic, st in sorted(bag.stats.items()):
        entry: dict[str, Any] = {"type": st.type_name, "count": st.count}
        if st.stamps_ns and (rep := loss.sequence_gaps(st.stamps_ns)) is not None:
            entry["stamp_gaps"] = {"step_ms": rep.step / 1e6, "gaps": rep.gaps, "missing": rep.missing}
        if st.seqs and (rep := loss.sequence_gaps(st.seqs, step=1)) is not None:
            entry["seq_gaps"] = {
                "first": st.seqs[0],
                "last": st.seqs[-1],
                "gaps": rep.gaps,
                "missing": rep.missing,
            }
        out["topics"][topic] = entry
    counted = bag.stats.get(COUNTED_TOPIC)
    if (check := loss.counter_check(bag.reports, counted.stamps_ns if counted else [], COUNTER)) is not None:
        out["counter_check"] = {
            "topic": COUNTED_TOPIC,
            "counter": f"{DIAGNOSTICS_TOPIC} counters.{COUNTER}",
            "published": check.published,
            "recorded": check.recorded,
            "lost": check.lost,
            "other_increases": check.other_increases,
        }
    return out


def _prepare(path: Path) -> None:
    if path.exists():
        if path.is_dir() and not any(path.iterdir()):
            path.rmdir()  # rosbags creates the directory itself
        else:
            raise RecorderError(f"{path} exists and is not an empty directory; not overwriting")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="record.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", "-o", type=Path, required=True, help="bag directory to create")
    parser.add_argument("--topics", nargs="+", default=None, help="record only these (default: all)")
    parser.add_argument(
        "--depth",
        type=int,
        default=DEFAULT_DEPTH,
        help="keep-last depth of each subscription (default %(default)s)",
    )
    parser.add_argument("--keep-all", action="store_true", help="keep-all history instead of keep-last")
    parser.add_argument(
        "--duration", type=float, default=None, help="stop after S seconds (default: on signal)"
    )
    parser.add_argument("--summary-json", type=Path, default=None, help="also write counts and loss here")
    args = parser.parse_args(argv)
    try:
        _prepare(args.out)
    except RecorderError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    print(f"recording to {args.out} (pid {os.getpid()})", flush=True)
    bag = BagWriter(args.out)
    bag.start()
    rclpy.init()
    node = Recorder(bag, args.topics, args.depth, args.keep_all)
    executor = SingleThreadedExecutor()
    executor.add_node(node)

    end = time.monotonic() + args.duration if args.duration else None
    try:
        while rclpy.ok() and (end is None or time.monotonic() < end):
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.remove_node(node)
        node.destroy_node()
        rclpy.try_shutdown()
        bag.finish()

    counts = defaultdict(int, {t: s.count for t, s in bag.stats.items()})
    width = max([len(t) for t in counts] + [5])
    print(f"bag {args.out} closed: {sum(counts.values())} messages")
    for topic in sorted(counts):
        print(f"  {topic:<{width}}  {bag.stats[topic].type_name:<40} {counts[topic]:>8}")
    lines = loss_lines(bag.stats)
    if (line := counter_line(bag)) is not None:
        lines.append(line)
    if lines:
        print("loss check:")
        for line in lines:
            print(f"  {line}")
    if args.summary_json:
        args.summary_json.write_text(json.dumps(summary(bag), indent=2) + "\n")
    sys.stdout.flush()
    if bag.error is not None:
        print(f"error: bag writer failed: {bag.error!r}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
