"""The solver's progress while a plan is being solved (``python -m purpose_planner plan``).

CasADi's fatrop and its IPOPT and sqpmethod passes accept an ``iteration_callback``, but
fatrop never calls it (CasADi 3.8, measured: 0 calls in 841 iterations). What all three do
write is their iteration log, and CasADi writes every solver's log through Python's
``sys.stdout``. So a pass built with its log on (``PlannerOptions(solver_log=True)``: fatrop
and IPOPT print level 5, sqpmethod ``print_iteration``) is run with ``sys.stdout`` swapped for
a reader that parses the log's rows (``iter objective inf_pr inf_du ...``, the same first four
columns in the three solvers), keeps the newest and prints one line to ``stream`` (stderr)
every ``interval_s``, from ``after_s`` into the solve: short solves print nothing. Nothing of
the log reaches the real stdout, which keeps the CLI's summary. The line comes with the first
log row after each half second, so an iteration longer than that delays it.

For a single-threaded caller that builds only logging solvers (the CLI), not for the planner
node: the ``sys.stdout`` swap is process-wide, and fatrop's print level is process-wide too
(measured: it is set by each fatrop solver's first solve, so a quiet solver solving for the
first time silences a logging one that solved before, and a quiet one solving again after a
logging one's first solve prints its log to stdout). Logging costs nothing measurable: in one
process, alternating, 5 runs each (2026-12-23 19:38, load 6-7), strong 0.585 s quiet vs
0.588 s logging (median), blend 1.85 vs 1.72 s, the same iterations.
"""

from __future__ import annotations

import re
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TextIO

# iteration number (IPOPT marks restoration iterations with "r"), objective, inf_pr, inf_du
_ROW = re.compile(r"^\s*(\d+)r?\s+([-+]?\d[\d.]*(?:[eE][-+]?\d+)?)\s+(\d[\d.]*(?:[eE][-+]?\d+)?)"
                  r"\s+(\d[\d.]*(?:[eE][-+]?\d+)?)(?:\s|$)")


@dataclass
class Iterate:
    """One row of a solver's iteration log."""

    solver: str
    iteration: int
    objective: float
    constraint_violation: float   # inf_pr: the largest violation of a constraint
    dual_infeasibility: float     # inf_du


def parse_row(solver: str, line: str) -> Iterate | None:
    """The iterate of one log line of fatrop, IPOPT or sqpmethod (None: not an iteration row)."""
    m = _ROW.match(line)
    if m is None:
        return None
    return Iterate(solver, int(m.group(1)), float(m.group(2)), float(m.group(3)), float(m.group(4)))


class SolverProgress:
    """Reads the solver passes' logs and prints the newest iterate every ``interval_s``.

    Use: ``Planner(options=PlannerOptions(solver_log=True), progress=SolverProgress())``;
    the planner runs each pass inside ``progress.solving(name)``. ``objective_scale``: the
    factor the NLP's objective carries (the planner's ``OBJECTIVE_SCALE``), divided out so the
    printed objective is the plan's.
    """

    def __init__(self, stream: TextIO | None = None, interval_s: float = 0.5, after_s: float = 0.5,
                 objective_scale: float = 1.0, clock: Callable[[], float] = time.perf_counter) -> None:
        self.stream = stream
        self.interval_s = interval_s
        self.after_s = after_s
        self.objective_scale = objective_scale
        self.clock = clock
        self.latest: Iterate | None = None
        self.rows = 0            # iteration rows read since begin()
        self.printed = 0         # progress lines printed since begin()
        self._t0: float | None = None
        self._last_print = -float("inf")

    def begin(self) -> None:
        """Start timing a new solve (the first ``solving`` does this by itself)."""
        self._t0 = self.clock()
        self._last_print = -float("inf")
        self.latest, self.rows, self.printed = None, 0, 0

    @contextmanager
    def solving(self, solver: str) -> Iterator[None]:
        """Run one pass of ``solver`` with its log (written to ``sys.stdout``) read by this."""
        if self._t0 is None:
            self.begin()
        reader = _LogReader(lambda line: self.feed(solver, line))
        saved = sys.stdout
        sys.stdout = reader
        try:
            yield
        finally:
            sys.stdout = saved
            reader.close()

    def feed(self, solver: str, line: str) -> None:
        """One line of ``solver``'s log."""
        row = parse_row(solver, line)
        if row is None:
            return
        self.latest, self.rows = row, self.rows + 1
        now = self.clock()
        if self._t0 is None:
            self._t0 = now
        if now - self._t0 >= self.after_s and now - self._last_print >= self.interval_s:
            self._last_print = now
            self.printed += 1
            stream = self.stream if self.stream is not None else sys.stderr
            print(self.format(row, now - self._t0), file=stream, flush=True)

    def format(self, row: Iterate, elapsed_s: float) -> str:
        return (f"  solving {elapsed_s:5.1f} s: {row.solver} iteration {row.iteration}, objective "
                f"{row.objective / self.objective_scale:.6g}, constraint violation {row.constraint_violation:.1e}")


class _LogReader:
    """A write-only text stream that hands complete lines to ``on_line``."""

    def __init__(self, on_line: Callable[[str], None]) -> None:
        self._on_line = on_line
        self._partial = ""

    def write(self, text: str) -> int:
        lines = (self._partial + text).split("\n")
        self._partial = lines.pop()
        for line in lines:
            self._on_line(line)
        return len(text)

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return False

    def close(self) -> None:
        if self._partial:
            self._on_line(self._partial)
            self._partial = ""
