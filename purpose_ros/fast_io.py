"""The 1 kHz message path without an executor: polled subscriptions and a JointState CDR codec.

Measured on the 2-core VM (2026-12-12, docs/graph.md "Where the time goes"): an rclpy
``SingleThreadedExecutor`` spends about 0.3 ms of CPU per message rebuilding its wait set and
dispatching the callback, converting a ``sensor_msgs/JointState`` to Python costs 50 us per
take and about 20 us per publish, while a raw take costs 14 us and an empty take 2 us. The
1 kHz loops (driver, tracker) therefore:

- create their 1 kHz subscription in a :class:`LoopOwned` callback group, which no executor
  ever waits on or dispatches (``can_execute`` is always false), and take from it in their own
  thread (:class:`PolledSubscription`: non-blocking ``take`` or a bounded ``wait``);
- take raw CDR bytes and decode them with :func:`decode_joint_state`, and publish bytes encoded
  with :class:`JointStateEncoder` (fixed names and lengths: a template with the stamp and the
  doubles packed in place).

The CDR layout is ROS 2's (Fast DDS, XCDR1 little endian): a 4-byte encapsulation header, then
the fields with 4-byte alignment for 32-bit values and 8-byte alignment for doubles, counted
from the end of that header. ``tests/test_sea_node_fast_io.py`` checks both directions against
``rclpy.serialization``. The codec part is ROS-free; the polling part imports rclpy lazily.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

ENCAPSULATION_CDR_LE = b"\x00\x01\x00\x00"
_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")
# Longest sequence and joint name decode_joint_state unpacks: the graph's JointStates carry 3 joints;
# a peer's million-element sequence is refused before it is unpacked (CPU and memory on a 1 kHz path).
MAX_SEQUENCE_ITEMS = 64
MAX_NAME_BYTES = 256


class CdrError(ValueError):
    """Bytes that are not a little-endian CDR ``sensor_msgs/JointState``."""


@dataclass(frozen=True)
class JointStateData:
    """The fields of a ``sensor_msgs/JointState`` the graph uses (``frame_id`` is skipped).

    Attributes:
        stamp_ns: ``header.stamp`` in ns.
        name: joint names.
        position, velocity, effort: as sent (rad, rad/s, Nm); any length, possibly empty.
    """

    stamp_ns: int
    name: tuple[str, ...]
    position: tuple[float, ...]
    velocity: tuple[float, ...]
    effort: tuple[float, ...]


def _doubles(data: bytes | memoryview, off: int) -> tuple[tuple[float, ...], int]:
    off = (off + 3) & ~3
    (n,) = _U32.unpack_from(data, off)
    off += 4
    if n == 0:
        return (), off
    if n > MAX_SEQUENCE_ITEMS:
        raise CdrError(f"sequence of {n} doubles is longer than the {MAX_SEQUENCE_ITEMS} accepted")
    off = (off + 7) & ~7
    end = off + 8 * n
    if end > len(data):
        raise CdrError(f"sequence of {n} doubles runs past the end ({len(data) - 4} bytes)")
    return struct.unpack_from(f"<{n}d", data, off), end


def decode_joint_state(data: bytes) -> JointStateData:
    """Decode the raw bytes of a ``sensor_msgs/JointState`` (as a raw subscription takes them).

    Raises:
        CdrError: not little-endian CDR, truncated, or a sequence longer than ``MAX_SEQUENCE_ITEMS`` or
            a name longer than ``MAX_NAME_BYTES`` (refused before anything is unpacked).
    """
    if data[:2] != ENCAPSULATION_CDR_LE[:2]:
        raise CdrError(f"not little-endian CDR (encapsulation {bytes(data[:4])!r})")
    body = memoryview(data)[4:]
    try:
        sec, nanosec = _STAMP.unpack_from(body, 0)
        (n_frame,) = _U32.unpack_from(body, 8)
        off = 12 + n_frame
        off = (off + 3) & ~3
        (n_names,) = _U32.unpack_from(body, off)
        off += 4
        if n_names > MAX_SEQUENCE_ITEMS:
            raise CdrError(f"{n_names} names are more than the {MAX_SEQUENCE_ITEMS} accepted")
        names = []
        for _ in range(n_names):
            off = (off + 3) & ~3
            (n_chars,) = _U32.unpack_from(body, off)
            off += 4
            if n_chars == 0 or off + n_chars > len(body):
                raise CdrError("bad string in name")
            if n_chars > MAX_NAME_BYTES + 1:
                raise CdrError(f"joint name of {n_chars - 1} bytes is longer than the {MAX_NAME_BYTES} accepted")
            names.append(bytes(body[off:off + n_chars - 1]).decode("utf-8"))
            off += n_chars
        position, off = _doubles(body, off)
        velocity, off = _doubles(body, off)
        effort, off = _doubles(body, off)
    except struct.error as exc:
        raise CdrError(f"truncated JointState: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise CdrError(f"joint name is not UTF-8: {exc}") from exc
    return JointStateData(int(sec) * 1_000_000_000 + int(nanosec), tuple(names), position, velocity, effort)


class JointStateEncoder:
    """Encodes JointStates with fixed ``names`` and field lengths into CDR bytes (empty frame_id).

    Args:
        names: joint names, in the order of the values.
        with_position, with_velocity, with_effort: whether position / velocity / effort carry one
            value per name (else they are empty: a torque command has no position and velocity; the
            tracker's "no command" answer has no effort either).
    """

    def __init__(self, names: Sequence[str], with_position: bool = True, with_velocity: bool = True,
                 with_effort: bool = True):
        n = len(names)
        self.n = n
        body = bytearray()

        def align(k: int) -> None:
            while len(body) % k:
                body.append(0)

        body += _STAMP.pack(0, 0)
        body += _U32.pack(1) + b"\x00"  # frame_id "" (length counts the terminating null)
        align(4)
        body += _U32.pack(n)
        for name in names:
            align(4)
            raw = name.encode("utf-8") + b"\x00"
            body += _U32.pack(len(raw)) + raw
        self._offsets: list[int | None] = []
        for present in (with_position, with_velocity, with_effort):
            align(4)
            body += _U32.pack(n if present else 0)
            if present and n:
                align(8)
                self._offsets.append(len(body) + 4)
                body += bytes(8 * n)
            else:
                self._offsets.append(None)
        self._buf = bytearray(ENCAPSULATION_CDR_LE) + body
        self._values = struct.Struct(f"<{n}d")

    def encode(self, stamp_ns: int, position: Sequence[float] | None, velocity: Sequence[float] | None,
               effort: Sequence[float] | None) -> bytes:
        """The message bytes; ``position`` / ``velocity`` are ignored where the layout has none."""
        buf = self._buf
        _STAMP.pack_into(buf, 4, stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)
        p_off, v_off, e_off = self._offsets
        pack = self._values.pack_into
        if p_off is not None and position is not None:
            pack(buf, p_off, *position)
        if v_off is not None and velocity is not None:
            pack(buf, v_off, *velocity)
        if e_off is not None and effort is not None:
            pack(buf, e_off, *effort)
        return bytes(buf)


class WrenchStampedEncoder:
    """Encodes ``geometry_msgs/WrenchStamped`` with a fixed ``frame_id`` into CDR bytes (a template
    with the stamp and the six doubles packed in place: no message object on a 1 kHz thread)."""

    def __init__(self, frame_id: str = ""):
        body = bytearray(_STAMP.pack(0, 0))
        raw = frame_id.encode("utf-8") + b"\x00"
        body += _U32.pack(len(raw)) + raw
        while len(body) % 8:
            body.append(0)
        self._offset = 4 + len(body)
        body += bytes(48)
        self._buf = bytearray(ENCAPSULATION_CDR_LE) + body
        self._values = struct.Struct("<6d")

    def encode(self, stamp_ns: int, force: Sequence[float], torque: Sequence[float] = (0.0, 0.0, 0.0)) -> bytes:
        """The message bytes: force (3,) N and torque (3,) Nm."""
        buf = self._buf
        _STAMP.pack_into(buf, 4, stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)
        self._values.pack_into(buf, self._offset, force[0], force[1], force[2], torque[0], torque[1], torque[2])
        return bytes(buf)


# ------------------------------------------------------------------------------------------------
# Polling (rclpy)
# ------------------------------------------------------------------------------------------------


def _never(*_: Any) -> None:  # the callback of a loop-owned entity: executors never call it
    raise AssertionError("a loop-owned subscription was dispatched by an executor")


def loop_owned_group() -> Any:
    """A callback group whose entities no executor waits on or runs (taken by their own loop)."""
    from rclpy.callback_groups import CallbackGroup

    class LoopOwned(CallbackGroup):
        def can_execute(self, entity: Any) -> bool:
            return False

        def beginning_execution(self, entity: Any) -> bool:
            return False

        def ending_execution(self, entity: Any) -> None:
            pass

    return LoopOwned()


class PolledSubscription:
    """A raw subscription that the owner's thread takes from (never an executor).

    Args:
        node: the rclpy node (it may be spun by an executor for its other entities).
        msg_type: message class.
        topic, qos: as for ``create_subscription``.
    """

    def __init__(self, node: Any, msg_type: Any, topic: str, qos: Any):
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

        self.sub = node.create_subscription(msg_type, topic, _never, qos, callback_group=loop_owned_group(),
                                            raw=True)
        self._handle = self.sub.handle
        self._type = msg_type
        self._ws = _rclpy.WaitSet(1, 0, 0, 0, 0, 0, node.context.handle)

    def take(self) -> bytes | None:
        """The oldest message not yet taken (raw CDR), or None; never blocks."""
        r = self._handle.take_message(self._type, True)
        return None if r is None else r[0]

    def take_latest(self) -> tuple[bytes | None, int]:
        """Take every waiting message: (the newest one or None, how many were taken)."""
        latest = None
        n = 0
        take = self._handle.take_message
        while True:
            r = take(self._type, True)
            if r is None:
                return latest, n
            latest = r[0]
            n += 1

    def wait(self, timeout_s: float) -> bool:
        """Block until a message is waiting or ``timeout_s`` passed; True if one is waiting."""
        ws = self._ws
        ws.clear_entities()
        ws.add_subscription(self._handle)
        ws.wait(max(int(timeout_s * 1e9), 0))
        return bool(ws.get_ready_entities("subscription"))


# ------------------------------------------------------------------------------------------------
# Scheduling of the middleware's threads
# ------------------------------------------------------------------------------------------------

DDS_THREAD_PREFIX = "dds."  # Fast DDS 2.14 names its threads dds.shm.<port>, dds.udp.<port>, dds.ev.N, ...


def raise_dds_threads(priority: int) -> str:
    """Put this process's Fast DDS threads under SCHED_FIFO ``priority`` (1..99; 0 leaves them alone).

    A message reaches a polled subscription through Fast DDS's own receive thread (``dds.shm.*``
    for shared memory), which the participant started at normal scheduling: under load a
    real-time loop then waits for a time slice of that thread on every message. Raising them is
    cheap (they run only to hand a sample over). ``SCHED_RESET_ON_FORK`` as for the loops.

    Returns:
        a readable outcome (the caller logs a refusal as a warning and carries on).
    """
    import os

    if priority <= 0:
        return "normal scheduling"
    raised, refused = [], []
    policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
    for task in sorted(os.listdir("/proc/self/task")):
        try:
            with open(f"/proc/self/task/{task}/comm") as f:
                name = f.read().strip()
            if not name.startswith(DDS_THREAD_PREFIX):
                continue
            os.sched_setscheduler(int(task), policy, os.sched_param(int(priority)))
            raised.append(name)
        except OSError as exc:  # thread gone, or no CAP_SYS_NICE
            refused.append(f"{task}: {exc}")
    if refused:
        return f"SCHED_FIFO {priority} refused for Fast DDS threads ({'; '.join(refused)}); raised {raised}"
    return f"SCHED_FIFO {priority} for {len(raised)} Fast DDS threads"
