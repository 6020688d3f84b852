#!/usr/bin/env python3
"""The fault matrix (issue 11, item 6): kill or hang each process of the graph in each phase.

    .venv/bin/python bench/bench_faults.py                                 # all 24 cells, sim time
    .venv/bin/python bench/bench_faults.py --process planner --fault kill  # a part of it
    .venv/bin/python bench/bench_faults.py --cell rt_host:kill:execution --keep
    .venv/bin/python bench/bench_faults.py --separate-loops --realtime     # driver and tracker, real time

Every cell is one ``scripts/run_stack.py --sim-time --bag DIR --domain-id D --log-dir L
--summary-json J --no-analyze`` run (``--realtime`` for real time, ``--separate-loops`` for the
two-process layout), strong task. The bench reads run_stack's stderr line by line and injects the
fault into one process (the pid from run_stack's ``started NAME (pid N)`` line, or run_stack's
own):

* faults: ``kill`` = SIGKILL; ``stop`` = SIGSTOP, 2 s later SIGCONT (a hung process);
* phases: ``planning`` = right after run_stack prints ``sent request``; ``execution`` = 1.0 s
  (wall) after its first ``executing t=`` line; ``holding`` = at its first ``settling...`` line
  (the tracker holds the plan's end).

Per cell it reports:

* detection: injection -> run_stack's first stderr line reporting a problem (``error:``,
  ``warning``, ``died``, ``timed out``, ``lost``, ...; the line is shown: it names the process when
  run_stack knows it), or its exit if no line did and it exited non-zero (``(exit)``); for faults
  of run_stack itself: injection -> the last of its children gone (``(children gone)``);
* the arm after the fault, from the bag: the largest EE displacement over the 5 s of simulated
  (or real) time after the fault relative to the EE at the fault (forward kinematics of
  ``purpose_tools/graph.py``), and the peak |measured (spring) torque| of any joint over that window,
  with the length of the window the bag holds. The fault's instant in the bag's time base is the
  stamp of the last ``/joint_states`` the recorder received before the injection (bag time =
  reception time, system clock). Killing the process that simulates the arm (rt_host, driver)
  leaves no data, and so does killing the recorder: the table says so instead of a number;
* run_stack's exit code and its first ``error:`` line; the children's exit codes run_stack printed;
* processes left: any process of the graph (every descendant of run_stack seen while it ran,
  polled every 0.2 s, each checked by pid and start time) still alive 2 s after run_stack exited;
  the bench then kills them (by pid) and runs ``fastdds shm clean``;
* the bag: ``scripts/bag_recover.py`` first if ``metadata.yaml`` is missing (``recovered``), then
  ``scripts/bag_info.py --verify``; "complete" = the 1 kHz ``/joint_states`` stamps received
  before the injection are contiguous (no step longer than 1.5 ms) and the last of them was
  received at most 1 s before the injection.

Every run is bounded (``--timeout``, default 240 s: then SIGINT, 20 s later SIGKILL of run_stack and
of everything it started). Domain ids cycle through ``--domain-ids`` (default 85-89). Bags are
deleted after their cell unless ``--keep``; logs and run_stack's stderr stay in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from purpose_robot.description import JOINT_NAMES, UPRIGHT_TARGET_M  # noqa: E402
from purpose_ros import localhost  # noqa: E402
from purpose_ros.fast_io import CdrError, decode_joint_state  # noqa: E402
from purpose_tools import graph as _graph  # noqa: E402

PYTHON = sys.executable
SCRIPTS = REPO / "scripts"
FAULTS = ("kill", "stop")
PHASES = ("planning", "execution", "holding")
RT_HOST_LAYOUT = ("rt_host", "planner", "recorder", "run_stack")
SEPARATE_LAYOUT = ("driver", "tracker", "planner", "recorder", "run_stack")
SIMULATOR = ("rt_host", "driver")  # the processes that simulate the arm
STOP_S = 2.0  # SIGSTOP ... SIGCONT
EXECUTION_DELAY_S = 1.0  # "mid-execution": this long (wall) after the first "executing" line
DRIFT_WINDOW_S = 5.0  # the arm after the fault: this long (stamp time) after it
LEFT_AFTER_S = 2.0  # "processes left": alive this long after run_stack exited
COMPLETE_SLACK_S = 1.0  # the bag may end this long before the fault and still be "complete"
GAP_FACTOR = 1.5  # a /joint_states stamp step longer than this many periods is a gap
CELL_TIMEOUT_S = 240.0
CHILDREN_GONE_TIMEOUT_S = 15.0  # run_stack killed: wait this long for its children to go
DOMAIN_IDS = (85, 86, 87, 88, 89)
POLL_S = 0.02
TREE_POLL_S = 0.2
# A line of run_stack's stderr that reports a problem (besides naming the faulted process).
_PROBLEM = re.compile(r"error|died|timed out|fault|lost|stale|warning|interrupted|not respond|restart",
                      re.IGNORECASE)
_STARTED = re.compile(r"^started (\S+) \(pid (\d+)\)")
_PLAN_OK = re.compile(r"^plan ok after")


@dataclass(frozen=True)
class Cell:
    process: str
    fault: str
    phase: str

    @property
    def name(self) -> str:
        return f"{self.process}-{self.fault}-{self.phase}"


@dataclass
class BagReport:
    """What the bag says (None where it could not be measured)."""

    exists: bool = False
    recovered: bool = False
    recover_line: str = ""
    readable: bool = False
    verify_line: str = ""
    states: int = 0
    states_before_fault: int = 0
    gaps_before_fault: int = 0
    missing_before_fault: int = 0
    end_before_fault_s: float | None = None  # injection - reception of the last state before it (wall)
    complete: bool = False
    fault_stamp_s: float | None = None
    window_s: float | None = None  # stamp time the bag holds after the fault (up to DRIFT_WINDOW_S)
    ee_drift_m: float | None = None
    ee_drift_end_m: float | None = None  # at the window's end
    target_error_end_m: float | None = None  # EE at the window's end to the strong task's target
    peak_torque_nm: float | None = None
    peak_torque_before_nm: float | None = None  # over the same length before the fault (reference)
    note: str = ""


@dataclass
class CellResult:
    cell: Cell
    layout: str
    clock: str
    domain_id: int
    reached: bool = False  # the phase's trigger was seen and the fault injected
    injected_pid: int | None = None
    t_inject_s: float | None = None  # since run_stack's start (wall)
    detection_s: float | None = None
    detection_kind: str = ""  # "line", "exit", "children gone", "none"
    detection_line: str = ""
    exit_code: int | None = None
    exit_after_s: float | None = None  # injection -> run_stack's exit
    timed_out: bool = False
    error_line: str = ""
    child_exit_codes: str = ""
    plan_ok_after_s: float | None = None  # injection -> "plan ok" line (planning-phase faults)
    tracebacks: list[str] = field(default_factory=list)  # stderr/log files holding a traceback
    left: list[str] = field(default_factory=list)
    killed_left: list[int] = field(default_factory=list)
    bag: BagReport = field(default_factory=BagReport)
    wall_s: float = 0.0
    out_dir: str = ""


# --------------------------------------------------------------------------------------------
# Processes
# --------------------------------------------------------------------------------------------


def _stat(pid: int) -> tuple[int, str, int] | None:
    """(ppid, state, start time in clock ticks) of ``pid``, or None if it does not exist."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    rest = raw[raw.rfind(")") + 2:].split()
    return int(rest[1]), rest[0], int(rest[19])


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def descendants(root: int) -> dict[int, tuple[int, str]]:
    """Every live descendant of ``root``: pid -> (start time, command line + " <ppid>")."""
    children: dict[int, list[int]] = {}
    starts: dict[int, int] = {}
    parent: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        st = _stat(int(entry))
        if st is None:
            continue
        children.setdefault(st[0], []).append(int(entry))
        starts[int(entry)] = st[2]
        parent[int(entry)] = st[0]
    out: dict[int, tuple[int, str]] = {}
    todo = list(children.get(root, []))
    while todo:
        pid = todo.pop()
        if pid in out:
            continue
        out[pid] = (starts[pid], f"{_cmdline(pid)} <{parent[pid]}>")
        todo.extend(children.get(pid, []))
    return out


def alive(pid: int, start: int) -> bool:
    """``pid`` is the same process (start time) and not a zombie."""
    st = _stat(pid)
    return st is not None and st[2] == start and st[1] != "Z"


def _signal(pid: int, sig: signal.Signals) -> None:
    try:
        os.kill(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def kill_known(known: dict[int, tuple[int, str]], timeout_s: float = 5.0) -> list[int]:
    """SIGCONT + SIGKILL every still-alive process of ``known`` (by pid); the pids killed."""
    live = [pid for pid, (start, _) in known.items() if alive(pid, start)]
    for pid in live:
        _signal(pid, signal.SIGCONT)
        _signal(pid, signal.SIGKILL)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(alive(p, known[p][0]) for p in live):
        time.sleep(0.05)
    return live


# --------------------------------------------------------------------------------------------
# The bag
# --------------------------------------------------------------------------------------------


def _first_line(text: str) -> str:
    return next((ln.strip() for ln in text.splitlines() if ln.strip()), "")


def read_joint_states(bag: Path) -> dict[str, np.ndarray]:
    """/joint_states of a bag: recv_ns (bag time), stamp_ns, q and effort (n, 3), in bag order."""
    from rosbags.rosbag2 import Reader

    recv: list[int] = []
    stamp: list[int] = []
    q: list[tuple[float, ...]] = []
    eff: list[tuple[float, ...]] = []
    with Reader(bag) as reader:
        conns = [c for c in reader.connections if c.topic == "/joint_states"]
        idx: tuple[int, ...] | None = None
        for _conn, t_ns, raw in reader.messages(connections=conns):
            try:
                m = decode_joint_state(bytes(raw))
            except CdrError:
                continue
            if idx is None:
                try:
                    idx = tuple(m.name.index(j) for j in JOINT_NAMES)
                except ValueError:
                    continue
            if len(m.position) != len(m.name) or len(m.effort) != len(m.name):
                continue
            recv.append(int(t_ns))
            stamp.append(m.stamp_ns)
            q.append(tuple(m.position[i] for i in idx))
            eff.append(tuple(m.effort[i] for i in idx))
    return {
        "recv_ns": np.array(recv, dtype=np.int64),
        "stamp_ns": np.array(stamp, dtype=np.int64),
        "q": np.array(q, dtype=float).reshape(-1, 3),
        "effort": np.array(eff, dtype=float).reshape(-1, 3),
    }


def bag_figures(js: dict[str, np.ndarray], t_fault_ns: int, window_s: float = DRIFT_WINDOW_S) -> dict[str, Any]:
    """Completeness up to the fault and the arm after it, from /joint_states (pure).

    Args:
        js: ``read_joint_states`` arrays.
        t_fault_ns: the injection on the bag's clock (system clock, ns).
    """
    out: dict[str, Any] = {"states": int(len(js["stamp_ns"]))}
    before = js["recv_ns"] <= t_fault_ns
    out["states_before_fault"] = int(before.sum())
    if not before.any():
        out.update(complete=False, note="no /joint_states before the fault")
        return out
    st = np.sort(js["stamp_ns"][before])
    d = np.diff(st)
    period = float(np.median(d)) if len(d) else 1e6
    gaps = d > GAP_FACTOR * period
    out["gaps_before_fault"] = int(gaps.sum())
    out["missing_before_fault"] = int(np.sum(np.round(d[gaps] / period) - 1)) if gaps.any() else 0
    out["non_increasing_before_fault"] = int(np.sum(d <= 0))
    end_gap_s = (t_fault_ns - int(js["recv_ns"][before].max())) * 1e-9
    out["end_before_fault_s"] = end_gap_s
    out["complete"] = bool(not gaps.any() and end_gap_s <= COMPLETE_SLACK_S)
    # The fault's instant in stamp time: the newest state received before the injection.
    i_fault = int(np.flatnonzero(before)[np.argmax(js["stamp_ns"][before])])
    s_fault = int(js["stamp_ns"][i_fault])
    out["fault_stamp_s"] = s_fault * 1e-9
    p_fault = _graph.ee_position_m(js["q"][i_fault])
    win_ns = int(window_s * 1e9)
    after = (js["stamp_ns"] > s_fault) & (js["stamp_ns"] <= s_fault + win_ns)
    if after.any():
        order = np.argsort(js["stamp_ns"][after], kind="stable")
        q_after = js["q"][after][order]
        drift = np.linalg.norm(_graph.ee_position_m(q_after) - p_fault, axis=1)
        out["window_s"] = float((js["stamp_ns"][after].max() - s_fault) * 1e-9)
        out["ee_drift_m"] = float(drift.max())
        out["ee_drift_end_m"] = float(drift[-1])
        out["peak_torque_nm"] = float(np.abs(js["effort"][after]).max())
        out["target_error_end_m"] = float(np.linalg.norm(_graph.ee_position_m(q_after[-1]) - UPRIGHT_TARGET_M))
    else:
        out["window_s"] = 0.0
    prior = (js["stamp_ns"] <= s_fault) & (js["stamp_ns"] > s_fault - win_ns)
    if prior.any():
        out["peak_torque_before_nm"] = float(np.abs(js["effort"][prior]).max())
    return out


def check_bag(bag: Path, t_fault_ns: int | None, env: dict[str, str]) -> BagReport:
    """Recover (if metadata.yaml is missing), verify and measure the bag of one cell."""
    rep = BagReport(exists=bag.is_dir())
    if not rep.exists:
        rep.note = "no bag folder"
        return rep
    if not (bag / "metadata.yaml").exists():
        p = subprocess.run([PYTHON, str(SCRIPTS / "bag_recover.py"), str(bag)], cwd=REPO, env=env,
                           capture_output=True, text=True, timeout=300, check=False)
        rep.recovered = p.returncode == 0
        rep.recover_line = f"bag_recover.py exit {p.returncode}: {_first_line(p.stdout + p.stderr)}"[:200]
    p = subprocess.run([PYTHON, str(SCRIPTS / "bag_info.py"), str(bag), "--verify"], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=300, check=False)
    verify = next((ln.strip() for ln in p.stdout.splitlines() if ln.startswith("Verify:")), "")
    rep.readable = p.returncode == 0
    rep.verify_line = (verify or _first_line(p.stderr) or f"exit {p.returncode}")[:200]
    if not rep.readable or t_fault_ns is None:
        return rep
    try:
        js = read_joint_states(bag)
    except Exception as exc:  # noqa: BLE001 - an unreadable bag is a finding, not a crash of the bench
        rep.readable = False
        rep.note = f"reading /joint_states failed: {exc}"[:200]
        return rep
    for k, v in bag_figures(js, t_fault_ns).items():
        if hasattr(rep, k):
            setattr(rep, k, v)
    return rep


# --------------------------------------------------------------------------------------------
# One cell
# --------------------------------------------------------------------------------------------


class StderrReader(threading.Thread):
    """Collects run_stack's stderr lines with their monotonic arrival time (and copies them)."""

    def __init__(self, stream: Any, copy: Path) -> None:
        super().__init__(name="stderr", daemon=True)
        self.stream = stream
        self.copy = copy
        self.lines: list[tuple[float, str]] = []
        self.lock = threading.Lock()

    def run(self) -> None:
        with open(self.copy, "w") as f:
            for raw in iter(self.stream.readline, b""):
                line = raw.decode(errors="replace").rstrip("\n")
                with self.lock:
                    self.lines.append((time.monotonic(), line))
                f.write(line + "\n")
                f.flush()

    def snapshot(self) -> list[tuple[float, str]]:
        with self.lock:
            return list(self.lines)


def _trigger(phase: str, line: str) -> bool:
    if phase == "planning":
        return line.startswith("sent request")
    if phase == "execution":
        return line.startswith("executing t=")
    return line.startswith("settling...")


def _names_fault(line: str) -> bool:
    """A line of run_stack's own that reports a problem (not a quoted log tail of a node)."""
    if line.startswith("started ") or line.startswith("    ["):
        return False
    return bool(_PROBLEM.search(line))


def _tracebacks(paths: Sequence[Path]) -> list[str]:
    found = []
    for p in paths:
        try:
            if "Traceback (most recent call last)" in p.read_text(errors="replace"):
                found.append(p.name)
        except OSError:
            pass
    return found


def run_cell(cell: Cell, out_dir: Path, domain_id: int, separate_loops: bool = False,
             realtime: bool = False, timeout_s: float = CELL_TIMEOUT_S, keep_bag: bool = False,
             log: Any = None) -> CellResult:
    """Run run_stack once, inject ``cell``'s fault, measure, clean up. Never raises for a finding."""
    layout = "separate loops (driver, tracker)" if separate_loops else "rt_host (driver + tracker)"
    res = CellResult(cell, layout, "real time" if realtime else "simulated (--sim-time)", domain_id)
    d = out_dir / cell.name
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    res.out_dir = str(d)
    bag, logs, summary = d / "bag", d / "logs", d / "summary.json"
    cmd = [PYTHON, str(SCRIPTS / "run_stack.py"), "--realtime" if realtime else "--sim-time",
           "--bag", str(bag), "--domain-id", str(domain_id), "--log-dir", str(logs),
           "--summary-json", str(summary), "--no-analyze"]
    if separate_loops:
        cmd.append("--separate-loops")
    env = localhost.child_env(domain_id)
    say = log or (lambda _m: None)
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdin=subprocess.DEVNULL,
                            stdout=open(d / "stdout.txt", "wb"),  # noqa: SIM115 - closed with the process
                            stderr=subprocess.PIPE, start_new_session=True)
    assert proc.stderr is not None
    reader = StderrReader(proc.stderr, d / "stderr.txt")
    reader.start()
    known: dict[int, tuple[int, str]] = {}
    names: dict[int, str] = {proc.pid: "run_stack"}
    t_tree = 0.0
    t_inject: float | None = None
    t_inject_ns: int | None = None
    t_cont: float | None = None
    t_trigger: float | None = None
    t_exit: float | None = None  # run_stack's exit
    n_seen = 0
    deadline = t0 + timeout_s
    sigint_at: float | None = None
    try:
        while True:
            now = time.monotonic()
            running = proc.poll() is None
            if running and now - t_tree >= TREE_POLL_S:
                known.update(descendants(proc.pid))
                t_tree = now
            if not running and t_exit is None:
                t_exit = now
            lines = reader.snapshot()
            for t_line, line in lines[n_seen:]:
                m = _STARTED.match(line)
                if m:
                    names[int(m.group(2))] = m.group(1)
                if t_trigger is None and t_inject is None and _trigger(cell.phase, line):
                    t_trigger = t_line
            n_seen = len(lines)
            if t_inject is None and t_trigger is not None and running:
                delay = EXECUTION_DELAY_S if cell.phase == "execution" else 0.0
                if now >= t_trigger + delay:
                    pid = proc.pid if cell.process == "run_stack" else next(
                        (p for p, n in names.items() if n == cell.process), None)
                    if pid is None:
                        say(f"  {cell.name}: no pid for {cell.process} (started: {sorted(names.values())})")
                        t_trigger = None  # not started (yet): wait for the next trigger
                    else:
                        known.update(descendants(proc.pid))
                        res.injected_pid = pid
                        t_inject, t_inject_ns = time.monotonic(), time.time_ns()
                        _signal(pid, signal.SIGKILL if cell.fault == "kill" else signal.SIGSTOP)
                        res.reached = True
                        res.t_inject_s = t_inject - t0
                        say(f"  {cell.name}: {cell.fault} pid {pid} at {res.t_inject_s:.1f} s")
                        if cell.fault == "stop":
                            t_cont = t_inject + STOP_S
            if t_cont is not None and now >= t_cont:
                _signal(res.injected_pid or 0, signal.SIGCONT)
                t_cont = None
            if t_exit is not None and t_cont is None:
                break
            if now > deadline and sigint_at is None and running:
                res.timed_out = True
                say(f"  {cell.name}: timed out after {timeout_s:.0f} s, SIGINT to run_stack")
                _signal(proc.pid, signal.SIGCONT)
                _signal(proc.pid, signal.SIGINT)
                sigint_at = now
            if sigint_at is not None and now > sigint_at + 20.0 and running:
                _signal(proc.pid, signal.SIGKILL)
            time.sleep(POLL_S)
    finally:
        if t_cont is not None:
            _signal(res.injected_pid or 0, signal.SIGCONT)
        if proc.poll() is None:
            _signal(proc.pid, signal.SIGKILL)
        proc.wait()
        if t_exit is None:
            t_exit = time.monotonic()
    reader.join(timeout=5.0)
    res.exit_code = proc.returncode
    for pid in list(names):  # children started between two polls of the tree
        st = _stat(pid)
        if pid != proc.pid and st is not None and pid not in known:
            known[pid] = (st[2], _cmdline(pid))
    # Processes left LEFT_AFTER_S after run_stack exited; when run_stack was the fault, also when
    # its last child went (polled, at most CHILDREN_GONE_TIMEOUT_S).
    t_gone: float | None = None
    t_left = t_exit + LEFT_AFTER_S
    t_stop = t_exit + (CHILDREN_GONE_TIMEOUT_S if cell.process == "run_stack" else LEFT_AFTER_S)
    checked = False
    while True:
        now = time.monotonic()
        live = [pid for pid, (s, _) in known.items() if alive(pid, s)]
        if not live and t_gone is None:
            t_gone = now
        if now >= t_left and not checked:
            res.left = [f"{names.get(p) or _short(known[p][1], names)}({p})" for p in live]
            checked = True
        if checked and (not live or now >= t_stop):
            break
        time.sleep(POLL_S)
    lines = reader.snapshot()
    after = [(t, ln) for t, ln in lines if t_inject is not None and t >= t_inject]
    if t_inject is not None:
        res.exit_after_s = t_exit - t_inject
        if cell.process == "run_stack" and cell.fault == "kill":
            if t_gone is not None:
                res.detection_s, res.detection_kind = t_gone - t_inject, "children gone"
            else:
                res.detection_kind = "none"
        else:
            hit = next(((t, ln) for t, ln in after if _names_fault(ln)), None)
            if hit is not None:
                res.detection_s, res.detection_kind, res.detection_line = hit[0] - t_inject, "line", hit[1][:200]
            elif res.exit_code not in (0, None):
                res.detection_s, res.detection_kind = t_exit - t_inject, "exit"
            else:
                res.detection_kind = "none"
        plan_ok = next((t for t, ln in after if _PLAN_OK.match(ln)), None)
        res.plan_ok_after_s = None if plan_ok is None else plan_ok - t_inject
    res.error_line = next((ln.strip() for _, ln in lines if ln.startswith("error:")), "")[:240]
    res.child_exit_codes = next((ln[len("exit codes: "):] for _, ln in lines if ln.startswith("exit codes:")), "")
    res.killed_left = kill_known(known)
    _graph.clean_shm()
    res.tracebacks = _tracebacks([d / "stderr.txt", *sorted(logs.glob("*.log"))])
    res.bag = check_bag(bag, t_inject_ns, env)
    if not keep_bag and bag.exists():
        shutil.rmtree(bag)
    res.wall_s = time.monotonic() - t0
    return res


def _short(cmdline: str, names: dict[int, str]) -> str:
    """A short name for a grandchild: what it runs, and whose child it is."""
    m = re.search(r" <(\d+)>$", cmdline)
    of = f" of {names.get(int(m.group(1)), m.group(1))}" if m else ""
    if "resource_tracker" in cmdline:
        return "mp resource tracker" + of
    if "spawn_main" in cmdline:
        return "mp worker" + of
    parts = cmdline.split()
    if "-m" in parts and parts.index("-m") + 1 < len(parts):
        return parts[parts.index("-m") + 1] + of
    return (Path(parts[1]).name if len(parts) > 1 else (parts[0] if parts else "?")) + of


# --------------------------------------------------------------------------------------------
# The table
# --------------------------------------------------------------------------------------------


def _s(x: float | None, unit: str = " s", nd: int = 2) -> str:
    return "n/a" if x is None else f"{x:.{nd}f}{unit}"


def arm_cell(r: CellResult) -> str:
    b = r.bag
    if not r.reached:
        return "n/a (fault not injected)"
    if r.cell.process in SIMULATOR and r.cell.fault == "kill":
        return "no data after the fault: the simulated arm died with its process"
    if r.cell.process == "recorder" and r.cell.fault == "kill":
        return "no data after the fault: the recorder was killed (bag ends there)"
    if not b.readable:
        return "n/a (bag unreadable)"
    if b.ee_drift_m is None:
        return "no /joint_states after the fault in the bag" + (f" ({b.note})" if b.note else "") + (
            " (the graph went down with run_stack)" if r.cell.process == "run_stack" and r.cell.fault == "kill" else "")
    txt = (f"EE drift max {b.ee_drift_m * 1e3:.2f} mm (end {(b.ee_drift_end_m or 0.0) * 1e3:.2f} mm) over "
           f"{b.window_s or 0.0:.2f} s; peak \\|tau\\| {b.peak_torque_nm or 0.0:.1f} Nm")
    if b.peak_torque_before_nm is not None:
        txt += f" (before {b.peak_torque_before_nm:.1f})"
    if b.target_error_end_m is not None and r.cell.phase != "planning":
        txt += f"; end {b.target_error_end_m * 1e3:.1f} mm from the target"
    if r.cell.process == "run_stack" and r.cell.fault == "kill":
        txt += " (the graph went down with run_stack)"
    return txt


def detection_cell(r: CellResult) -> str:
    if not r.reached:
        return "n/a"
    if r.detection_kind == "none":
        return "not detected"
    kind = {"line": "", "exit": " (exit)", "children gone": " (children gone)"}[r.detection_kind]
    line = f": `{_md(r.detection_line[:90])}`" if r.detection_line else ""
    return f"{_s(r.detection_s)}{kind}{line}"


def bag_cell(r: CellResult) -> str:
    b = r.bag
    if not b.exists:
        return "no bag"
    parts = []
    if b.recovered or b.recover_line:
        parts.append("recovered" if b.recovered else f"recovery failed ({_md(b.recover_line[:80])})")
    parts.append("readable" if b.readable else f"UNREADABLE ({_md(b.verify_line[:80])})")
    if b.readable and r.reached:
        if b.complete:
            parts.append(f"complete to fault - {_s(b.end_before_fault_s)}")
        elif b.states_before_fault == 0:
            parts.append("no states before the fault")
        else:
            why = []
            if b.gaps_before_fault:
                why.append(f"{b.gaps_before_fault} gaps, {b.missing_before_fault} missing")
            if b.end_before_fault_s is not None and b.end_before_fault_s > COMPLETE_SLACK_S:
                why.append(f"ends {b.end_before_fault_s:.2f} s before the fault")
            parts.append("INCOMPLETE (" + "; ".join(why) + ")")
    return ", ".join(parts)


def _md(text: str) -> str:
    return text.replace("|", "\\|").replace("`", "'")


def format_table(results: Sequence[CellResult], header: str) -> str:
    lines = [header, "",
             "| process | fault | phase | detection | arm after the fault (bag) | exit | error (first line) "
             "| children's exit codes | left 2 s after | bag |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        c = r.cell
        fault = "SIGKILL" if c.fault == "kill" else f"SIGSTOP {STOP_S:.0f} s"
        ex = "n/a" if r.exit_code is None else str(r.exit_code)
        if r.timed_out:
            ex += " (bench timeout)"
        if r.exit_after_s is not None:
            ex += f" after {r.exit_after_s:.1f} s"
        err = _md(r.error_line[:110]) if r.error_line else "-"
        if r.plan_ok_after_s is not None and c.phase == "planning":
            err += f" (plan ok {r.plan_ok_after_s:.1f} s after the fault)"
        if r.tracebacks:
            err += f"; TRACEBACK in {', '.join(r.tracebacks)}"
        left = ", ".join(r.left) if r.left else "none"
        lines.append(f"| {c.process} | {fault} | {c.phase} | {detection_cell(r)} | {arm_cell(r)} | {ex} | {err} "
                     f"| {_md(r.child_exit_codes) or '-'} | {left} | {bag_cell(r)} |")
    return "\n".join(lines)


LEGEND = f"""
detection: injection -> run_stack's first line reporting a problem (shown), "(exit)" its non-zero exit, \
"(children gone)" (run_stack killed) the last of its children gone. arm: over the {DRIFT_WINDOW_S:.0f} s \
of stamps after the fault, the largest EE displacement from the EE at the fault (the planned motion \
included: mid-execution the arm is meant to move on) and at the window's end, peak |spring torque| \
over the window (before: the same length before the fault), the EE's distance from the target \
(0, 0.86) m at the window's end. left: processes of the graph alive {LEFT_AFTER_S:.0f} s after run_stack \
exited (then killed by the bench). bag: recovered with bag_recover.py if metadata.yaml was missing, \
readable = bag_info.py --verify, complete = /joint_states contiguous up to its end, which is at most \
{COMPLETE_SLACK_S:.0f} s before the fault (shown: how long before)."""


def header_line(separate_loops: bool, realtime: bool) -> str:
    head = subprocess.run(["git", "-C", str(REPO), "log", "-1", "--format=%h"], capture_output=True,
                          text=True, check=False).stdout.strip()
    dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True, check=False).stdout.strip()
    load = os.getloadavg()
    lay = "--separate-loops (driver, tracker)" if separate_loops else "rt_host (driver + tracker in one process)"
    return (f"Fault matrix, {datetime.now():%Y-%m-%d %H:%M}, layout {lay}, "
            f"clock {'real time (--realtime)' if realtime else 'simulated (--sim-time)'}, strong task, "
            f"commit {head}{' + uncommitted changes' if dirty else ''}, load {load[0]:.1f}/{load[1]:.1f}/{load[2]:.1f}")


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------


def select_cells(processes: Sequence[str], faults: Sequence[str], phases: Sequence[str],
                 cells: Sequence[str] | None, layout: Sequence[str]) -> list[Cell]:
    """The cells to run, in table order (``cells`` as PROCESS:FAULT:PHASE, each part may be '*')."""
    out = []
    for p in layout:
        for f in FAULTS:
            for ph in PHASES:
                if p in processes and f in faults and ph in phases:
                    if cells:
                        ok = any(all(a in ("*", b) for a, b in zip(spec.split(":"), (p, f, ph), strict=False))
                                 for spec in cells)
                        if not ok:
                            continue
                    out.append(Cell(p, f, ph))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--process", nargs="+", metavar="P",
                    help="processes to fault (default: all of the layout: rt_host or driver tracker, planner, "
                    "recorder, run_stack)")
    ap.add_argument("--fault", nargs="+", choices=FAULTS, default=list(FAULTS))
    ap.add_argument("--phase", nargs="+", choices=PHASES, default=list(PHASES))
    ap.add_argument("--cell", dest="cells", action="append", metavar="P:F:PH",
                    help="only this cell (e.g. rt_host:kill:execution, planner:*:*); repeatable")
    ap.add_argument("--separate-loops", action="store_true", help="driver and tracker as two processes")
    ap.add_argument("--realtime", action="store_true", help="real time instead of --sim-time")
    ap.add_argument("--domain-ids", type=int, nargs="+", default=list(DOMAIN_IDS),
                    help="ROS domain ids to cycle through (default 85-89)")
    ap.add_argument("--timeout", type=float, default=CELL_TIMEOUT_S, help="per run, s (default 240)")
    ap.add_argument("--out", type=Path, help="folder for logs (default: a new folder in /tmp)")
    ap.add_argument("--keep", action="store_true", help="keep the bags")
    ap.add_argument("--json", type=Path, help="also write every cell's result as JSON")
    args = ap.parse_args(argv)
    layout = SEPARATE_LAYOUT if args.separate_loops else RT_HOST_LAYOUT
    processes = args.process or list(layout)
    bad = [p for p in processes if p not in layout]
    if bad:
        ap.error(f"--process {' '.join(bad)} not in this layout ({', '.join(layout)})")
    if any(not 0 <= d <= 232 for d in args.domain_ids):
        ap.error("--domain-ids must be in [0, 232]")
    cells = select_cells(processes, args.fault, args.phase, args.cells, layout)
    if not cells:
        ap.error("no cell selected")
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_faults_"))
    out.mkdir(parents=True, exist_ok=True)
    header = header_line(args.separate_loops, args.realtime)

    def say(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    say(f"{len(cells)} cells, logs in {out}")
    results: list[CellResult] = []
    for i, cell in enumerate(cells):
        dom = args.domain_ids[i % len(args.domain_ids)]
        say(f"[{i + 1}/{len(cells)}] {cell.name} (domain {dom})")
        r = run_cell(cell, out, dom, args.separate_loops, args.realtime, args.timeout, args.keep, say)
        say(f"  exit {r.exit_code}, detection {detection_cell(r)}, left {r.left or 'none'}, "
            f"bag {bag_cell(r)}, {r.wall_s:.0f} s")
        results.append(r)
        if args.json is not None:
            args.json.write_text(json.dumps([asdict(x) for x in results], indent=2))
    print(format_table(results, header))
    print(LEGEND)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
