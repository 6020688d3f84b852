"""Process test of the fault matrix (``bench/bench_faults.py``, issue 11 item 6): three cells.

* SIGKILL of rt_host mid-execution: run_stack exits 1 naming rt_host, no process is left, and the
  bag is readable and holds every 1 kHz state up to the fault;
* SIGSTOP (2 s) of the planner while it plans: no crash: the plan arrives late (after the SIGCONT)
  and the run ends normally, or run_stack stops with a clear timeout; no process left;
* SIGKILL of the recorder mid-execution: run_stack exits non-zero naming the recorder, and
  ``scripts/bag_recover.py`` makes the bag readable up to the fault.

Each cell is a real ``run_stack.py --sim-time --bag`` run (strong task), about 30-40 s. Domain
ids 86, 87 (the fault matrix's 85-89) and 103 (88 is test_graph_estimation's).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

REPO = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.graph


def _bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_faults", REPO / "bench" / "bench_faults.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_faults"] = mod  # dataclasses resolve their module
    spec.loader.exec_module(mod)
    return mod


bf = _bench()


def _run(tmp_path: Path, process: str, fault: str, phase: str, domain_id: int) -> Any:
    r = bf.run_cell(bf.Cell(process, fault, phase), tmp_path, domain_id, timeout_s=180.0)
    table = bf.format_table([r], "")
    assert r.reached, f"the {phase} phase was never reached:\n{table}\n" + (Path(r.out_dir) / "stderr.txt").read_text()
    assert not r.timed_out, table
    assert r.left == [], f"processes left after run_stack exited: {r.left}\n{table}"
    return r


def test_sigkill_rt_host_mid_execution(tmp_path: Path) -> None:
    r = _run(tmp_path, "rt_host", "kill", "execution", 86)
    table = bf.format_table([r], "")
    assert r.exit_code == 1, table
    assert "rt_host" in r.error_line and "died" in r.error_line, table
    assert r.detection_kind == "line" and "rt_host" in r.detection_line, table
    assert r.detection_s is not None and r.detection_s < r.exit_after_s, table
    assert "rt_host -9" in r.child_exit_codes, table
    b = r.bag
    assert b.readable and not b.recovered, table  # the recorder lived: it closed the bag itself
    assert b.complete and b.gaps_before_fault == 0 and b.states_before_fault > 1000, table


def test_sigstop_planner_during_planning(tmp_path: Path) -> None:
    r = _run(tmp_path, "planner", "stop", "planning", 87)
    table = bf.format_table([r], "")
    assert not r.tracebacks, f"a traceback in {r.tracebacks}\n{table}"
    if r.exit_code == 0:  # the plan came late: only after the planner was continued
        assert r.plan_ok_after_s is not None and r.plan_ok_after_s >= bf.STOP_S, table
        assert "planner 0" in r.child_exit_codes, table
    else:
        assert r.exit_code == 1 and "timed out" in r.error_line, table
    assert r.bag.readable and r.bag.complete, table


def test_sigkill_recorder_mid_execution(tmp_path: Path) -> None:
    r = _run(tmp_path, "recorder", "kill", "execution", 103)  # (88 is test_graph_estimation's)
    table = bf.format_table([r], "")
    assert r.exit_code not in (0, None), table
    assert "recorder" in r.error_line, table
    assert "recorder -9" in r.child_exit_codes, table
    b = r.bag
    assert b.recovered and b.readable, table  # killed: no metadata.yaml until bag_recover.py
    assert b.complete and b.states_before_fault > 1000, table
