"""Process level: issue 14's scenarios (``run_stack.py --scenario``) on the whole graph.

- moving-target, open loop against ``--replan``: 1.0 s into the lift the target moves to
  (0.10, 0.80). Open loop (plan once + TV-LQR) ends where it was planned to, 0.117 m from the new
  target, and run_stack exits 1; with re-planning a segment to the new target is spliced in and
  the arm ends at rest within 5 mm of it. The re-planning run is paced at 0.2x real time in
  simulated time: the splice is 0.8 s of the driver's clock after the state it is planned from,
  and on this shared 2-core machine a re-solve inside the graph takes 1.5-2.8 s of wall time under
  load (bench/bench_replan.py, docs/replanning.md); at 0.2x it fits, which is what this test is
  about (the speed is the bench's business).
- push, open loop (simulated time paced at real time): 30 N along +x for 0.2 s at 1.5 s
  reaches the simulated arm at its time, the estimator sees it, the arm is deflected and comes
  back to the plan; the summary carries the push's figures.
- pull planned for from the start (``--scenario pull --force 20 0``, open loop, simulated time
  paced at real time): the first request carries the 20 N, the tracker's fit of the plan is 20 N,
  the pull (due at the start) is on the simulated arm within 0.2 s of it, and without re-planning
  the arm ends at the target (0.006-0.03 mm measured; 47 mm when the first plan is gravity-only,
  docs/replanning.md). The test took 18.5 s at load 2.3 and 130 s at load 4-11 (one run_stack like
  it 17.5 s at load 1, 31-37 s at load 3-4; 19.1 s at load 2.9 on 2026-12-24 05:40 UTC).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from purpose_ros.localhost import child_env

pytestmark = pytest.mark.graph
REPO = Path(__file__).resolve().parents[1]
DOMAIN_ID = 32  # this file's own
PULL_DOMAIN_ID = 203  # the informed pull's (this file's too)


def run_scenario(tmp_path: Path, name: str, *extra: str, domain_id: int = DOMAIN_ID) -> tuple[int, dict[str, Any], str]:
    stem = tmp_path / name.replace("-", "_")
    cmd = [sys.executable, "scripts/run_stack.py", "--scenario", name, "--domain-id", str(domain_id),
           "--summary-json", f"{stem}.json", "--scenario-data", f"{stem}.npz", "--log-dir", f"{stem}_logs", *extra]
    proc = subprocess.run(cmd, cwd=REPO, env=child_env(domain_id=domain_id), capture_output=True, text=True,
                          timeout=400)
    summary_path = Path(f"{stem}.json")
    assert summary_path.exists(), proc.stderr[-3000:]
    return proc.returncode, json.loads(summary_path.read_text()), proc.stderr


def test_moving_target_re_planned_ends_at_the_new_target_open_loop_does_not(tmp_path: Path) -> None:
    code, s, err = run_scenario(tmp_path / "open", "moving-target", "--sim-time")
    assert s["scenario"] == "moving-target" and s["replan"]["enabled"] is False
    assert s["final_target_m"] == [0.10, 0.80]
    (ev,) = s["scenario_figures"]["events"]
    assert ev["topic"] == "/planner/target" and abs(ev["sent_at_s"] - 1.0) < 0.05
    # open loop: the arm still goes where it was planned to (0, 0.86), 0.117 m from the new target
    assert s["measured_final_ee_error_m"] < 0.005
    assert s["final_ee_error_m"] > 0.1
    assert code == 1 and "from the target" in err        # the task failed, and run_stack says so
    assert s["replan"]["count"] == 0 and s["replan"]["segments_published"] == 0

    (tmp_path / "replan").mkdir()
    code, s, err = run_scenario(tmp_path / "replan", "moving-target", "--replan", "--sim-time", "--sim-speed", "0.2")
    assert code == 0, err[-3000:]
    rp = s["replan"]
    assert rp["enabled"] is True and rp["count"] >= 1
    for key in ("count", "rate_hz", "latency_s", "dropped", "max_splice_jump_rad"):
        assert key in rp
    assert set(rp["latency_s"]) >= {"p50", "p99"}
    # a segment planned after the move took over, and the arm ended at rest at the new target
    spliced = s["scenario_figures"]["segments_spliced_at_s"]
    assert any(t > 1.0 + 0.8 for t in spliced), spliced       # planned from a state after the move
    assert s["final_ee_error_m"] < 0.005, s["measured_final_ee_position_m"]
    data = np.load(tmp_path / "replan" / "moving_target.npz")
    assert np.abs(data["qd"][-50:]).max() < 0.01                # at rest
    assert s["envelope_excess_max_nm"] == [0.0, 0.0, 0.0]
    assert "deadline_misses" in s and "driver.late_commands" in s["deadline_misses"]


def test_a_push_is_applied_at_its_time_estimated_and_recovered_from(tmp_path: Path) -> None:
    code, s, err = run_scenario(tmp_path, "push", "--sim-time", "--sim-speed", "1")
    assert code == 0, err[-3000:]
    fig = s["scenario_figures"]
    (ev,) = fig["events"]
    assert ev["kind"] == "push" and ev["values"] == [30.0, 0.0, 0.2]
    # reached the simulated arm at its time: sent on the driver's clock extrapolated from the last
    # status, applied at the driver's next step after its executor took it (diagnostics: 10 ms grid)
    assert abs(ev["sent_at_s"] - 1.5) < 0.01 and abs(ev["applied_at_s"] - 1.5) < 0.05, ev
    data = np.load(tmp_path / "push.npz")
    # the estimator saw it: fx near 30 N inside the push window, near 0 well before it
    t, fx = data["est_t_s"], data["est_force_n"][:, 0]
    in_push = (t > ev["applied_at_s"] + 0.08) & (t < ev["applied_at_s"] + 0.2)
    assert in_push.any() and np.median(fx[in_push]) > 20.0, fx[in_push]
    assert np.abs(fx[(t > 0.5) & (t < 1.3)]).max() < 5.0
    pm = fig["push"]
    assert pm["max_deviation_m"] > 0.005                      # a real deflection of the EE
    assert 1.5 <= pm["max_deviation_at_s"] < 2.5
    assert pm["time_back_within_s"] is not None and pm["time_back_within_s"] < 2.0
    assert s["final_ee_error_m"] < 0.005
    assert set(fig["limit_excursions"]) >= {"range_samples", "speed_samples", "envelope_samples"}
    assert len(fig["peak_abs_torque_nm"]) == 3


def test_a_pull_planned_for_from_the_start_ends_at_the_target_without_re_planning(tmp_path: Path) -> None:
    code, s, err = run_scenario(tmp_path, "pull", "--force", "20", "0", "--sim-time", "--sim-speed", "1",
                                "--settle", "0.5", domain_id=PULL_DOMAIN_ID)
    assert code == 0, err[-3000:]
    assert '"external_force_n": [20.0, 0.0]' in err            # the request as sent
    assert s["external_force_n"] == [20.0, 0.0]
    fx, fy = s["planned_external_force_n"]                      # as the tracker reads it off the plan
    assert abs(fx - 20.0) < 0.5 and abs(fy) < 0.5
    assert s["replan"]["enabled"] is False and s["replan"]["segments_published"] == 0
    # due at the start: sent when run_stack's scenario thread took the first executing status from
    # its own reader, applied at the driver's next step (diagnostics: 10 ms grid). Measured 16-36 ms
    # at load 5-6 (before: 30-393 ms, and 1.75 s at load 11, while the arm lifted without it;
    # docs/replanning.md, "Events on time")
    (ev,) = s["scenario_figures"]["events"]
    assert ev["kind"] == "wrench" and ev["applied_at_s"] is not None and ev["applied_at_s"] < 0.2, ev
    # the pull was on the arm at the end
    est = np.load(tmp_path / "pull.npz")["est_force_n"]
    assert np.allclose(est[-10:].mean(axis=0), [20.0, 0.0], atol=1.5), est[-10:]
    # a gravity-only first plan ends 47 mm off (docs/replanning.md); planned for the pull: at the target
    assert s["final_ee_error_m"] < 0.002, s["measured_final_ee_position_m"]
    assert s["envelope_excess_max_nm"] == [0.0, 0.0, 0.0]
