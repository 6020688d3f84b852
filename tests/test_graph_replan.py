"""Process level: ``run_stack.py --replan`` (issue 14, item 2) on the whole graph, real time.

The strong lift with re-planning: segments are published stamped at their splice, the tracker
splices some in (no jump in feedforward, the reference jump is the tracking error, mrad) and
drops and counts the ones that were ready only after their splice; the arm still ends at the
target and the summary carries the ``replan`` block.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from purpose_ros.localhost import child_env

pytestmark = pytest.mark.graph
REPO = Path(__file__).resolve().parents[1]
DOMAIN_ID = 91  # this file's own


def test_replan_run_splices_segments_and_accounts_for_every_ready_one(tmp_path: Path) -> None:
    summary_path = tmp_path / "summary.json"
    proc = subprocess.run([sys.executable, "scripts/run_stack.py", "--replan", "--domain-id", str(DOMAIN_ID),
                           "--summary-json", str(summary_path), "--log-dir", str(tmp_path / "logs")],
                          cwd=REPO, env=child_env(domain_id=DOMAIN_ID), capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads(summary_path.read_text())
    rp = s["replan"]
    planner = rp["planner"]
    assert planner["counters"]["published"] >= 1, planner
    assert rp["segments_published"] == planner["counters"]["published"]
    # every segment the tracker got ready was either spliced in, dropped late, or superseded by a
    # newer pending one: never more splices than ready-and-on-time segments
    ready = rp["latency_s"]["n"]
    assert ready >= 1
    assert rp["count"] + rp["dropped"] <= ready
    assert rp["count"] >= 1, rp
    # the first knot torque is the feedforward in force at the splice (sampled at the tick: 1e-5 Nm
    # seen; planning from an older segment than the one in force jumped 0.39 Nm); a full solve (the
    # real-time iteration's fallback) may move it within replan.U0_BAND_NM (0.5 Nm); a splice
    # between ticks (splice "time") is compared at the tick after it: up to 1 ms of torque rate more
    from purpose_planner.replan import U0_BAND_NM

    assert rp["max_splice_jump_ff_nm"] < U0_BAND_NM + 0.02
    assert rp["max_splice_jump_rad"] < 0.02    # the tracking error, predicted
    assert s["measured_final_ee_error_m"] < 0.01
