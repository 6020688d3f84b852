"""The orchestrator's summary and process helpers, on synthetic data with known answers."""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from purpose_robot.model import forward_kinematics, jacobian  # noqa: E402
from purpose_tools import graph as _graph  # noqa: E402
from purpose_tools import stack as run_stack  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _ref(duration_s=2.0):
    t = np.arange(0.0, duration_s + 1e-9, 1e-3)
    s = t / duration_s
    q = np.stack([math.pi * s, 0.2 * np.sin(math.pi * s), 0.1 * s], axis=1)
    qd = np.gradient(q, t, axis=0)
    u = np.stack([20 * np.cos(math.pi * s), 5 * np.ones_like(s), -2 * s], axis=1)
    return {"t_s": t, "q": q, "qd": qd, "u": u}


def test_ee_kinematics_match_the_casadi_model():
    rng = np.random.default_rng(0)
    for _ in range(5):
        q, qd = rng.uniform(-2, 2, 3), rng.uniform(-3, 3, 3)
        p_ref = np.asarray(forward_kinematics(q)).ravel()
        np.testing.assert_allclose(_graph.ee_position_m(q), p_ref, atol=1e-12)
        np.testing.assert_allclose(_graph.ee_velocity_mps(q, qd), np.asarray(jacobian(q)) @ qd, atol=1e-12)
    np.testing.assert_allclose(_graph.ee_position_m(np.zeros((2, 3))), [[0, -0.86], [0, -0.86]], atol=1e-12)


def test_summary_of_a_perfect_run_matches_the_plan():
    ref = _ref()
    t0 = 100.0  # driver time base of the execution start
    hold = 1.0
    tt = np.arange(0.0, ref["t_s"][-1] + hold, 1e-3)
    q = np.stack([np.interp(tt, ref["t_s"], ref["q"][:, i]) for i in range(3)], axis=1)
    qd = np.stack([np.interp(tt, ref["t_s"], ref["qd"][:, i]) for i in range(3)], axis=1)
    qd[tt > ref["t_s"][-1]] = 0.0
    u = np.stack([np.interp(tt, ref["t_s"], ref["u"][:, i]) for i in range(3)], axis=1)
    joints = {"t_s": tt + t0, "q": q, "qd": qd, "effort": u}
    target = _graph.ee_position_m(ref["q"][-1]).tolist()
    dt = np.diff(ref["t_s"])
    rms = float(np.sqrt(np.mean((dt[:, None] * ref["u"][:-1] ** 2).sum(axis=0) / ref["t_s"][-1])))
    result = {"request_id": "r", "solve_time_s": 1.0, "n_points": len(ref["t_s"]), "payload_kg": 6.0,
              "metrics": {"duration_s": 2.0, "peak_abs_torque_nm": np.abs(ref["u"]).max(axis=0).tolist(),
                          "rms_torque_nm": rms, "ee_final_velocity_mps": [0.0, 0.0], "target_error_m": 0.0}}
    s = run_stack.summarise("strong", {"target_m": target}, result, ref, joints, joints, t0, t0 + 2.0,
                            {"counters": {"deadline_misses": 3, "watchdog_trips": 0, "late_commands": 4}},
                            {"counters": {"late_ticks": 1, "missed_stamps": 2}})
    assert s["rms_tracking_error_rad"] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(s["measured_peak_abs_torque_nm"], result["metrics"]["peak_abs_torque_nm"])
    assert s["measured_rms_torque_nm"] == pytest.approx(rms, rel=1e-3)
    assert s["measured_final_ee_error_m"] == pytest.approx(0.0, abs=1e-9)
    assert s["executed_duration_s"] == pytest.approx(2.0)
    # reached = the first sample after the last one farther than the tolerance from the target,
    # recomputed here with the CasADi forward kinematics on the same 1 ms samples
    p_model = np.array([np.asarray(forward_kinematics(qi)).ravel() for qi in q])
    far = np.nonzero(np.linalg.norm(p_model - np.array(target), axis=1) > s["target_tolerance_m"])[0]
    assert s["measured_time_to_target_s"] == pytest.approx(tt[far[-1] + 1], abs=1e-9)
    assert 1.5 < s["measured_time_to_target_s"] <= 2.0
    assert s["deadline_misses"] == {"driver.deadline_misses": 3, "driver.watchdog_trips": 0,
                                    "driver.late_commands": 4, "tracker.late_ticks": 1, "tracker.missed_stamps": 2}
    text = run_stack.format_summary(s)
    assert "final EE error" in text and "deadline misses" in text

    # A run that lags the plan by 50 ms: tracking error, and a fast-task speed read at the plan end.
    lagged = {**joints, "t_s": joints["t_s"] + 0.05}
    s2 = run_stack.summarise("fast", {}, result, ref, lagged, lagged, t0, None, None, None)
    assert s2["rms_tracking_error_rad"] > 0.01
    q_end, qd_end = (np.array([np.interp(2.0 - 0.05, ref["t_s"], ref[k][:, i]) for i in range(3)])
                     for k in ("q", "qd"))
    v_end = _graph.ee_velocity_mps(q_end, qd_end)
    assert s2["measured_final_ee_speed_mps"] == pytest.approx(float(np.hypot(*v_end)), rel=1e-2)


def test_request_from_a_phases_file(tmp_path):
    """--phases: the file's request with the task and target its last phase makes (the summary
    judges the run by them); conflicting options and a bad file are refused, naming the cause."""
    example = REPO / "purpose_planner" / "examples" / "lift_then_throw.json"
    req = run_stack.build_request(run_stack.parse_args(["--phases", str(example)]), "p")
    assert req["request_id"] == "p" and req["task"] == "fast" and "target_m" not in req
    assert [ph["end"]["type"] for ph in req["phases"]] == ["rest", "release"]
    # a lift that ends at rest at a target: judged as that phase's task, at its target
    f = tmp_path / "lift.json"
    f.write_text('[{"task": "strong", "grid": 12, "end": {"type": "rest", "target_m": [0.2, 0.7]}}]')
    req = run_stack.build_request(run_stack.parse_args(["--phases", str(f), "--payload", "3"]), "q")
    assert (req["task"], req["target_m"], req["payload_kg"]) == ("strong", [0.2, 0.7], 3.0)
    f.write_text('[{"task": "strong", "grid": 12, "end": {"type": "rest", "target_m": [2.0, 0.7]}}]')
    with pytest.raises(run_stack.msgs_json.MessageError, match="reach"):
        run_stack.build_request(run_stack.parse_args(["--phases", str(f)]), "r")
    f.write_text('{"task": "blend", "phases": [{"task": "strong", "grid": 12, '
                 '"end": {"type": "release", "angle_deg": 45}}]}')
    with pytest.raises(run_stack.msgs_json.MessageError, match="derived"):
        run_stack.build_request(run_stack.parse_args(["--phases", str(f)]), "s")
    for extra in (["--task", "blend"], ["--target", "0.1", "0.8"], ["--grid", "20"], ["--request", str(f)]):
        with pytest.raises(SystemExit):
            run_stack.parse_args(["--phases", str(example), *extra])


def test_request_from_options_and_file(tmp_path):
    args = run_stack.parse_args(["--task", "blend", "--payload", "5", "--target", "0.1", "0.8"])
    assert run_stack.build_request(args, "x") == {"request_id": "x", "task": "blend", "payload_kg": 5.0,
                                                  "target_m": [0.1, 0.8]}
    f = tmp_path / "req.json"
    f.write_text('{"task": "fast", "grid": 12}')
    args = run_stack.parse_args(["--request", str(f)])
    assert run_stack.build_request(args, "y") == {"request_id": "y", "task": "fast", "grid": 12}
    f.write_text('{"task": "fast", "grid": 1200}')
    with pytest.raises(run_stack.msgs_json.MessageError, match="grid"):
        run_stack.build_request(run_stack.parse_args(["--request", str(f)]), "z")
    cmds = run_stack.child_commands(run_stack.parse_args(["--sim-time", "--task", "fast", "--separate-loops"]),
                                    {"task": "fast"})
    assert "clock_mode:=sim" in cmds["driver"] and "payload_kg:=2.0" in cmds["driver"]
    assert "use_sim_time:=true" in cmds["tracker"]
    # real time is the default (README's main command); --sim-time and --lockstep opt out; by
    # default driver and tracker are one process, each parameter scoped to its node
    default = run_stack.child_commands(run_stack.parse_args([]), {"task": "strong"})
    assert set(default) == {"rt_host", "planner"}
    assert default["rt_host"][:3] == [run_stack._graph.PYTHON, "-m", "purpose_control.rt_host"]
    assert "sea_driver_sim:clock_mode:=realtime" in default["rt_host"]
    assert "tracker:use_sim_time:=false" in default["rt_host"]
    assert run_stack.parse_args(["--lockstep"]).sim_time is True
    # the planner's solvers: uncompiled by default; compiled on request, with time to compile them
    assert "compiled_solver:=false" in default["planner"]
    compiled_args = run_stack.parse_args(["--compiled-planner"])
    assert "compiled_solver:=true" in run_stack.child_commands(compiled_args, {"task": "strong"})["planner"]
    assert compiled_args.startup_timeout == run_stack.COMPILED_STARTUP_TIMEOUT_S > run_stack.STARTUP_TIMEOUT_S
    assert run_stack.parse_args(["--compiled-planner", "--startup-timeout", "30"]).startup_timeout == 30


def test_a_run_that_misses_the_target_fails():
    assert run_stack.outcome_failure({"measured_final_ee_error_m": 0.0007}, 0.02) is None
    assert "0.423 m" in run_stack.outcome_failure({"measured_final_ee_error_m": 0.423}, 0.02)
    assert run_stack.outcome_failure({"measured_final_ee_error_m": float("nan")}, 0.02)
    assert run_stack.outcome_failure({"ee_release_speed_mps": 4.4}, 0.02) is None  # fast: no threshold


def test_stop_group_escalates_to_sigkill_and_leaves_no_process(tmp_path):
    # A child that ignores SIGINT and SIGTERM, with a grandchild in its process group.
    code = ("import signal, subprocess, sys, time\n"
            "signal.signal(signal.SIGINT, signal.SIG_IGN); signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
            "subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])\n"
            "print('ready', flush=True); time.sleep(60)\n")
    env = dict(os.environ)
    child = _graph.start_child("stubborn", [sys.executable, "-c", code], env, tmp_path)
    polite = _graph.start_child(
        "polite", [sys.executable, "-c", "import time; print('ready', flush=True); time.sleep(60)"],
        env, tmp_path)
    deadline = time.monotonic() + 20
    while not all("ready" in c.log_path.read_text() for c in (child, polite)) and time.monotonic() < deadline:
        time.sleep(0.05)
    logs = {c.name: c.log_path.read_text() for c in (child, polite)}
    assert all("ready" in text for text in logs.values()), f"children not ready after 20 s: {logs}"
    pgid = child.pid
    _graph.stop_group([child, polite], sigint_grace_s=0.5, sigterm_grace_s=0.5)
    assert child.escalated == ["SIGTERM", "SIGKILL"] and child.proc.returncode == -signal.SIGKILL
    assert polite.escalated == [] and polite.proc.returncode == -signal.SIGINT  # uncaught KeyboardInterrupt
    deadline = time.monotonic() + 5.0  # the orphaned grandchild is reaped by init, not by us
    while time.monotonic() < deadline:
        out = subprocess.run(["ps", "-o", "stat=", "-g", str(pgid)], capture_output=True, text=True).stdout
        left = [st for st in out.split() if not st.startswith("Z")]
        if not left:
            break
        time.sleep(0.1)
    assert left == []


@pytest.mark.parametrize(("address", "flagged"), [("127.0.0.1", False), ("0.0.0.0", True)])
def test_socket_check_flags_sockets_outside_loopback(tmp_path, address, flagged):
    code = (f"import socket, time; s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); "
            f"s.bind(('{address}', 0)); print('ready', flush=True); time.sleep(30)")
    child = _graph.start_child("binder", [sys.executable, "-c", code], dict(os.environ), tmp_path)
    try:
        deadline = time.monotonic() + 20
        while "ready" not in child.log_path.read_text() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "ready" in child.log_path.read_text(), f"binder not ready after 20 s: {child.log_path.read_text()!r}"
        assert _graph.udp_socket_count([child.pid]) == 1
        bad = _graph.nonlocal_udp_sockets(_graph.group_pids([child.pid]))
        assert (len(bad) == 1) is flagged, bad
        with pytest.raises(run_stack.LoopbackViolation) if flagged else contextlib.nullcontext():
            run_stack.check_loopback([child.pid])
    finally:
        _graph.stop_group([child], sigint_grace_s=2.0)



def _params(argv: list[str]) -> dict[str, dict[str, str]]:
    """Each node's ``-p name:=value`` pairs; the rt host's scoped ones split by node."""
    args = run_stack.parse_args(argv)
    out: dict[str, dict[str, str]] = {}
    for name, cmd in run_stack.child_commands(args, run_stack.build_request(args, "r")).items():
        for a in cmd:
            if ":=" not in a:
                continue
            key, value = a.split(":=", 1)
            node, _, param = key.rpartition(":")
            node = {"sea_driver_sim": "driver", "tracker": "tracker", "": name}[node]
            out.setdefault(node, {})[param] = value
    return out


def test_child_commands_set_the_priorities_and_the_sim_clock_rate():
    params = _params
    rt = params(["--separate-loops"])  # real time, --rt-priority 10: driver loop 10, DDS threads 9, tracker 8
    assert rt["driver"]["clock_mode"] == "realtime" and rt["driver"]["realtime_priority"] == "10"
    assert rt["driver"]["dds_thread_priority"] == "9"
    assert rt["tracker"]["realtime_priority"] == "8" and rt["tracker"]["dds_thread_priority"] == "9"
    low = params(["--rt-priority", "1", "--separate-loops"])  # never below 1 once real-time is asked for
    assert low["driver"]["realtime_priority"] == "1" and low["tracker"]["realtime_priority"] == "1"
    assert "executor_priority" not in rt["driver"] and "clock_rate_hz" not in rt["driver"]
    assert rt["driver"]["substeps"] == "5"  # real time: a cheaper step leaves the command its slack
    assert params(["--substeps", "10"])["driver"]["substeps"] == "10"
    normal = params(["--rt-priority", "0", "--separate-loops"])
    assert normal["driver"]["realtime_priority"] == normal["tracker"]["realtime_priority"] == "0"
    assert normal["tracker"]["dds_thread_priority"] == "0"
    sim = params(["--sim-time"])
    assert sim["driver"]["clock_mode"] == "sim" and sim["driver"]["clock_rate_hz"] == "100.0"
    assert sim["tracker"]["use_sim_time"] == "true"
    # paced sim time in the rt host sleeps like real time: the same loop priority (the driver
    # drops it for lockstep and unpaced); the separate driver keeps normal scheduling
    assert sim["driver"]["realtime_priority"] == "10"
    assert "realtime_priority" not in params(["--sim-time", "--separate-loops"])["driver"]
    assert sim["driver"]["substeps"] == "5"  # simulated time too: 2x needs the cheaper step
    # the rt host (default): one loop thread at the priority, its Fast DDS threads one below (they
    # share the writers' locks with the loop's publishes)
    host = params([])
    assert host["driver"]["realtime_priority"] == "10" and host["driver"]["dds_thread_priority"] == "9"
    assert params(["--rt-priority", "0"])["driver"]["dds_thread_priority"] == "0"
    assert "realtime_priority" not in host["tracker"]
    # the designed delay and its compensation reach both nodes
    delayed = params(["--command-delay", "2", "--no-delay-compensation"])
    assert delayed["driver"]["command_delay_ticks"] == delayed["tracker"]["command_delay_ticks"] == "2"
    assert delayed["tracker"]["delay_compensation"] == "false"


def test_summary_prints_the_achieved_real_time_factor():
    base = {"task": "strong", "request_id": "r", "n_points": 3, "deadline_misses": {}}
    text = run_stack.format_summary({**base, "clock": "sim", "sim_speed_target": 2.0, "real_time_factor": 1.8532,
                                     "command_delay_mean_ticks": 1.21, "command_delay_max_ticks": 5})
    assert "simulated, paced at 2x: achieved real-time factor 1.85, command delay mean 1.2 / max 5 ticks" in text
    text = run_stack.format_summary({**base, "clock": "sim", "sim_speed_target": 0.0, "real_time_factor": 1.97})
    assert "unpaced (as fast as possible): achieved real-time factor 1.97" in text


def test_a_successful_run_removes_its_temporary_log_folder_with_everything_in_it(tmp_path):
    """With --bag the recorder's summary lands next to the nodes' logs; the folder still goes."""
    log_dir = tmp_path / "run_stack_x"
    log_dir.mkdir()
    for name in ("driver.log", "tracker.log", "record_summary.json"):
        (log_dir / name).write_text("x")
    run_stack.remove_temporary_log_dir(log_dir)
    assert not log_dir.exists()


def test_a_bag_that_stops_before_the_driver_lost_its_tail():
    """The recorder's counter checks compare reports inside the bag: a bag that ends early (the
    recorder stalled at the end of the run) shows no gap; run_stack compares the bag's last state
    with the driver's last diagnostics it saw itself."""
    bag = {"topics": {"/joint_states": {"count": 5000, "first_stamp_ns": 1_000_000_000,
                                        "last_stamp_ns": 5_999_000_000}}}
    assert run_stack.lost_tail(bag, {"stamp_s": 6.0}) == 0          # within the 50 ms slack
    assert run_stack.lost_tail(bag, {"stamp_s": 9.999}) == 4000      # 4 s of states after the bag's last
    assert run_stack.lost_tail(bag, None) == 0 and run_stack.lost_tail({"topics": {}}, {"stamp_s": 9.0}) == 0
