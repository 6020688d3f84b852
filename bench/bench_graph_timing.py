"""Period statistics of the running graph's 1 kHz loop (issue 4), over a window of --seconds.

    .venv/bin/python bench/bench_graph_timing.py                       # real time, SCHED_FIFO 10, 60 s
    .venv/bin/python bench/bench_graph_timing.py --rt-priority 0       # normal scheduling
    .venv/bin/python bench/bench_graph_timing.py --trajectory out/strong.json   # replay a saved plan

Starts the whole graph as ``scripts/run_stack.py --realtime`` does (driver, tracker, planner;
the same child commands, loopback check and shutdown), plans the strong task with the planner
(or, with ``--trajectory``, publishes the dense 1 ms samples of a saved plan's JSON, skipping
the solve), and from the moment the tracker executes measures for ``--seconds``: the plan, then
the hold. The measurement does not perturb the loop: driver and tracker record every tick into
preallocated arrays (``timing_record_path``, a few array appends per tick) and write them at
exit; the window is cut from those records by CLOCK_MONOTONIC, which every process shares.

Rows of the table:

- **driver loop**: ticks run vs expected (window / 1 ms), tick period (start to start) p50 /
  p99 / p99.9 / max, lateness, and its deadline misses: ticks started more than one period late
  plus ticks never run (dropped after a stall).
- **tracker commands**: commands published vs expected, period between publishes, and the
  callback's wall time (state taken to command published).
- **command deadline** (the loop as a whole): a tick misses its deadline when the command
  answering the previous state has not reached the driver by the time the tick applies it (the
  tick's 1 ms budget: publish state, tracker answers, driver takes), or when no fresh command
  exists (skipped states, watchdog); measured by the driver, one verdict per tick. Goal: under
  0.1 % (issue 4).

Also the CPU each process used over the window and the load average. Timing depends on the
machine and its load: say which when quoting (run it under ``flock /tmp/cpu.lock``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "scripts"))

import _graph  # noqa: E402
import run_stack  # noqa: E402

from purpose_robot.description import JOINT_NAMES  # noqa: E402
from purpose_ros import localhost  # noqa: E402
from sea_driver_sim.realtime import REALTIME_PRIORITY_DEFAULT  # noqa: E402

PERIOD_S = 1e-3
DOMAIN_ID = 44  # away from run_stack's 42 and the tests' domains
WINDOW_S = 60.0


def _cpu_s(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _group_cpu_s(leader: int) -> float:
    return sum(_cpu_s(p) for p in _graph.group_pids([leader]))


def _load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if len(x) else float("nan")


def driver_stats(rec: dict[str, np.ndarray], t0: float, t1: float) -> dict[str, Any]:
    """Figures of the driver's per-tick record inside the window [t0, t1) (monotonic s)."""
    t, late, delay = rec["t_s"], rec["late_s"], rec["delay_ticks"]
    period = float(rec["period_s"])
    inw = (t >= t0) & (t < t1)
    tw, lw, dw = t[inw], late[inw], delay[inw]
    expected = int(round((t1 - t0) / period))
    gaps = np.diff(tw)
    late_ticks = int(np.sum(lw > period))
    never_run = max(expected - len(tw), 0)
    cmd_miss = int(np.sum(dw != 0)) + never_run
    return {
        "ticks": len(tw), "expected": expected, "period_ms": 1e3 * gaps,
        "late_ms": 1e3 * lw, "loop_misses": late_ticks + never_run,
        "late_ticks": late_ticks, "never_run": never_run,
        "cmd_on_time": int(np.sum(dw == 0)), "cmd_late_1": int(np.sum(dw == 1)),
        "cmd_late_more": int(np.sum(dw >= 2)), "cmd_none": int(np.sum(dw < 0)), "cmd_misses": cmd_miss,
    }


def tracker_stats(rec: dict[str, np.ndarray], t0: float, t1: float) -> dict[str, Any]:
    """Figures of the tracker's per-command record inside the window (by publish time)."""
    take, pub, stamp = rec["take_s"], rec["publish_s"], rec["stamp_ns"]
    inw = (pub >= t0) & (pub < t1)
    stamps = stamp[inw]
    skipped = int(np.sum(np.maximum(np.diff(stamps) // 1_000_000 - 1, 0))) if len(stamps) > 1 else 0
    return {"commands": int(inw.sum()), "expected": int(round((t1 - t0) / PERIOD_S)),
            "period_ms": 1e3 * np.diff(pub[inw]), "compute_ms": 1e3 * (pub[inw] - take[inw]),
            "skipped_stamps": skipped}


def _ms(x: np.ndarray) -> str:
    if not len(x):
        return "n/a"
    return (f"{_pct(x, 50):.3f} / {_pct(x, 99):.3f} / {_pct(x, 99.9):.3f} / {float(np.max(x)):.1f}")


def format_table(d: dict[str, Any], tr: dict[str, Any], info: dict[str, Any]) -> str:
    n = d["expected"]
    rows = [
        f"window {info['window_s']:.1f} s, real time, "
        + (f"SCHED_FIFO {info['priority']} (driver loop; Fast DDS threads {max(info['priority'] - 1, 1)}, "
           f"tracker 1 kHz thread {max(info['priority'] - 2, 1)})" if info["priority"] > 0 else "normal scheduling")
        + f", load {info['load_start']} -> {info['load_end']}, {info['trajectory']}, {info.get('pinned')}",
        "",
        "| loop | delivered / expected | period p50 / p99 / p99.9 / max [ms] | deadline misses | notes |",
        "|---|---|---|---|---|",
        f"| driver loop (1 kHz ticks) | {d['ticks']} / {n} | {_ms(d['period_ms'])} | "
        f"{d['loop_misses']} ({100 * d['loop_misses'] / max(n, 1):.2f} %) | started > 1 period late "
        f"{d['late_ticks']}, never run {d['never_run']}; lateness p99 {_pct(d['late_ms'], 99):.3f} ms, "
        f"max {float(np.max(d['late_ms'])) if len(d['late_ms']) else float('nan'):.1f} ms |",
        f"| tracker commands | {tr['commands']} / {tr['expected']} | {_ms(tr['period_ms'])} | "
        f"{tr['skipped_stamps']} states skipped | state taken -> command published p50 / p99 / max "
        f"{_pct(tr['compute_ms'], 50):.3f} / {_pct(tr['compute_ms'], 99):.3f} / "
        f"{float(np.max(tr['compute_ms'])) if len(tr['compute_ms']) else float('nan'):.1f} ms |",
        f"| command deadline (state -> command -> driver, 1 ms) | {d['cmd_on_time']} on time / {n} | – | "
        f"**{d['cmd_misses']} ({100 * d['cmd_misses'] / max(n, 1):.2f} %)** | 1 tick late {d['cmd_late_1']}, "
        f">= 2 late {d['cmd_late_more']}, no fresh command {d['cmd_none']}, tick never run {d['never_run']} |",
        "",
        "CPU over the window (cores): " + ", ".join(f"{k} {v:.2f}" for k, v in info["cpu_cores"].items()),
    ]
    return "\n".join(rows)


def _pin(stack: Any) -> str:
    """Pin every thread of the driver to the last CPU and of the tracker to the one before."""
    import subprocess

    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        return "not pinned (one CPU)"
    where = {"driver": cpus[-1], "tracker": cpus[-2]}
    for c in stack.children:
        if c.name in where:
            subprocess.run(["taskset", "-a", "-pc", str(where[c.name]), str(c.pid)], check=True,
                           capture_output=True, timeout=10)
    return ", ".join(f"{k} on CPU {v}" for k, v in where.items())


def trajectory_from_plan_json(path: Path) -> Any:
    """A JointTrajectory of the dense 1 ms samples of a saved plan (``purpose_planner`` CLI JSON)."""
    from builtin_interfaces.msg import Duration
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    dense = json.loads(path.read_text())["dense"]
    msg = JointTrajectory()
    msg.joint_names = list(JOINT_NAMES)
    for i, t in enumerate(dense["t"]):
        ns = int(round(float(t) * 1e9))
        p = JointTrajectoryPoint()
        p.positions, p.velocities = list(dense["q"][i]), list(dense["qd"][i])
        p.accelerations, p.effort = list(dense["qdd"][i]), list(dense["u"][i])
        p.time_from_start = Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        msg.points.append(p)
    return msg


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=WINDOW_S, help="measurement window (s, default 60)")
    p.add_argument("--rt-priority", type=int, default=REALTIME_PRIORITY_DEFAULT,
                   help=f"as run_stack --rt-priority (default {REALTIME_PRIORITY_DEFAULT}; 0 = normal)")
    p.add_argument("--trajectory", type=Path, metavar="PLAN_JSON",
                   help="publish this saved plan's dense samples instead of asking the planner")
    p.add_argument("--domain-id", type=int, default=DOMAIN_ID)
    p.add_argument("--log-dir", type=Path, help="children's logs and timing records (default: temporary)")
    p.add_argument("--json", type=Path, help="also write the figures as JSON")
    p.add_argument("--pin", action="store_true",
                   help="pin the driver to the last CPU and the tracker to the one before (taskset -a), "
                        "the other processes stay free")
    a = p.parse_args(argv)

    args = run_stack.parse_args(["--realtime", "--rt-priority", str(a.rt_priority), "--domain-id",
                                 str(a.domain_id)])
    req = run_stack.build_request(args, f"bench_graph_timing-{os.getpid()}")
    log_dir = a.log_dir or Path(tempfile.mkdtemp(prefix="bench_graph_timing_"))
    log_dir.mkdir(parents=True, exist_ok=True)
    rec = {"driver": log_dir / "driver_timing.npz", "tracker": log_dir / "tracker_timing.npz"}
    for f in rec.values():
        f.unlink(missing_ok=True)
    cmds = run_stack.child_commands(args, req)
    for name in ("driver", "tracker"):
        cmds[name] += ["-p", f"timing_record_path:={rec[name]}"]

    localhost.configure(a.domain_id)
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from trajectory_msgs.msg import JointTrajectory

    stack = run_stack.Stack(args, log_dir)
    rclpy.init()
    monitor = run_stack.make_monitor(rclpy)()
    ex = SingleThreadedExecutor()
    ex.add_node(monitor)
    spinner = threading.Thread(target=ex.spin, daemon=True)
    spinner.start()
    info: dict[str, Any] = {"priority": a.rt_priority, "window_s": a.seconds}
    try:
        for name, cmd in cmds.items():
            stack.start(name, cmd)
        stack.wait_for("the graph", lambda: (
            monitor.planner_status is not None and monitor.planner_status["state"] in ("ready", "busy")
            and monitor.tracker_last is not None and monitor.count_publishers("/joint_states") > 0
            and monitor.count_subscribers("/planner/trajectory") > 1), args.startup_timeout)
        run_stack.check_loopback(_graph.group_pids([c.pid for c in stack.children]) + [os.getpid()])
        info["pinned"] = _pin(stack) if a.pin else "not pinned"
        n_before = len(monitor.tracker_status)
        if a.trajectory is not None:
            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
            pub = monitor.create_publisher(JointTrajectory, "/planner/trajectory", qos)
            pub.publish(trajectory_from_plan_json(a.trajectory))
            info["trajectory"] = f"saved plan {a.trajectory}"
        else:
            stack.wait_for("the planner", lambda: monitor.request_pub.get_subscription_count() > 0, 10.0)
            monitor.send(req)
            stack.wait_for("the plan", lambda: req["request_id"] in monitor.results, args.plan_timeout,
                           lambda el: f"planning... {el:.0f} s")
            res = monitor.results[req["request_id"]]
            if not res["ok"]:
                raise _graph.GraphError(f"planning failed: {res['status']}: {res['message']}")
            info["trajectory"] = f"strong plan ({res['metrics'].get('duration_s', float('nan')):.2f} s, solve " \
                                 f"{res['solve_time_s']:.1f} s)"
        stack.wait_for("the tracker to execute", lambda: any(
            run_stack._tracker_state(s) in ("executing", "holding") for _, s in monitor.tracker_status[n_before:]),
            30.0)
        info["load_start"] = _load()
        pids = {c.name: c.pid for c in stack.children}
        cpu0 = {k: _group_cpu_s(v) for k, v in pids.items()}
        cpu0["bench (this process)"] = time.process_time()
        t0 = time.monotonic()

        def progress(el: float) -> str:
            return f"measuring... {el:.0f}/{a.seconds:.0f} s (tracker {run_stack._tracker_state(monitor.tracker_last)})"

        stack.wait_for("the window", lambda: time.monotonic() - t0 >= a.seconds, a.seconds + 30.0, progress)
        t1 = time.monotonic()
        cpu1 = {k: _group_cpu_s(v) for k, v in pids.items()}
        cpu1["bench (this process)"] = time.process_time()
        info["cpu_cores"] = {k: (cpu1[k] - cpu0[k]) / (t1 - t0) for k in cpu0}
        info["load_end"] = _load()
        info["tracker_state_at_end"] = run_stack._tracker_state(monitor.tracker_last)
    finally:
        codes = stack.stop()
        ex.shutdown()
        spinner.join(timeout=5.0)
        monitor.destroy_node()
        rclpy.try_shutdown()
    print("exit codes: " + ", ".join(f"{k} {v}" for k, v in codes.items()), file=sys.stderr)
    for name, f in rec.items():
        if not f.exists():
            print(f"error: no timing record from the {name} ({f}); logs in {log_dir}", file=sys.stderr)
            return 1
    d = driver_stats(dict(np.load(rec["driver"])), t0, t1)
    tr = tracker_stats(dict(np.load(rec["tracker"])), t0, t1)
    print(format_table(d, tr, info))
    print(f"tracker state at the end: {info['tracker_state_at_end']}; logs and records in {log_dir}")
    if a.json is not None:
        flat = {"info": info, **{f"driver.{k}": v for k, v in d.items() if not isinstance(v, np.ndarray)},
                **{f"tracker.{k}": v for k, v in tr.items() if not isinstance(v, np.ndarray)}}
        a.json.write_text(json.dumps(flat, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
