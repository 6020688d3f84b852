"""Period statistics and CPU of the running graph's 1 kHz loop, over a window of --seconds.

    .venv/bin/python bench/bench_graph_timing.py                       # real time, SCHED_FIFO 10, 60 s
    .venv/bin/python bench/bench_graph_timing.py --runs 5 --bag        # five runs with the recorder
    .venv/bin/python bench/bench_graph_timing.py --sim-time --bag      # simulated time, paced at 2x
    .venv/bin/python bench/bench_graph_timing.py --separate-loops      # driver and tracker as 2 processes
    .venv/bin/python bench/bench_graph_timing.py --rt-priority 0       # normal scheduling
    .venv/bin/python bench/bench_graph_timing.py --trajectory out/strong.json   # replay a saved plan
    .venv/bin/python bench/bench_graph_timing.py --seconds 3.3 --runs 5 --bag \
        --compare off replan@20 replan@5 replan@2 replan@20/nice10    # side by side, round robin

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
- **command deadline** (the loop as a whole): a tick misses its deadline when the command it
  applies is not the one designed for it, the answer to the state ``command_delay_ticks`` (1)
  before (late over DDS, skipped states, watchdog), or when the tick itself started more than
  one period late (then the right command still reached the arm late in wall time: the rt
  host's only way to miss); measured by the driver, one verdict per tick. Goal: at most 0.1 %
  (issue 12).

``--compare CONFIG ...`` runs the configurations round robin (run 1 of each, then run 2 of each,
...: the other jobs' load falls on all alike) and ends with one row per configuration: ``off`` (no
re-planning), ``replan@HZ`` (run_stack --replan --replan-rate HZ), ``/niceN`` (the planner
child started under ``nice -n N``) and ``/leadS`` (``--replan-lead S``), e.g. ``replan@10/lead0.08``;
with re-planning the row carries the re-planner's figures from its status and the tracker's:
samples and segments per second, spliced / dropped late, state -> segment ready at the tracker
p50 / p99 (from the tracker's splice status) and state -> in force p50 / p99 (the tracker's per
splice: the splice less the state's stamp; the planner's splice - state of what it published
where the tracker has none).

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

from purpose_robot.description import JOINT_NAMES  # noqa: E402
from purpose_ros import localhost  # noqa: E402
from purpose_tools import graph as _graph  # noqa: E402
from purpose_tools import stack as run_stack  # noqa: E402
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
    d = int(rec["command_delay_ticks"]) if "command_delay_ticks" in rec else 0  # designed delay
    inw = (t >= t0) & (t < t1)
    tw, lw, dw = t[inw], late[inw], delay[inw]
    expected = int(round((t1 - t0) / period))
    gaps = np.diff(tw)
    late_ticks = int(np.sum(lw > period))
    never_run = max(expected - len(tw), 0)
    # A tick misses the command deadline if the command it applies is not the one designed for it
    # (a late command, none at all) or if it started more than one period late: then, in wall time,
    # that command reached the arm late even when it answered the right state (the rt host).
    sim = str(rec.get("clock_mode", "realtime")) == "sim"
    if sim:  # paced simulated time has no wall-clock deadline: only the command's own timeliness
        cmd_miss = int(np.sum(dw != d))
    else:
        cmd_miss = int(np.sum((dw != d) | (lw > period))) + never_run
    # Why a tick started late: the one before it was still working at its due time (overrun), or
    # it had ended in time and the loop woke late from its sleep (the scheduler, the machine).
    work_ms = np.array([])
    overrun = woke_late = 0
    if "end_s" in rec and len(rec["end_s"]):
        end = rec["end_s"]
        n_end = min(len(end), len(t))
        work = (end[:n_end] - t[:n_end])[inw[:n_end]]
        work_ms = 1e3 * work
        idx = np.nonzero(inw[:n_end] & (late[:n_end] > period))[0]
        idx = idx[idx > 0]
        due = t[idx] - late[idx]
        ran_over = end[idx - 1] > due
        overrun, woke_late = int(ran_over.sum()), int((~ran_over).sum())
    return {
        "work_ms": work_ms, "late_after_overrun": overrun, "late_after_sleep": woke_late,
        "ticks": len(tw), "expected": expected, "period_ms": 1e3 * gaps,
        "late_ms": 1e3 * lw, "loop_misses": late_ticks + never_run,
        "late_ticks": late_ticks, "never_run": never_run, "designed_delay": d,
        "cmd_on_time": int(np.sum(dw == d)), "cmd_late_1": int(np.sum(dw == d + 1)),
        "cmd_late_more": int(np.sum(dw >= d + 2)), "cmd_none": int(np.sum(dw < 0)), "cmd_misses": cmd_miss,
        "sim": sim,
        # simulated / wall time over the window (1 ms per tick run)
        "real_time_factor": 1e-3 * len(tw) / max(t1 - t0, 1e-9),
    }


def tracker_stats(rec: dict[str, np.ndarray], t0: float, t1: float, period_s: float = PERIOD_S) -> dict[str, Any]:
    """Figures of the tracker's per-command record inside the window (by publish time); ``period_s``
    is the wall-clock period of the driver's ticks (1 ms / sim speed in paced simulated time)."""
    take, pub, stamp = rec["take_s"], rec["publish_s"], rec["stamp_ns"]
    inw = (pub >= t0) & (pub < t1)
    stamps = stamp[inw]
    skipped = int(np.sum(np.maximum(np.diff(stamps) // 1_000_000 - 1, 0))) if len(stamps) > 1 else 0
    return {"commands": int(inw.sum()), "expected": int(round((t1 - t0) / period_s)),
            "period_ms": 1e3 * np.diff(pub[inw]), "compute_ms": 1e3 * (pub[inw] - take[inw]),
            "skipped_stamps": skipped}


def _ms(x: np.ndarray) -> str:
    if not len(x):
        return "n/a"
    return (f"{_pct(x, 50):.3f} / {_pct(x, 99):.3f} / {_pct(x, 99.9):.3f} / {float(np.max(x)):.1f}")


def format_table(d: dict[str, Any], tr: dict[str, Any], info: dict[str, Any]) -> str:
    n = d["expected"]
    prio = info["priority"]
    applied = info.get("scheduling")
    if info["layout"] == "rt_host":
        sched = f"loop thread: {applied or ('SCHED_FIFO ' + str(prio) if prio > 0 else 'normal scheduling')}"
        if info["clock"] != "real time" and prio > 0:
            sched += f", its sending thread SCHED_FIFO {max(prio - 1, 1)}"
    elif applied is not None and "SCHED_FIFO" not in applied:
        sched = f"driver loop: {applied}"
    else:
        sched = (f"SCHED_FIFO {prio} (driver loop; Fast DDS threads {max(prio - 1, 1)}, tracker 1 kHz thread "
                 f"{max(prio - 2, 1)})" if prio > 0 else "normal scheduling")
    rows = [
        f"{info['date']}: window {info['window_s']:.1f} s, {info['layout']}, {info['clock']}, {sched}, "
        f"designed command delay {d['designed_delay']} tick(s), recorder {'on' if info['bag'] else 'off'}, "
        f"load {info['load_start']} -> {info['load_end']}, {info['trajectory']}, {info.get('pinned')}, "
        f"{info.get('replan', 'no re-planning')}",
        "",
        "| loop | delivered / expected | period p50 / p99 / p99.9 / max [ms] | deadline misses | notes |",
        "|---|---|---|---|---|",
        f"| driver loop (1 kHz ticks) | {d['ticks']} / {n} | {_ms(d['period_ms'])} | "
        f"{d['loop_misses']} ({100 * d['loop_misses'] / max(n, 1):.2f} %) | started > 1 period late "
        f"{d['late_ticks']}, never run {d['never_run']}; lateness p99 {_pct(d['late_ms'], 99):.3f} ms, "
        f"max {float(np.max(d['late_ms'])) if len(d['late_ms']) else float('nan'):.1f} ms; tick work p50 / p99 / "
        f"p99.9 / max {_ms(d['work_ms'])} ms; late starts after an overrun {d['late_after_overrun']}, after a "
        f"sleep that woke late {d['late_after_sleep']} |",
        f"| tracker commands | {tr['commands']} / {tr['expected']} | {_ms(tr['period_ms'])} | "
        f"{tr['skipped_stamps']} states skipped | state taken -> command published p50 / p99 / max "
        f"{_pct(tr['compute_ms'], 50):.3f} / {_pct(tr['compute_ms'], 99):.3f} / "
        f"{float(np.max(tr['compute_ms'])) if len(tr['compute_ms']) else float('nan'):.1f} ms |",
        f"| command deadline (applied {d['designed_delay']} tick(s) after its state) | {d['cmd_on_time']} on time / "
        f"{n} | – | **{d['cmd_misses']} ({100 * d['cmd_misses'] / max(n, 1):.2f} %)** | 1 tick late "
        f"{d['cmd_late_1']}, >= 2 late {d['cmd_late_more']}, no fresh command {d['cmd_none']}, tick started > 1 "
        f"period late {d['late_ticks']}, never run {d['never_run']} |",
        "",
        "CPU over the window (cores): " + ", ".join(f"{k} {v:.2f}" for k, v in info["cpu_cores"].items()),
    ]
    if d.get("sim"):
        rows.append(f"simulated time: achieved real-time factor {d['real_time_factor']:.2f} over the window "
                    "(a paced tick has no wall-clock deadline: only late or missing commands count)")
    if info.get("recorder"):
        rows.append(f"recorder: {info['recorder']}")
    return "\n".join(rows)


def summary_table(runs: list[dict[str, Any]]) -> str:
    """One row per run: what the README quotes (every run, not the best)."""
    rows = ["| run | date (UTC) | layout | clock | real-time factor | recorder | load | CPU loops (cores) | "
            "CPU per process | command deadline missed | loop ticks late | recorder lost |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for i, r in enumerate(runs, 1):
        info, d = r["info"], r["driver"]
        n = max(d["expected"], 1)
        cpu = info["cpu_cores"]
        loops = sum(v for k, v in cpu.items() if k in ("rt_host", "driver", "tracker"))
        rows.append(
            f"| {i} | {info['date']} | {info['layout']} | {info['clock']} | {d.get('real_time_factor', 1.0):.2f} | "
            f"{'on' if info['bag'] else 'off'} | "
            f"{info['load_start']} | {loops:.2f} | " + ", ".join(f"{k} {v:.2f}" for k, v in cpu.items()) + " | "
            f"{d['cmd_misses']} ({100 * d['cmd_misses'] / n:.3f} %) | {d['loop_misses']} "
            f"({100 * d['loop_misses'] / n:.3f} %) | {info.get('recorder_lost', '–')} |")
    if len(runs) > 1:  # short windows (the execution alone): the runs together
        missed = sum(r["driver"]["cmd_misses"] for r in runs)
        ticks = max(sum(r["driver"]["expected"] for r in runs), 1)
        rows.append(f"\nall {len(runs)} runs: command deadline missed on {missed} of {ticks} ticks "
                    f"({100 * missed / ticks:.3f} %)")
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


def one_run(a: argparse.Namespace, log_dir: Path) -> dict[str, Any]:
    """Start the graph, execute the plan, measure the window, stop; the figures of the run."""
    argv = ["--sim-time", "--sim-speed", str(a.sim_speed)] if a.sim_time else ["--realtime"]
    argv += ["--rt-priority", str(a.rt_priority), "--domain-id", str(a.domain_id)]
    if a.startup_timeout is not None:
        argv += ["--startup-timeout", str(a.startup_timeout)]
    if a.separate_loops:
        argv.append("--separate-loops")
    if a.replan:
        argv += ["--replan", "--replan-rate", str(a.replan_rate)]
        if a.replan_lead is not None:
            argv += ["--replan-lead", str(a.replan_lead)]
    if a.markers:
        argv.append("--markers")
    args = run_stack.parse_args(argv)
    req = run_stack.build_request(args, f"bench_graph_timing-{os.getpid()}")
    log_dir.mkdir(parents=True, exist_ok=True)
    rec = {"driver": log_dir / "driver_timing.npz", "tracker": log_dir / "tracker_timing.npz"}
    for f in rec.values():
        f.unlink(missing_ok=True)
    cmds = run_stack.child_commands(args, req)
    if a.planner_nice:
        cmds["planner"] = ["nice", "-n", str(int(a.planner_nice)), *cmds["planner"]]
    if a.separate_loops:
        for name in ("driver", "tracker"):
            cmds[name] += ["-p", f"timing_record_path:={rec[name]}"]
    else:
        cmds["rt_host"] += ["-p", f"sea_driver_sim:timing_record_path:={rec['driver']}",
                            "-p", f"tracker:timing_record_path:={rec['tracker']}"]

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
    info: dict[str, Any] = {"priority": a.rt_priority, "window_s": a.seconds,
                            "layout": "separate driver + tracker" if a.separate_loops else "rt_host",
                            "clock": f"sim time x{a.sim_speed:g}" if a.sim_time else "real time",
                            "bag": a.bag, "date": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
                            "replan": (f"re-planning at {a.replan_rate:g} Hz" if a.replan else "no re-planning")
                            + (f", planner at nice {a.planner_nice}" if a.planner_nice else "")
                            + (", marker node" if a.markers else "")}
    rec_summary = log_dir / "record_summary.json"
    rec_summary.unlink(missing_ok=True)
    try:
        for name, cmd in cmds.items():
            stack.start(name, cmd)
        stack.wait_for("the graph", lambda: (
            monitor.planner_status is not None and monitor.planner_status["state"] in ("ready", "busy")
            and monitor.tracker_last is not None and monitor.count_publishers("/joint_states") > 0
            and monitor.count_subscribers("/planner/trajectory") > 1), args.startup_timeout)
        run_stack.check_loopback(_graph.group_pids([c.pid for c in stack.children]) + [os.getpid()])
        if a.bag:
            before = monitor.count_subscribers("/joint_states")
            stack.start("recorder", [_graph.PYTHON, str(REPO / "scripts" / "record.py"), "--out",
                                     str(log_dir / "bag"), "--summary-json", str(rec_summary),
                                     "--rt-priority", str(run_stack.recorder_priority(args))])
            stack.wait_for("the recorder", lambda: monitor.count_subscribers("/joint_states") > before, 60.0)
            time.sleep(0.5)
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
        if a.replan:  # the re-planner's status (2 Hz) after the window, and the tracker's splices
            time.sleep(0.6)
            block = run_stack.replan_block(monitor.replan_status, monitor.tracker_last, monitor.replan_segments)
            info["replan_block"] = json.loads(json.dumps(block, default=str))
    finally:
        codes = stack.stop()
        ex.shutdown()
        spinner.join(timeout=5.0)
        monitor.destroy_node()
        rclpy.try_shutdown()
    print("exit codes: " + ", ".join(f"{k} {v}" for k, v in codes.items()), file=sys.stderr)
    for name, f in rec.items():
        if not f.exists():
            raise _graph.GraphError(f"no timing record from the {name} ({f}); logs in {log_dir}")
    if a.bag and rec_summary.exists():
        rs = json.loads(rec_summary.read_text())
        info["recorder"] = _recorder_line(rs)
        info["recorder_lost"] = ", ".join(f"{c['lost']} of {c['published']}" for c in rs.get("counter_checks", []))
    info["scheduling"] = applied_scheduling(log_dir)
    d = driver_stats(dict(np.load(rec["driver"])), t0, t1)
    tr = tracker_stats(dict(np.load(rec["tracker"])), t0, t1, float(np.load(rec["driver"])["period_s"]))
    return {"info": info, "driver": d, "tracker": tr, "codes": codes}


def applied_scheduling(log_dir: Path) -> str | None:
    """What the driver's loop thread got, as it logged it ("realtime loop: SCHED_FIFO priority
    10", "sim loop: normal scheduling"); None if no log says."""
    for name in ("rt_host.log", "driver.log"):
        f = log_dir / name
        if f.exists():
            for line in f.read_text(errors="replace").splitlines():
                if "] [sea_driver_sim]: " in line and " loop: " in line:
                    return line.split(" loop: ", 1)[1].strip()
    return None


def _recorder_line(summary: dict[str, Any]) -> str:
    """The recorder's loss check, one line (its summary JSON, scripts/record.py): per 1 kHz topic,
    published (the publisher's own counter) vs recorded between its first and last report."""
    parts = [f"{c['topic']} {c['recorded']} of {c['published']} recorded, {c['lost']} lost ({c['counter']})"
             for c in summary.get("counter_checks", [])]
    return "; ".join(parts) if parts else "no counter check (no reports recorded)"


def parse_config(text: str) -> dict[str, Any]:
    """``off`` | ``replan@HZ[/niceN][/leadS]`` -> the options it sets."""
    out: dict[str, Any] = {"name": text, "replan": False, "planner_nice": 0}
    if text == "off":
        return out
    head, *mods = text.split("/")
    if not head.startswith("replan@") or any(not m.startswith(("nice", "lead")) for m in mods):
        raise ValueError(f"bad --compare configuration {text!r} (off | replan@HZ[/niceN][/leadS])")
    out["replan"] = True
    out["replan_rate"] = float(head[len("replan@"):])
    for m in mods:
        if m.startswith("nice"):
            out["planner_nice"] = int(m[len("nice"):])
        else:
            out["replan_lead"] = float(m[len("lead"):])
    return out


def _q(d: dict[str, Any] | None, unit: float = 1.0, fmt: str = "{:.2f}") -> str:
    if not d or d.get("p50") is None:
        return "-"
    return f"{fmt.format(d['p50'] * unit)} / {fmt.format(d['p99'] * unit)}"


def compare_table(by_config: dict[str, list[dict[str, Any]]]) -> str:
    """One row per configuration over all its runs (issue 14 item 5: the budget against the rate)."""
    rows = ["| configuration | runs | load (1 min) | command deadline missed | per run | rt host / planner "
            "CPU (cores) | re-plan samples / s | segments published / s | spliced / dropped late | "
            "state -> ready p50 / p99 (s) | state -> in force (splice) p50 / p99 (s) | planner step p50 / p99 (s) | "
            "late tick starts: after an overrun / after a late wake-up |",
            "|" + "---|" * 13]
    for name, runs in by_config.items():
        if not runs:
            continue
        missed = sum(r["driver"]["cmd_misses"] for r in runs)
        ticks = max(sum(r["driver"]["expected"] for r in runs), 1)
        per_run = ", ".join(f"{100 * r['driver']['cmd_misses'] / max(r['driver']['expected'], 1):.2f}" for r in runs)
        loads = [float(r["info"]["load_start"].split()[0]) for r in runs]
        cpu_rt = np.mean([r["info"]["cpu_cores"].get("rt_host", np.nan) for r in runs])
        cpu_pl = np.mean([r["info"]["cpu_cores"].get("planner", np.nan) for r in runs])
        blocks = [r["info"].get("replan_block") for r in runs if r["info"].get("replan_block")]
        if blocks:
            win = [r["info"]["window_s"] for r in runs if r["info"].get("replan_block")]
            samples = [((b.get("planner") or {}).get("counters") or {}).get("samples", 0) for b in blocks]
            pubs = [b.get("segments_published", 0) for b in blocks]
            rate_s = f"{sum(samples) / sum(win):.1f}"
            rate_p = f"{sum(pubs) / sum(win):.1f}"
            spl = f"{sum(b.get('count', 0) for b in blocks)} / {sum(b.get('dropped', 0) for b in blocks)}"
            ready = [b["latency_s"] for b in blocks if (b.get("latency_s") or {}).get("p50") is not None]
            lat = (f"{np.median([x['p50'] for x in ready]):.3f} / {max(x['p99'] for x in ready):.3f}"
                   if ready else "-")
            # in force: the tracker's own figure per splice (the planner's splice - state of every
            # segment it published counts iterations superseded on a pending one too)
            forc: list[dict[str, Any]] = [x for b in blocks
                                          if (x := (b.get("in_force_latency_s")
                                                    or (b.get("planner") or {}).get("splice_after_state_s")))
                                          and x.get("p50") is not None]
            inforce = (f"{np.median([x['p50'] for x in forc]):.3f} / {max(x['p99'] for x in forc):.3f}"
                       if forc else "-")
            st: list[dict[str, Any]] = [x for b in blocks if (x := (b.get("planner") or {}).get("solve_s"))
                                        and x.get("p50") is not None]
            step = f"{np.median([x['p50'] for x in st]):.3f} / {max(x['p99'] for x in st):.3f}" if st else "-"
        else:
            rate_s = rate_p = spl = lat = inforce = step = "-"
        rows.append(f"| {name} | {len(runs)} | {min(loads):.1f}-{max(loads):.1f} | **{missed} of {ticks} "
                    f"({100 * missed / ticks:.3f} %)** | {per_run} | {cpu_rt:.2f} / {cpu_pl:.2f} | {rate_s} | "
                    f"{rate_p} | {spl} | {lat} | {inforce} | {step} | "
                    f"{sum(r['driver']['late_after_overrun'] for r in runs)} / "
                    f"{sum(r['driver']['late_after_sleep'] for r in runs)} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=WINDOW_S, help="measurement window (s, default 60)")
    p.add_argument("--runs", type=int, default=1, help="runs in a row (each a new graph; all are reported)")
    p.add_argument("--rt-priority", type=int, default=REALTIME_PRIORITY_DEFAULT,
                   help=f"as run_stack --rt-priority (default {REALTIME_PRIORITY_DEFAULT}; 0 = normal)")
    p.add_argument("--separate-loops", action="store_true",
                   help="driver and tracker as two processes (run_stack --separate-loops) instead of the rt host")
    p.add_argument("--replan", action="store_true",
                   help="the planner re-plans during the execution (run_stack --replan; issue 14: the loops' "
                        "budget while it re-solves); with --seconds 3.3 the window is the execution")
    p.add_argument("--replan-rate", type=float, default=20.0, help="re-plan rate with --replan (Hz, default 20)")
    p.add_argument("--replan-lead", type=float, default=None, help="run_stack --replan-lead (s; default its own)")
    p.add_argument("--startup-timeout", type=float, default=None, metavar="S",
                   help="run_stack --startup-timeout (the re-planner's warm-up took > 120 s at load 20)")
    p.add_argument("--planner-nice", type=int, default=0, help="start the planner child under nice -n N")
    p.add_argument("--compare", nargs="+", metavar="CONFIG",
                   help="configurations run round robin, --runs each: off | replan@HZ[/niceN][/leadS] (overrides "
                        "--replan, --replan-rate, --planner-nice); ends with one row per configuration")
    p.add_argument("--markers", action="store_true", help="run the marker node too (run_stack --markers)")
    p.add_argument("--bag", action="store_true", help="run the recorder too (scripts/record.py), as --bag does")
    p.add_argument("--sim-time", action="store_true", help="simulated time, paced at --sim-speed")
    p.add_argument("--sim-speed", type=float, default=2.0, help="real-time factor of the paced sim time (default 2)")
    p.add_argument("--trajectory", type=Path, metavar="PLAN_JSON",
                   help="publish this saved plan's dense samples instead of asking the planner")
    p.add_argument("--domain-id", type=int, default=DOMAIN_ID)
    p.add_argument("--log-dir", type=Path, help="children's logs and timing records (default: temporary)")
    p.add_argument("--json", type=Path, help="also write the figures as JSON")
    p.add_argument("--pin", action="store_true",
                   help="pin the driver to the last CPU and the tracker to the one before (taskset -a), "
                        "the other processes stay free")
    a = p.parse_args(argv)
    base = a.log_dir or Path(tempfile.mkdtemp(prefix="bench_graph_timing_"))
    if a.compare:
        configs = [parse_config(c) for c in a.compare]
        by_config: dict[str, list[dict[str, Any]]] = {c["name"]: [] for c in configs}
        failed: dict[str, int] = {}
        for i in range(a.runs):
            for c in configs:
                ca = argparse.Namespace(**{**vars(a), **{k: v for k, v in c.items() if k != "name"}})
                tag = c["name"].replace("@", "_").replace("/", "_")
                try:
                    r = one_run(ca, base / f"{tag}_run{i + 1}")
                except _graph.GraphError as exc:   # (a graph that did not come up: counted, not measured)
                    failed[c["name"]] = failed.get(c["name"], 0) + 1
                    print(f"{c['name']} run {i + 1}: not measured: {exc}", flush=True)
                    continue
                by_config[c["name"]].append(r)
                d = r["driver"]
                print(f"{c['name']} run {i + 1}: {d['cmd_misses']} of {d['expected']} missed, load "
                      f"{r['info']['load_start']}", flush=True)
            print(compare_table(by_config), flush=True)
        print(f"\n{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, window {a.seconds:g} s, logs in {base}\n")
        print(compare_table(by_config))
        if failed:
            print("runs not measured (the graph did not come up): " + ", ".join(f"{k} {v}" for k, v in failed.items()))
        if a.json is not None:
            a.json.write_text(json.dumps({k: [{"info": r["info"], "cmd_misses": r["driver"]["cmd_misses"],
                                               "expected": r["driver"]["expected"]} for r in v]
                                          for k, v in by_config.items()}, indent=2, default=str))
        return 0
    runs = []
    for i in range(a.runs):
        r = one_run(a, base / f"run{i + 1}")
        runs.append(r)
        print(format_table(r["driver"], r["tracker"], r["info"]))
        print(f"tracker state at the end: {r['info']['tracker_state_at_end']}; logs and records in {base}/run{i + 1}\n",
              flush=True)
    print(summary_table(runs))
    if a.json is not None:
        def scalars(prefix: str, d: dict[str, Any]) -> dict[str, Any]:
            return {f"{prefix}.{k}": v for k, v in d.items() if not isinstance(v, np.ndarray)}

        flat = [{"info": r["info"], **scalars("driver", r["driver"]), **scalars("tracker", r["tracker"])}
                for r in runs]
        a.json.write_text(json.dumps(flat, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
