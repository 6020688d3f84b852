"""End to end: ``scripts/run_stack.py --sim-time`` starts driver, tracker and planner as processes,
plans a task with the real planner, executes it on the simulated SEA arm (simulated time, the
driver paced by the wall clock) and exits 0 with every process gone; the Ctrl-C test runs the
deterministic ``--lockstep`` mode. Domain ids 52-56: no cross-talk with other tests."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
RUN_TIMEOUT_S = 420.0
TARGET_TOLERANCE_M = 0.02  # strong: the arm ends within 2 cm of the upright target
# fast (issue 13): the release within 3 % of the planned speed and 2 deg of the planned angle,
# the measured spring torque within 5 % (of the continuous torque) of the actuator envelope at
# every sample, braking included. Measured 4.79 m/s at 44.9 deg against the planned 4.76 at 45.
SPEED_TOLERANCE_REL = 0.03
DIRECTION_TOLERANCE_DEG = 2.0
ENVELOPE_TOLERANCE_PCT = 5.0


def _run(tmp_path: Path, domain_id: int, *args: str) -> tuple[int, dict, str]:
    summary = tmp_path / "summary.json"
    cmd = [sys.executable, str(REPO / "scripts" / "run_stack.py"), "--sim-time",
           "--domain-id", str(domain_id), "--summary-json", str(summary), "--log-dir", str(tmp_path / "logs"),
           *args]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    out = proc.stdout + proc.stderr
    data = json.loads(summary.read_text()) if summary.exists() else {}
    return proc.returncode, data, out


def _assert_no_process_left(summary: dict) -> None:
    deadline = time.monotonic() + 5.0
    for pid in summary["pids"].values():
        while time.monotonic() < deadline:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.1)
        else:
            pytest.fail(f"process {pid} still alive after run_stack exited")


RT_HOST = ("rt_host", "planner")  # the default: driver and tracker in one process
SEPARATE = ("driver", "tracker", "planner")  # --separate-loops


def _assert_clean_exit(rc: int, s: dict, out: str, *extra_children: str, layout: tuple[str, ...] = RT_HOST) -> None:
    """run_stack exited 0, every child exited 0 and no process is left."""
    assert rc == 0, out
    assert s["exit_codes"] == dict.fromkeys((*layout, *extra_children), 0), out
    _assert_no_process_left(s)


def _assert_at_target(s: dict, out: str) -> None:
    """The arm ended at the target, on the plan's schedule, tracking closely."""
    assert s["measured_final_ee_error_m"] < TARGET_TOLERANCE_M, out
    assert s["executed_duration_s"] == pytest.approx(s["planned_duration_s"], abs=0.05)
    assert s["rms_tracking_error_rad"] < 0.1


@pytest.mark.graph
def test_strong_task_end_to_end_reaches_the_target(tmp_path):
    rc, s, out = _run(tmp_path, 52, "--task", "strong", "--bag", str(tmp_path / "bag"), "--no-analyze")
    _assert_clean_exit(rc, s, out, "recorder")
    _assert_at_target(s, out)
    assert max(s["envelope_excess_max_pct"]) < ENVELOPE_TOLERANCE_PCT, out
    assert s["samples_in_execution"] > 0.9 * s["planned_duration_s"] * 1000  # 1 kHz states seen
    assert s["clock"] == "sim" and s["real_time_factor"] > 0.0 and "real-time factor" in out
    # torques measured on the SEA springs follow the plan's (peak within 30 %, joint 1)
    assert s["measured_peak_abs_torque_nm"][0] == pytest.approx(s["planned_peak_abs_torque_nm"][0], rel=0.3)
    assert "summary of strong" in out and "final EE error" in out
    assert (tmp_path / "bag" / "metadata.yaml").exists()  # the recorder finalised the bag
    topics = s["recorder"]["topics"]
    for name in ("/joint_states", "/sea/torque_command", "/sea/diagnostics", "/clock", "/tracker/status",
                 "/planner/status"):
        assert topics[name]["count"] > 0, name
    for name in ("/planner/request", "/planner/result", "/planner/trajectory"):  # one request, one plan
        assert topics[name]["count"] == 1, name


@pytest.mark.graph
def test_blend_task_end_to_end_reaches_the_target_with_separate_loops(tmp_path):
    rc, s, out = _run(tmp_path, 56, "--task", "blend", "--separate-loops")
    _assert_clean_exit(rc, s, out, layout=SEPARATE)
    _assert_at_target(s, out)
    assert "summary of blend" in out


@pytest.mark.graph
def test_fast_task_end_to_end_reaches_the_planned_speed(tmp_path):
    rc, s, out = _run(tmp_path, 53, "--task", "fast")
    _assert_clean_exit(rc, s, out)
    planned = s["planned_release"]
    assert planned["speed_mps"] > 2.0 and planned["angle_deg"] == pytest.approx(45.0, abs=0.5)  # a throw
    assert s["measured_release_speed_mps"] == pytest.approx(planned["speed_mps"], rel=SPEED_TOLERANCE_REL), out
    assert abs(s["measured_release_angle_deg"] - planned["angle_deg"]) < DIRECTION_TOLERANCE_DEG, out
    assert planned["speed_mps"] <= s["release_speed_bound_mps"]
    # then it brakes to rest: no crash into the hold, the torque stays inside the envelope
    assert s["measured_final_ee_speed_mps"] < 0.05 * planned["speed_mps"], out
    assert max(s["envelope_excess_max_pct"]) < ENVELOPE_TOLERANCE_PCT, out
    assert max(s["measured_peak_abs_torque_with_settling_nm"]) < 65.0, out
    assert "release" in out


@pytest.mark.graph
def test_bad_request_file_is_refused_before_anything_starts(tmp_path):
    bad = tmp_path / "req.json"
    bad.write_text('{"task": "strong", "grid": 5000}')
    rc, s, out = _run(tmp_path, 54, "--request", str(bad))
    assert rc == 2 and "$.grid" in out and s == {}
    assert "started" not in out


@pytest.mark.graph
def test_ctrl_c_during_execution_stops_everything_and_finalises_the_bag(tmp_path):
    import re
    import signal

    log = tmp_path / "out.txt"
    cmd = [sys.executable, str(REPO / "scripts" / "run_stack.py"), "--lockstep", "--domain-id", "55",
           "--task", "strong", "--bag", str(tmp_path / "bag"), "--log-dir", str(tmp_path / "logs")]
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=out, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + RUN_TIMEOUT_S
            while "executing t=" not in log.read_text():
                assert proc.poll() is None, log.read_text()
                assert time.monotonic() < deadline, "run_stack never started executing"
                time.sleep(0.2)
            proc.send_signal(signal.SIGINT)
            rc = proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
    text = log.read_text()
    assert rc == 130, text
    assert "interrupted" in text
    pids = {name: int(pid) for name, pid in re.findall(r"started (\w+) \(pid (\d+)\)", text)}
    assert set(pids) == {"rt_host", "planner", "recorder"}
    _assert_no_process_left({"pids": pids})
    assert "exit codes: rt_host 0, planner 0, recorder 0" in text  # all stopped by SIGINT
    assert (tmp_path / "bag" / "metadata.yaml").exists()
    assert "lockstep:=true" in text  # the deterministic mode started
