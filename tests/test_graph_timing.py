"""bench/bench_graph_timing.py's figures on synthetic timing records with known answers (the
bench itself runs the graph for 60 s and is not a test)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import bench_graph_timing as bgt  # noqa: E402


def _driver_record() -> dict[str, np.ndarray]:
    # 2000 ticks due at 1 ms from t = 100 s; ticks 500..504 never run (a stall, dropped); ticks
    # 800..802 run together 3 ms after 800's deadline (catching up: 3, 2, 1 ms late; 1 ms is
    # within the period, not a miss); tick 900 0.5 ms late
    k = np.array([i for i in range(2000) if not 500 <= i < 505])
    late = np.zeros(len(k))
    for i, v in ((800, 3e-3), (801, 2e-3), (802, 1e-3), (900, 0.5e-3)):
        late[k == i] = v
    t = 100.0 + 1e-3 * k + late
    delay = np.zeros(len(k), dtype=np.int32)
    delay[(k >= 1000) & (k < 1010)] = 1   # 10 ticks applied the command one tick late
    delay[(k >= 1500) & (k < 1503)] = 4   # 3 ticks four late
    delay[(k >= 1700) & (k < 1702)] = -1  # 2 ticks without a fresh command
    return {"t_s": t, "late_s": late, "delay_ticks": delay, "period_s": np.float64(1e-3)}


def test_driver_stats_count_every_kind_of_miss():
    d = bgt.driver_stats(_driver_record(), 100.0 - 0.5e-3, 102.0 - 0.5e-3)
    assert d["expected"] == 2000 and d["ticks"] == 1995
    assert d["never_run"] == 5 and d["late_ticks"] == 2 and d["loop_misses"] == 7
    assert (d["cmd_late_1"], d["cmd_late_more"], d["cmd_none"]) == (10, 3, 2)
    assert d["cmd_on_time"] == 1995 - 15
    # late or missing commands, never-run ticks, and the two ticks that started more than a
    # period late (their command reached the arm late in wall time)
    assert d["cmd_misses"] == 15 + 5 + 2
    # periods: 1 ms almost everywhere, the stall's 6 ms gap is the max
    assert abs(float(np.median(d["period_ms"])) - 1.0) < 1e-6
    assert abs(float(np.max(d["period_ms"])) - 6.0) < 1e-9


def test_driver_stats_cut_the_window():
    d = bgt.driver_stats(_driver_record(), 101.0 - 0.5e-3, 101.2 - 0.5e-3)  # ticks 1000..1199
    assert d["expected"] == 200 and d["ticks"] == 200
    assert d["cmd_late_1"] == 10 and d["cmd_misses"] == 10 and d["loop_misses"] == 0


def test_tracker_stats_periods_compute_and_skipped_stamps():
    stamps = np.array([k for k in range(1000) if k not in (10, 11, 500)], dtype=np.int64) * 1_000_000
    take = 50.0 + stamps * 1e-9 + 0.2e-3
    pub = take + 0.1e-3
    tr = bgt.tracker_stats({"take_s": take, "publish_s": pub, "stamp_ns": stamps}, 50.0, 51.0)
    assert tr["commands"] == 997 and tr["expected"] == 1000 and tr["skipped_stamps"] == 3
    assert np.allclose(tr["compute_ms"], 0.1) and abs(float(np.max(tr["period_ms"])) - 3.0) < 1e-6


def test_table_names_every_row():
    d = bgt.driver_stats(_driver_record(), 100.0 - 0.5e-3, 102.0 - 0.5e-3)
    stamps = np.arange(2000, dtype=np.int64) * 1_000_000
    tr = bgt.tracker_stats({"take_s": 100.0 + stamps * 1e-9, "publish_s": 100.0001 + stamps * 1e-9,
                            "stamp_ns": stamps}, 100.0, 102.0)
    info = {"window_s": 2.0, "priority": 10, "load_start": "1.0 1.0 1.0", "load_end": "1.1 1.0 1.0",
            "trajectory": "synthetic", "cpu_cores": {"rt_host": 0.4, "planner": 0.01}, "layout": "rt_host",
            "clock": "real time", "bag": False, "date": "2026-12-18 12:00"}
    text = bgt.format_table(d, tr, info)
    for row in ("driver loop", "tracker commands", "command deadline"):
        assert row in text
    assert "22 (1.10 %)" in text  # the command deadline misses of the record
    table = bgt.summary_table([{"info": info, "driver": d}])
    assert "| 1 | 2026-12-18 12:00 | rt_host | real time |" in table and "| 0.40 |" in table


def test_with_a_designed_delay_of_one_tick_a_one_tick_delay_is_on_time():
    rec = _driver_record()
    rec["delay_ticks"] = np.where(rec["delay_ticks"] >= 0, rec["delay_ticks"] + 1, -1).astype(np.int32)
    rec["command_delay_ticks"] = np.int32(1)
    d = bgt.driver_stats(rec, 100.0 - 0.5e-3, 102.0 - 0.5e-3)
    assert d["designed_delay"] == 1 and d["cmd_on_time"] == 1995 - 15
    assert (d["cmd_late_1"], d["cmd_late_more"], d["cmd_none"]) == (10, 3, 2)


def test_the_table_says_the_scheduling_the_driver_logged(tmp_path):
    (tmp_path / "rt_host.log").write_text(
        "[INFO] [1.0] [tracker]: tracker: payload 6.0 kg\n"
        "[WARN] [1.1] [sea_driver_sim]: sim loop: SCHED_FIFO 10 refused ([Errno 1] not permitted); normal scheduling\n")
    assert bgt.applied_scheduling(tmp_path) == "SCHED_FIFO 10 refused ([Errno 1] not permitted); normal scheduling"
    assert bgt.applied_scheduling(tmp_path / "nowhere") is None


def test_a_late_start_is_told_apart_from_an_overrun_before_it():
    # every tick works 0.2 ms; tick 800 starts 3 ms late after a tick that ended in time (the loop
    # woke late), tick 801 2 ms late because tick 800 was still working at 801's due time
    rec = _driver_record()
    rec["end_s"] = rec["t_s"] + 0.2e-3
    d = bgt.driver_stats(rec, 100.0 - 0.5e-3, 102.0 - 0.5e-3)
    assert d["late_ticks"] == 2
    assert (d["late_after_sleep"], d["late_after_overrun"]) == (1, 1)
    assert np.allclose(d["work_ms"], 0.2)
    rec["end_s"][rec["t_s"] > 100.7985] += 5e-3  # tick 799 and later overran by 5 ms
    d = bgt.driver_stats(rec, 100.0 - 0.5e-3, 102.0 - 0.5e-3)
    assert (d["late_after_sleep"], d["late_after_overrun"]) == (0, 2)
