"""Loss checks on recorded streams, from the raw CDR bytes (ROS-free, no deserialisation).

Two evidence sources a publisher of the project leaves in its messages:

* ``header.stamp`` of stamped types (``sensor_msgs/JointState`` and other types whose first field
  is a ``std_msgs/Header``): a 1 kHz stream stamped at 1 ms spacing shows a lost message as a
  2 ms step;
* an integer ``"seq"`` in the JSON of a ``std_msgs/String`` message: consecutive values differ
  by one.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

GAP_FACTOR = 1.5  # a step longer than 1.5 nominal periods is a gap
MIN_SAMPLES = 10  # fewer stamps than this: no period estimate, no verdict


@dataclass(frozen=True)
class GapReport:
    """Gaps in a sequence that should advance by a constant step.

    Attributes:
        n: samples looked at.
        step: nominal step (median of the positive differences; ns for stamps, 1 for seq).
        gaps: steps longer than ``GAP_FACTOR`` nominal steps.
        missing: samples the gaps stand for (sum of ``round(step_i / step) - 1``).
        non_increasing: steps that were zero or negative (duplicates, reordering, clock resets).
    """

    n: int
    step: float
    gaps: int
    missing: int
    non_increasing: int


def _endian(data: bytes) -> str:
    # CDR encapsulation header: 0x00 0x00 big endian, 0x00 0x01 little endian (plain CDR or CDR2).
    return "<" if data[1] & 1 else ">"


def cdr_header_stamp_ns(data: bytes) -> int:
    """The ``header.stamp`` (ns) of a CDR message whose first field is a ``std_msgs/Header``."""
    sec, nanosec = struct.unpack_from(_endian(data) + "iI", data, 4)
    return int(sec) * 1_000_000_000 + int(nanosec)


def cdr_string(data: bytes) -> str:
    """The ``data`` of a CDR ``std_msgs/String`` (length-prefixed, NUL-terminated)."""
    (length,) = struct.unpack_from(_endian(data) + "I", data, 4)
    return data[8 : 8 + max(0, length - 1)].decode("utf-8", errors="replace")


def json_seq(data: bytes) -> int | None:
    """The integer ``seq`` of a JSON ``std_msgs/String`` message, or None."""
    try:
        value = json.loads(cdr_string(data))
    except (ValueError, struct.error):
        return None
    seq = value.get("seq") if isinstance(value, dict) else None
    return seq if isinstance(seq, int) and not isinstance(seq, bool) else None


def json_counters(data: bytes) -> tuple[float, dict[str, int]] | None:
    """``(stamp_s, counters)`` of a driver diagnostics JSON ``std_msgs/String``, or None."""
    try:
        value = json.loads(cdr_string(data))
    except (ValueError, struct.error):
        return None
    if not isinstance(value, dict):
        return None
    stamp, counters = value.get("stamp_s"), value.get("counters")
    if not isinstance(stamp, int | float) or not isinstance(counters, dict):
        return None
    return float(stamp), {k: v for k, v in counters.items() if isinstance(v, int) and not isinstance(v, bool)}


@dataclass(frozen=True)
class CounterCheck:
    """A publisher's own count against the recorded messages over the same stamp interval.

    Attributes:
        published: counter increase between the first and the last report.
        recorded: recorded messages stamped in (first report's stamp, last report's stamp].
        other_increases: the increase of every other counter over the same reports.
    """

    published: int
    recorded: int
    other_increases: dict[str, int]

    @property
    def lost(self) -> int:
        return self.published - self.recorded


def counter_check(
    reports: list[tuple[float, dict[str, int]]], stamps_ns: Sequence[int] | np.ndarray, counter: str = "steps"
) -> CounterCheck | None:
    """Compare ``counter`` of periodic reports with the recorded stream's stamps.

    The driver publishes a report right after the joint state of the same tick, stamped with
    that state's stamp and with ``counters.steps`` = states published so far, so the states
    published between two reports are exactly those stamped in (first, last]. (The tracker's
    ``/tracker/status`` does the same with ``counters.commands`` and its torque commands.)
    Stamps are matched to half a nominal period (report stamps are float seconds).

    Only reports stamped within the recorded stream count: the report and the stream topics are
    matched at different times when a recording starts and leave in either order when it stops,
    so a report before the first (or after the last) recorded message says nothing about loss.

    Returns:
        None with fewer than 2 such reports carrying ``counter`` or fewer than 2 stamps.
    """
    s = np.sort(np.asarray(stamps_ns, dtype=np.int64))
    if len(s) < 2:
        return None
    half_ns = 0.5 * float(np.median(np.diff(s)))
    first, last = float(s[0]) - half_ns, float(s[-1]) + half_ns
    rep = [(t, c) for t, c in reports if counter in c and first <= t * 1e9 <= last]
    if len(rep) < 2:
        return None
    (t0, c0), (t1, c1) = rep[0], rep[-1]
    lo, hi = round(t0 * 1e9 + half_ns), round(t1 * 1e9 + half_ns)
    recorded = int(np.count_nonzero((s > lo) & (s <= hi)))
    others = {k: c1[k] - c0[k] for k in c1 if k != counter and k in c0}
    return CounterCheck(published=c1[counter] - c0[counter], recorded=recorded, other_increases=others)


def sequence_gaps(values: np.ndarray | Sequence[int], step: float | None = None) -> GapReport | None:
    """Gaps in ``values`` (stamps in ns, or sequence numbers with ``step=1``).

    Args:
        values: in receive order.
        step: the nominal step; default: the median positive difference.

    Returns:
        None when there are fewer than ``MIN_SAMPLES`` values.
    """
    v = np.asarray(values, dtype=np.int64)
    if len(v) < MIN_SAMPLES:
        return None
    d = np.diff(v)
    positive = d[d > 0]
    if step is None:
        if len(positive) == 0:
            return GapReport(len(v), float("nan"), 0, 0, int(np.sum(d <= 0)))
        step = float(np.median(positive))
    big = positive[positive > GAP_FACTOR * step]
    missing = int(np.sum(np.round(big / step).astype(np.int64) - 1))
    return GapReport(n=len(v), step=step, gaps=len(big), missing=missing, non_increasing=int(np.sum(d <= 0)))
