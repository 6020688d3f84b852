"""``trajectory_msgs/JointTrajectory`` to and from CDR bytes with numpy, for the re-planned segments
(issue 14, the latency budget).

Building a 3400-point message as rclpy objects took 0.05-0.17 s and turning one back into arrays
in the tracker's worker 0.16 s (a Python object per point and field). The project's trajectories
have a regular layout: every point carries exactly ``n`` positions, velocities, accelerations and
efforts. In CDR (XCDR1, alignment counted from the end of the 4-byte encapsulation header) such
points repeat with a fixed stride once the first one's alignment is known, so the points are one
numpy structured array with explicit offsets. :func:`encode` writes exactly what rclpy's
``serialize_message`` writes (``tests/test_trajectory_cdr.py``); :func:`decode` reads such
messages and raises :class:`IrregularTrajectory` for any other layout (the caller then falls back
to rclpy).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

ENCAPSULATION_LE = b"\x00\x01\x00\x00"
FIELDS = ("positions", "velocities", "accelerations", "effort")


class IrregularTrajectory(ValueError):
    """Not a little-endian CDR JointTrajectory with n values in every field of every point."""


@dataclass(frozen=True)
class TrajectoryArrays:
    stamp_ns: int
    frame_id: str
    joint_names: tuple[str, ...]
    time_from_start_ns: np.ndarray  # (m,) int64
    positions: np.ndarray  # (m, n) each
    velocities: np.ndarray
    accelerations: np.ndarray
    effort: np.ndarray


def _point_dtype(n: int, phase: int) -> tuple[np.dtype, int]:
    """The structured dtype of one point of n values per field starting at ``phase`` (rel. offset mod 8)."""
    off = phase
    names: list[str] = []
    formats: list[Any] = []
    offsets: list[int] = []
    for f in FIELDS:
        off = (off + 3) & ~3
        names.append(f"n_{f}")
        formats.append("<u4")
        offsets.append(off - phase)
        off += 4
        off = (off + 7) & ~7
        names.append(f)
        formats.append((np.dtype("<f8"), (n,)))
        offsets.append(off - phase)
        off += 8 * n
    off = (off + 3) & ~3
    names += ["sec", "nanosec"]
    formats += ["<i4", "<u4"]
    offsets += [off - phase, off + 4 - phase]
    off += 8
    size = off - phase
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": size}), size


def _layout(n: int, phase: int) -> tuple[np.dtype, int, np.dtype, int]:
    """(first point's dtype and size, the others' dtype and stride): the first point starts at
    ``phase``, every later one at the phase the first leaves, and from there the layout repeats."""
    first, size0 = _point_dtype(n, phase)
    rest, size = _point_dtype(n, (phase + size0) % 8)
    if ((phase + size0) % 8 + size) % 8 != (phase + size0) % 8:
        raise IrregularTrajectory("the point layout does not repeat")
    return first, size0, rest, size


def _string(s: str) -> bytes:
    b = s.encode("utf-8") + b"\x00"
    return struct.pack("<I", len(b)) + b


def encode(stamp_ns: int, frame_id: str, joint_names: Sequence[str], t_s: np.ndarray, positions: np.ndarray,
           velocities: np.ndarray, accelerations: np.ndarray, effort: np.ndarray) -> bytes:
    """The CDR bytes of the JointTrajectory (``time_from_start`` = round(t_s * 1e9) ns)."""
    body = bytearray()

    def pad(k: int) -> None:
        body.extend(b"\x00" * ((-len(body)) % k))

    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    body += struct.pack("<iI", sec, nsec)
    body += _string(frame_id)
    pad(4)
    body += struct.pack("<I", len(joint_names))
    for name in joint_names:
        pad(4)
        body += _string(name)
    pad(4)
    m = int(len(t_s))
    body += struct.pack("<I", m)
    n = int(np.asarray(positions).shape[1])
    if m == 0:
        return ENCAPSULATION_LE + bytes(body)
    first, _, rest, _ = _layout(n, len(body) % 8)
    t_ns = np.round(np.asarray(t_s, dtype=float) * 1e9).astype(np.int64)
    values = (positions, velocities, accelerations, effort)
    chunks = []
    for dtype, sl in ((first, slice(0, 1)), (rest, slice(1, m))):
        pts = np.zeros(len(range(m)[sl]), dtype=dtype)
        for f, arr in zip(FIELDS, values, strict=True):
            pts[f"n_{f}"] = n
            pts[f] = np.asarray(arr, dtype=float)[sl]
        pts["sec"] = t_ns[sl] // 1_000_000_000
        pts["nanosec"] = t_ns[sl] % 1_000_000_000
        chunks.append(pts.tobytes())
    return ENCAPSULATION_LE + bytes(body) + b"".join(chunks)


def decode(raw: bytes) -> TrajectoryArrays:
    """The arrays of a regular JointTrajectory; raises :class:`IrregularTrajectory` otherwise."""
    if len(raw) < 16 or raw[:2] != ENCAPSULATION_LE[:2]:
        raise IrregularTrajectory("not little-endian CDR")
    data = memoryview(raw)[4:]
    try:
        sec, nsec = struct.unpack_from("<iI", data, 0)
        off = 8

        def string(o: int) -> tuple[str, int]:
            o = (o + 3) & ~3
            (k,) = struct.unpack_from("<I", data, o)
            if k < 1 or o + 4 + k > len(data):
                raise IrregularTrajectory("bad string")
            return bytes(data[o + 4:o + 3 + k]).decode("utf-8"), o + 4 + k

        frame_id, off = string(off)
        off = (off + 3) & ~3
        (n_names,) = struct.unpack_from("<I", data, off)
        off += 4
        if n_names > 64:
            raise IrregularTrajectory("too many joint names")
        names = []
        for _ in range(n_names):
            name, off = string(off)
            names.append(name)
        off = (off + 3) & ~3
        (m,) = struct.unpack_from("<I", data, off)
        off += 4
    except (struct.error, UnicodeDecodeError) as exc:
        raise IrregularTrajectory(f"truncated or not UTF-8: {exc}") from exc
    n = len(names)
    if m == 0:
        raise IrregularTrajectory("no points")
    first, size0, rest, size = _layout(n, off % 8)
    if len(data) != off + size0 + (m - 1) * size:
        raise IrregularTrajectory("the points are not n values per field each")
    parts = (np.frombuffer(data, dtype=first, count=1, offset=off),
             np.frombuffer(data, dtype=rest, count=m - 1, offset=off + size0))
    for pts in parts:
        for f in FIELDS:
            if not np.all(pts[f"n_{f}"] == n):
                raise IrregularTrajectory(f"a point's {f} does not have {n} values")
    t_ns = np.concatenate([p["sec"].astype(np.int64) * 1_000_000_000 + p["nanosec"].astype(np.int64)
                           for p in parts])
    return TrajectoryArrays(int(sec) * 1_000_000_000 + int(nsec), frame_id, tuple(names), t_ns,
                            *(np.concatenate([p[f] for p in parts]) for f in FIELDS))
