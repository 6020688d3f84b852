"""The ``/sea/diagnostics`` report (schema ``msgs_json/sea_diagnostics.schema.json``), ROS-free."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from purpose_robot.description import JOINT_NAMES
from sea_driver_sim.sim import Measurement

COUNTER_NAMES = ("steps", "commands_accepted", "commands_rejected", "resets", "resets_rejected",
                 "watchdog_trips", "deadline_misses", "lockstep_timeouts", "saturated_steps")


def diagnostics(m: Measurement, *, stamp_s: float, mode: str, clock_mode: str, lockstep: bool,
                payload_kg: float, counters: Mapping[str, int], last_rejection: str | None) -> dict[str, Any]:
    """One diagnostics report as a JSON-ready dict (plain floats, bools and ints)."""
    return {
        "stamp_s": float(stamp_s),
        "sim_time_s": float(m.t_s),
        "mode": mode,
        "clock_mode": clock_mode,
        "lockstep": bool(lockstep),
        "payload_kg": float(payload_kg),
        "joint_names": list(JOINT_NAMES),
        "motor_q_rad": m.motor_q_rad.tolist(),
        "deflection_rad": m.deflection_rad.tolist(),
        "tau_measured_nm": m.tau_nm.tolist(),
        "tau_ref_nm": m.tau_ref_nm.tolist(),
        "motor_torque_nm": m.motor_torque_nm.tolist(),
        "dob_estimate_nm": m.dob_estimate_nm.tolist(),
        "saturated": [bool(v) for v in m.saturated],
        "soft_limit_active": [bool(v) for v in m.soft_limit_active],
        "ee_m": m.ee_m.tolist(),
        "ee_mps": m.ee_mps.tolist(),
        "counters": {k: int(counters[k]) for k in COUNTER_NAMES},
        "last_rejection": last_rejection,
    }
