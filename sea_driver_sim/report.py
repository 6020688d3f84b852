"""The ``/sea/diagnostics`` report (schema ``msgs_json/sea_diagnostics.schema.json``), ROS-free."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

import msgs_json
from purpose_robot.description import JOINT_NAMES
from sea_driver_sim.sim import Measurement

COUNTER_NAMES = ("steps", "commands_accepted", "commands_rejected", "resets", "resets_rejected",
                 "watchdog_trips", "deadline_misses", "lockstep_timeouts", "saturated_steps")
# Timing counters (all integers):
#   commanded_steps: steps that applied a fresh command (watchdog "tracking");
#   command_delay_ticks_sum / _max: over those steps, ticks between the state a command answered
#     and the state it was applied to (the designed command_delay_ticks when on time; mean = sum /
#     commanded_steps);
#   late_commands: commanded steps whose command was older than the designed delay;
#   abstentions: "no command" answers taken (the tracker idle or in fault);
#   loop_wall_time_ms: wall time since the stepping loop started (ms);
#   real_time_factor_permille: simulated / wall time over the last second, x 1000.
TIMING_COUNTER_NAMES = ("commanded_steps", "command_delay_ticks_sum", "command_delay_ticks_max",
                        "late_commands", "abstentions", "loop_wall_time_ms", "real_time_factor_permille")
# The simulated world's inputs: /sim/external_wrench and /sim/external_push messages applied or
# refused (external_forces*), /sim/payload messages applied or refused (payload_changes*).
SIM_INPUT_COUNTER_NAMES = ("external_forces", "external_forces_rejected", "payload_changes",
                           "payload_changes_rejected")
ALL_COUNTER_NAMES = COUNTER_NAMES + TIMING_COUNTER_NAMES + SIM_INPUT_COUNTER_NAMES


def _schema_counters() -> tuple[str, ...]:
    """The counters the message schema admits (``additionalProperties: false``): the timing ones
    are reported once ``msgs_json/sea_diagnostics.schema.json`` declares them."""
    schema = json.loads((msgs_json.SCHEMA_DIR / "sea_diagnostics.schema.json").read_text())
    declared = set(schema["properties"]["counters"].get("properties", {}))
    return COUNTER_NAMES + tuple(n for n in TIMING_COUNTER_NAMES + SIM_INPUT_COUNTER_NAMES if n in declared)


REPORTED_COUNTER_NAMES = _schema_counters()


def diagnostics(m: Measurement, *, stamp_s: float, mode: str, clock_mode: str, lockstep: bool,
                payload_kg: float, counters: Mapping[str, int], last_rejection: str | None,
                external_force_n: tuple[float, ...] | None = None,
                joint_names: Sequence[str] = JOINT_NAMES) -> dict[str, Any]:
    """One diagnostics report as a JSON-ready dict (plain floats, bools and ints).

    ``external_force_n``: the simulated external force on the end effector the next step applies
    (world frame, N), reported when given."""
    out: dict[str, Any] = {
        "stamp_s": float(stamp_s),
        "sim_time_s": float(m.t_s),
        "mode": mode,
        "clock_mode": clock_mode,
        "lockstep": bool(lockstep),
        "payload_kg": float(payload_kg),
        "joint_names": list(joint_names),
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
        "counters": {k: int(counters[k]) for k in REPORTED_COUNTER_NAMES if k in counters},
        "last_rejection": last_rejection,
    }
    if external_force_n is not None:
        out["external_force_n"] = [float(v) for v in external_force_n]
    return out
