"""Record every topic of the graph into a rosbag2 bag (MCAP storage, message definitions embedded).

Usage (from the repo root)::

    python scripts/record.py --out DIR [--topics /joint_states /planner/trajectory ...] [--rt-priority 5]

* Topics are discovered every ``DISCOVERY_PERIOD_S`` (late publishers are caught); a topic is
  subscribed once it has a publisher, with the publishers' reliability and durability (transient
  local for latched topics, so their last message is recorded) and a deep history
  (keep-last ``--depth``, default 2000, or ``--keep-all``) so a 1 kHz stream loses nothing.
* No executor dispatches a message (an rclpy executor costs ~0.3 ms of CPU per message and lost
  half of /joint_states under real-time load): every subscription is raw and loop-owned
  (``purpose_ros.fast_io``), and one polling thread waits on a wait set of all of them, then
  takes everything waiting, every ``--poll-period`` (10 ms): batches of ~10 messages per 1 kHz
  topic, ~30 us of CPU per message in all. ``--rt-priority N`` puts that thread and the
  recorder's Fast DDS threads under SCHED_FIFO N (keep it below the 1 kHz loops: run_stack uses
  10, 9, 8). The CDR bytes as received are what rosbag2 stores (no re-serialising); the bag
  timestamp is the DDS reception time (``received_timestamp``, system clock).
* A writer thread gets the batches through a queue, so taking never waits on the disk. The bag
  is a rosbag2 version 9 directory written by ``rosbags`` with ``StoragePlugin.MCAP``; each topic
  carries its type's message definition and the publishers' offered QoS, so Foxglove,
  PlotJuggler and ``ros2 bag play`` open it.
* Crash safety: the writer closes the MCAP chunk and hands the file to the OS at least every
  ``CHUNK_PERIOD_S`` (0.5 s; fsync every ``FSYNC_PERIOD_S``), and keeps ``recording.json`` (the
  topics with type, QoS and type hash) up to date. A recorder killed with SIGKILL leaves a bag
  without index or metadata.yaml; ``scripts/bag_recover.py DIR`` turns it into a valid bag with
  everything up to the last flushed chunk (at most ~0.5 s before the kill is lost).
* SIGINT/SIGTERM (or ``--duration``): stop, take what is still waiting, close the bag (MCAP index
  and metadata.yaml written, recording.json removed), then print the per-topic counts and the
  loss check (gaps in ``header.stamp`` of stamped streams, gaps in the ``"seq"`` of JSON strings,
  the driver's ``counters.steps`` in ``/sea/diagnostics`` against the recorded ``/joint_states``,
  the tracker's ``counters.commands`` in ``/tracker/status`` against ``/sea/torque_command``).
  Exit code 0 (also with losses: the summary's ``"lost"`` names them; run_stack fails on them).
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import struct
import sys
import threading
import time
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from purpose_ros import localhost, parent_watch  # noqa: E402

localhost.configure()

import rclpy  # noqa: E402
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.signals import SignalHandlerOptions  # noqa: E402
from rosbags.interfaces import (  # noqa: E402
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.rosbag2.metadata import dump_qos_v9  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from purpose_ros.fast_io import _never, loop_owned_group, raise_dds_threads  # noqa: E402
from purpose_tools import bag_loss as loss  # noqa: E402
from purpose_tools import introspect as ri  # noqa: E402
from sea_driver_sim.realtime import set_realtime_priority  # noqa: E402

DISCOVERY_PERIOD_S = 0.25  # look for new topics this often
POLL_PERIOD_S = 0.01  # take everything waiting this often (default of --poll-period)
CHUNK_PERIOD_S = 0.5  # close the MCAP chunk and write it to the OS at least this often
FSYNC_PERIOD_S = 2.0  # fsync the MCAP this often (what a power cut can lose on top of a chunk)
# Streams checked against their publisher's own count: (stream, report topic, counter). Each
# report is a JSON std_msgs/String with "stamp_s" (the stamp of the stream message of the same
# tick, published before it) and "counters" (see _bag_loss.counter_check).
COUNTER_CHECKS = (
    ("/joint_states", "/sea/diagnostics", "steps"),  # the driver
    ("/sea/torque_command", "/tracker/status", "commands"),  # the tracker
)
DEFAULT_DEPTH = 2000  # keep-last depth of every subscription (a 2 s stall of the taking thread at 1 kHz)
SIDECAR = "recording.json"  # topics of a bag being written; removed once metadata.yaml is written
SIDECAR_FORMAT = "purpose-recorder-sidecar/1"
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
    """What the writer thread saw of one topic (stamps and seqs in compact int64 arrays)."""

    type_name: str
    count: int = 0
    stamps_ns: array[int] = field(default_factory=lambda: array("q"))
    seqs: array[int] = field(default_factory=lambda: array("q"))
    stamped: bool = False
    json: bool = False


class BagWriter(threading.Thread):
    """Owns the rosbags ``Writer``; everything reaches it through a queue, in order.

    Args:
        path: bag directory to create.
        chunk_period_s: close the pending MCAP chunk and flush the file at least this often.
    """

    def __init__(self, path: Path, chunk_period_s: float = CHUNK_PERIOD_S) -> None:
        super().__init__(name="bag-writer", daemon=True)
        self.path = path
        self.chunk_period_s = chunk_period_s
        self.queue: queue.SimpleQueue[tuple[Any, ...] | None] = queue.SimpleQueue()
        self.stats: dict[str, TopicStats] = {}
        self.report_topics = {report for _, report, _ in COUNTER_CHECKS}
        # (stamp_s, counters) of every report topic, in receive order
        self.reports: dict[str, list[tuple[float, dict[str, int]]]] = {t: [] for t in self.report_topics}
        self.error: BaseException | None = None
        self.warnings: list[str] = []
        self.flushes = 0
        self.cpu_s = 0.0  # this thread's CPU time
        self.typestore = get_typestore(TYPESTORE)
        self._sidecar_topics: list[dict[str, Any]] = []
        self._started_ns = time.time_ns()

    def knows_type(self, type_name: str) -> bool:
        return type_name in self.typestore.fielddefs

    def add_topic(self, topic: str, type_name: str, qos: list[Qos], stamped: bool) -> None:
        self.queue.put(("topic", topic, type_name, qos, stamped))

    def put_batch(self, batch: list[tuple[str, int, bytes]]) -> None:
        """Messages ``(topic, bag time ns, raw CDR)`` in take order (topics added before)."""
        self.queue.put(("batch", batch))

    def finish(self) -> None:
        """Write what is queued, close the bag and end the thread."""
        self.queue.put(None)
        self.join()

    # --------------------------------------------------------------------------- writer thread
    def _write_sidecar(self, mcap_name: str) -> None:
        side = {
            "format": SIDECAR_FORMAT,
            "pid": os.getpid(),
            "mcap": mcap_name,
            "started_ns": self._started_ns,
            "chunk_period_s": self.chunk_period_s,
            "topics": self._sidecar_topics,
        }
        tmp = self.path / (SIDECAR + ".tmp")
        tmp.write_text(json.dumps(side, indent=1) + "\n")
        tmp.replace(self.path / SIDECAR)

    def _flush(self, storage: Any, fsync: bool) -> None:
        """Close the pending chunk if it holds messages and hand the file to the OS."""
        if storage.chunk.msgs:
            storage.close_chunk()
        storage.bio.flush()
        if fsync:
            os.fsync(storage.bio.fileno())
        self.flushes += 1

    def _account(self, st: TopicStats, topic: str, data: bytes) -> None:
        try:
            if st.stamped:
                st.stamps_ns.append(loss.cdr_header_stamp_ns(data))
            elif st.json:
                if topic in self.report_topics:
                    if (report := loss.json_counters(data)) is not None:
                        self.reports[topic].append(report)
                elif (seq := loss.json_seq(data)) is not None:
                    st.seqs.append(seq)
        except (struct.error, IndexError, OverflowError) as exc:  # a malformed message is still recorded
            if len(self.warnings) < 10:
                self.warnings.append(f"{topic}: cannot read the stamp or seq: {exc}")

    def run(self) -> None:
        cpu0 = time.thread_time()
        writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        try:
            writer.open()
        except BaseException as exc:
            self.error = exc
            return
        storage: Any = writer.storage
        # rosbags 0.11 McapWriter: chunks close at 1 MiB only; close them by time as well.
        chunked = all(hasattr(storage, a) for a in ("chunk", "close_chunk", "bio", "path"))
        if not chunked:
            self.warnings.append("rosbags' MCAP writer has no close_chunk: chunks only every 1 MiB")
        conns: dict[str, Any] = {}
        stats = self.stats
        try:
            if chunked:
                self._write_sidecar(storage.path.name)
                storage.bio.flush()  # the MCAP header
            now = time.monotonic()
            next_flush, next_fsync = now + self.chunk_period_s, now + FSYNC_PERIOD_S
            while True:
                try:
                    item = self.queue.get(timeout=max(0.0, next_flush - time.monotonic()))
                except queue.Empty:
                    item = ("idle",)
                if item is None:
                    break
                if item[0] == "batch":
                    write = writer.write
                    for topic, t_ns, data in item[1]:
                        write(conns[topic], t_ns, data)
                        st = stats[topic]
                        st.count += 1
                        if st.stamped or st.json:
                            self._account(st, topic, data)
                elif item[0] == "topic":
                    _, topic, type_name, qos, is_stamped = item
                    conn = writer.add_connection(
                        topic, type_name, typestore=self.typestore, offered_qos_profiles=qos
                    )
                    conns[topic] = conn
                    stats[topic] = TopicStats(
                        type_name, stamped=is_stamped, json=type_name == "std_msgs/msg/String"
                    )
                    self._sidecar_topics.append(
                        {
                            "name": topic,
                            "type": type_name,
                            "serialization_format": "cdr",
                            "offered_qos_profiles": dump_qos_v9(list(qos)),
                            "type_description_hash": conn.digest,
                        }
                    )
                    if chunked:
                        self._write_sidecar(storage.path.name)
                now = time.monotonic()
                if chunked and now >= next_flush:
                    fsync = now >= next_fsync
                    self._flush(storage, fsync)
                    next_flush = now + self.chunk_period_s
                    if fsync:
                        next_fsync = now + FSYNC_PERIOD_S
        except BaseException as exc:  # keep the bag readable whatever happened
            self.error = exc
        finally:
            writer.close()
            (self.path / SIDECAR).unlink(missing_ok=True)  # metadata.yaml is there now
            self.cpu_s = time.thread_time() - cpu0


@dataclass
class _Polled:
    topic: str
    handle: Any
    msg_class: Any


class Poller(threading.Thread):
    """Takes every message of every subscription, in batches, from its own thread.

    Waits on one wait set of all subscriptions; once something is waiting, takes everything
    (raw bytes and reception time) and hands one batch to the writer, then sleeps out the rest
    of ``period_s`` so the next batch collects. No executor is involved.

    Args:
        context: the rclpy context of the node.
        bag: the writer.
        period_s: batch period.
        rt_priority: SCHED_FIFO priority of this thread (0: normal scheduling).
    """

    def __init__(self, context: Any, bag: BagWriter, period_s: float, rt_priority: int) -> None:
        super().__init__(name="bag-poller", daemon=True)
        self.context = context
        self.bag = bag
        self.period_s = period_s
        self.rt_priority = rt_priority
        self.scheduling = "not started"
        self.error: BaseException | None = None
        self.batches = 0
        self.taken = 0
        self.cpu_s = 0.0  # this thread's CPU time
        self._subs: list[_Polled] = []
        self._new: list[_Polled] = []
        self._lock = threading.Lock()
        self._stop_evt = threading.Event()
        self._started = threading.Event()

    def add(self, topic: str, handle: Any, msg_class: Any) -> None:
        with self._lock:
            self._new.append(_Polled(topic, handle, msg_class))

    def stop(self) -> None:
        """Take what is still waiting, then end the thread."""
        self._stop_evt.set()
        self.join()

    def wait_started(self, timeout_s: float = 5.0) -> None:
        self._started.wait(timeout_s)

    def _take_all(self) -> None:
        batch: list[tuple[str, int, bytes]] = []
        for p in self._subs:
            take, cls, topic = p.handle.take_message, p.msg_class, p.topic
            while (r := take(cls, True)) is not None:
                data, info = r
                t_ns = int(info.get("received_timestamp") or 0) or time.time_ns()
                batch.append((topic, t_ns, data))
        if batch:
            self.taken += len(batch)
            self.batches += 1
            self.bag.put_batch(batch)

    def run(self) -> None:
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

        self.scheduling = set_realtime_priority(self.rt_priority)
        self._started.set()
        cpu0 = time.thread_time()
        ws = None
        try:
            while not self._stop_evt.is_set():
                t0 = time.monotonic()
                with self._lock:
                    if self._new:
                        self._subs += self._new
                        self._new = []
                        ws = _rclpy.WaitSet(len(self._subs), 0, 0, 0, 0, 0, self.context.handle)
                if ws is None:
                    self._stop_evt.wait(self.period_s)
                    continue
                ws.clear_entities()
                for p in self._subs:
                    ws.add_subscription(p.handle)
                ws.wait(int(0.1 * 1e9))  # wakes at once if something is waiting
                self._take_all()
                rest = self.period_s - (time.monotonic() - t0)
                if rest > 0:
                    self._stop_evt.wait(rest)
            with self._lock:
                self._subs += self._new
                self._new = []
            self._take_all()  # what arrived since the last batch
        except BaseException as exc:  # the main thread reports it; the bag is still closed
            self.error = exc
        finally:
            self.cpu_s = time.thread_time() - cpu0


class Recorder(Node):
    """Discovers topics with a publisher and subscribes to them (loop-owned, raw) for the poller."""

    def __init__(
        self, bag: BagWriter, topics: list[str] | None, depth: int, keep_all: bool, poll_period_s: float,
        rt_priority: int,
    ) -> None:
        super().__init__("purpose_recorder")
        self.bag = bag
        self.wanted = {ri.resolve_topic(t) for t in topics} if topics else None
        self.depth = depth
        self.keep_all = keep_all
        self.subscribed: dict[str, Any] = {}
        self.skipped: set[str] = set()
        self.poller = Poller(self.context, bag, poll_period_s, rt_priority)
        self.poller.start()
        self.poller.wait_started()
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
        self.bag.add_topic(topic, type_name, offered_qos(infos), stamped)  # queued before any message
        sub = self.create_subscription(
            msg_class, topic, _never, qos, callback_group=loop_owned_group(), raw=True
        )
        self.subscribed[topic] = sub
        self.poller.add(topic, sub.handle, msg_class)
        print(
            f"recording {topic} [{type_name}] ({qos.reliability.name.lower()}, "
            f"{qos.durability.name.lower()})",
            flush=True,
        )


def counter_checks(bag: BagWriter) -> list[tuple[str, str, str, loss.CounterCheck]]:
    """``(stream, report topic, counter, check)`` of every COUNTER_CHECKS entry with data."""
    out = []
    for stream, report_topic, counter in COUNTER_CHECKS:
        st = bag.stats.get(stream)
        check = loss.counter_check(bag.reports.get(report_topic, []), st.stamps_ns if st else [], counter)
        if check is not None:
            out.append((stream, report_topic, counter, check))
    return out


def counter_lines(bag: BagWriter) -> list[str]:
    """The publishers' counts of published messages against the recorded ones."""
    lines = []
    for stream, report_topic, counter, check in counter_checks(bag):
        others = ", ".join(f"{k} +{v}" for k, v in sorted(check.other_increases.items()) if v)
        lines.append(
            f"{stream} vs {report_topic} counters.{counter}: {check.published} published between "
            f"its first and last report, {check.recorded} recorded ({check.lost} lost)"
            + (f"; {others}" if others else "")
        )
    return lines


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
    """Counts and loss evidence, JSON-ready.

    ``"lost"`` maps each counter-checked stream (the 1 kHz topics) with lost messages to their
    number (empty: nothing lost, or no publisher count to compare with); ``"counter_checks"`` has
    the figures (``"counter_check"``: the /joint_states one, as before).
    """
    out: dict[str, Any] = {"bag": str(bag.path), "topics": {}}
    for topic, st in sorted(bag.stats.items()):
        entry: dict[str, Any] = {"type": st.type_name, "count": st.count}
        if st.stamps_ns and (rep := loss.sequence_gaps(st.stamps_ns)) is not None:
            entry["stamp_gaps"] = {"step_ms": rep.step / 1e6, "gaps": rep.gaps, "missing": rep.missing}
        if st.stamps_ns:  # for a check against the publisher's last word (a lost tail shows no gap)
            entry["first_stamp_ns"], entry["last_stamp_ns"] = int(min(st.stamps_ns)), int(max(st.stamps_ns))
        if st.seqs and (rep := loss.sequence_gaps(st.seqs, step=1)) is not None:
            entry["seq_gaps"] = {
                "first": st.seqs[0],
                "last": st.seqs[-1],
                "gaps": rep.gaps,
                "missing": rep.missing,
            }
        out["topics"][topic] = entry
    checks: list[dict[str, Any]] = []
    for stream, report_topic, counter, check in counter_checks(bag):
        checks.append(
            {
                "topic": stream,
                "counter": f"{report_topic} counters.{counter}",
                "published": check.published,
                "recorded": check.recorded,
                "lost": check.lost,
                "other_increases": check.other_increases,
            }
        )
    out["counter_checks"] = checks
    if js := [c for c in checks if c["topic"] == "/joint_states"]:
        out["counter_check"] = js[0]
    out["lost"] = {c["topic"]: c["lost"] for c in checks if c["lost"] > 0}
    return out


def _prepare(path: Path) -> None:
    if path.exists():
        if path.is_dir() and not any(path.iterdir()):
            path.rmdir()  # rosbags creates the directory itself
        else:
            raise RecorderError(f"{path} exists and is not an empty directory; not overwriting")


class _Stop(Exception):
    pass


def main(argv: list[str] | None = None) -> int:
    parent_watch.start_from_env("record.py")  # started by run_stack: stop when it dies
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
    parser.add_argument(
        "--poll-period", type=float, default=POLL_PERIOD_S, metavar="S",
        help="take every waiting message this often (default %(default)s s)",
    )
    parser.add_argument(
        "--rt-priority", type=int, default=0, metavar="N",
        help="SCHED_FIFO priority of the polling thread and the Fast DDS threads (default 0: normal)",
    )
    parser.add_argument("--summary-json", type=Path, default=None, help="also write counts and loss here")
    args = parser.parse_args(argv)
    if not 0 <= args.rt_priority <= 99:
        parser.error("--rt-priority must be in [0, 99]")
    if not 0 < args.poll_period <= 1.0:
        parser.error("--poll-period must be in (0, 1] s")
    try:
        _prepare(args.out)
    except RecorderError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    def on_signal(signum: int, frame: Any) -> None:
        raise _Stop(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    print(f"recording to {args.out} (pid {os.getpid()})", flush=True)
    bag = BagWriter(args.out)
    bag.start()
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node: Recorder | None = None
    executor = SingleThreadedExecutor()
    cpu0, t0 = time.process_time(), time.monotonic()
    try:
        node = Recorder(bag, args.topics, args.depth, args.keep_all, args.poll_period, args.rt_priority)
        dds = raise_dds_threads(args.rt_priority)
        print(f"polling every {args.poll_period * 1e3:.0f} ms: thread {node.poller.scheduling}; "
              f"DDS threads {dds}", flush=True)
        executor.add_node(node)
        end = time.monotonic() + args.duration if args.duration else None
        while rclpy.ok() and (end is None or time.monotonic() < end):
            executor.spin_once(timeout_sec=0.1)
    except (_Stop, KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # finish the bag even on a second Ctrl-C
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        if node is not None:
            node.poller.stop()  # takes the last messages while the context is still valid
            executor.remove_node(node)
            node.destroy_node()
        rclpy.try_shutdown()
        bag.finish()
    cpu_s, wall_s = time.process_time() - cpu0, time.monotonic() - t0

    counts = {t: s.count for t, s in bag.stats.items()}
    total = sum(counts.values())
    width = max([len(t) for t in counts] + [5])
    print(f"bag {args.out} closed: {total} messages")
    for topic in sorted(counts):
        print(f"  {topic:<{width}}  {bag.stats[topic].type_name:<40} {counts[topic]:>8}")
    if node is not None:
        p = node.poller
        print(
            f"cpu: {cpu_s:.2f} s in {wall_s:.1f} s ({cpu_s / max(wall_s, 1e-9):.3f} core), "
            f"{1e6 * cpu_s / max(total, 1):.0f} us per message; polling thread {p.cpu_s:.2f} s "
            f"({p.batches} batches), writer thread {bag.cpu_s:.2f} s ({bag.flushes} chunk flushes)"
        )
    lines = loss_lines(bag.stats) + counter_lines(bag)
    if lines:
        print("loss check:")
        for line in lines:
            print(f"  {line}")
    for warning in bag.warnings:
        print(f"warning: {warning}")
    if args.summary_json:
        out = summary(bag)
        out["cpu_s"], out["wall_s"] = cpu_s, wall_s
        if node is not None:
            out["poll_cpu_s"], out["writer_cpu_s"] = node.poller.cpu_s, bag.cpu_s
        args.summary_json.write_text(json.dumps(out, indent=2) + "\n")
    sys.stdout.flush()
    if node is not None and node.poller.error is not None:
        print(f"error: polling thread failed: {node.poller.error!r}", file=sys.stderr)
        return 1
    if bag.error is not None:
        print(f"error: bag writer failed: {bag.error!r}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
