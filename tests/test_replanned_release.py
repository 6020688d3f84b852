"""A re-planned throw's release is measured where the segment in force releases (the summary's
``measured_replanned_release_*``): its release moves with the re-planned durations, and measured
at the first plan's release time the arm has already turned (issue 14, the fast task)."""

from __future__ import annotations

import numpy as np

from purpose_tools.stack import replanned_release


def _turning_arm(t0_s: float, omega: float = 1.0) -> dict[str, np.ndarray]:
    """Joint 1 turning at ``omega`` rad/s from the execution's start, the others straight: the EE
    velocity points at q1 (deg) from +x."""
    t = t0_s + np.arange(0, 2000) * 1e-3
    q = np.zeros((t.size, 3))
    q[:, 0] = omega * (t - t0_s)
    qd = np.zeros_like(q)
    qd[:, 0] = omega
    return {"t_s": t, "q": q, "qd": qd}


def test_the_release_of_the_segment_in_force_is_measured_at_its_time() -> None:
    t0 = 100.0                      # the execution's start on the states' clock (the first plan's)
    joints = _turning_arm(t0)
    planner = {"first_start_s": t0, "segment_releases_s": [[t0 + 0.30, t0 + 0.80], [t0 + 0.52, t0 + 0.785]]}
    # the tracker follows the segment spliced at 0.52 s: its release at 0.785 s
    tracker = {"stamp_s": t0 + 1.5, "trajectory": {"t_s": 1.5 - 0.52, "duration_s": 1.2, "id": 3, "progress": 1.0}}
    got = replanned_release(planner, tracker, joints, t0)
    assert abs(got["replanned_release_time_s"] - 0.785) < 1e-9
    assert abs(got["measured_replanned_release_angle_deg"] - np.degrees(0.785)) < 0.1
    assert abs(got["measured_replanned_release_speed_mps"] - 0.86) < 1e-6   # L omega
    # the first plan in force (no splice matches), or nothing published: no re-planned release
    tracker["trajectory"]["t_s"] = 1.5
    assert replanned_release(planner, tracker, joints, t0) == {}
    assert replanned_release({"first_start_s": t0}, tracker, joints, t0) == {}
    assert replanned_release(planner, None, joints, t0) == {}
