"""Command watchdog of the driver: no fresh command for ``timeout_s`` -> zero-torque mode.

Pure and clock-agnostic: feed it the time (s) of every accepted command and ask for the
torque to apply at time ``t_s`` (simulated time in sim mode, the tick time in real-time
mode, so it behaves the same in both). In zero-torque mode the SEAs render zero torque plus
joint damping (``-damping * qd``) so a released arm settles instead of swinging forever.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from sea_driver_sim.errors import InvalidConfig

TRACKING = "tracking"
ZERO_TORQUE = "zero_torque"


class Watchdog:
    """Decide between the latest command (tracking) and damped zero torque.

    Args:
        timeout_s: a command older than this (s) is stale (> 0).
        damping_nms_rad: joint damping rendered in zero-torque mode (Nm per rad/s, >= 0).

    Raises:
        InvalidConfig: timeout not > 0 or damping negative / non-finite.
    """

    def __init__(self, timeout_s: float, damping_nms_rad: float):
        if not (math.isfinite(timeout_s) and timeout_s > 0.0):
            raise InvalidConfig(f"watchdog_timeout_s must be > 0 s, got {timeout_s!r}")
        if not (math.isfinite(damping_nms_rad) and damping_nms_rad >= 0.0):
            raise InvalidConfig(f"zero_torque_damping_nms_rad must be >= 0, got {damping_nms_rad!r}")
        self.timeout_s = float(timeout_s)
        self.damping_nms_rad = float(damping_nms_rad)
        self.trips = 0
        self.reset()

    def reset(self) -> None:
        """Forget the last command: zero-torque mode until a fresh one arrives."""
        self._last_t_s: float | None = None
        self._tau_nm: list[float] = [0.0, 0.0, 0.0]
        self.mode = ZERO_TORQUE

    def feed(self, t_s: float, tau_nm: Sequence[float]) -> None:
        """Record an accepted (already validated) command received at time ``t_s``."""
        self._last_t_s = float(t_s)
        self._tau_nm = [float(v) for v in tau_nm]

    def command(self, t_s: float, qd_rad_s: Sequence[float]) -> list[float]:
        """The torque (3,) Nm to send to the SEAs at ``t_s``; updates ``mode`` and ``trips``."""
        # 1 ns slack: times are sums of 1 ms periods, so an age of exactly the timeout is fresh.
        fresh = self._last_t_s is not None and (t_s - self._last_t_s) <= self.timeout_s + 1e-9
        if fresh:
            self.mode = TRACKING
            return list(self._tau_nm)
        if self.mode == TRACKING:
            self.trips += 1
        self.mode = ZERO_TORQUE
        return [-self.damping_nms_rad * float(v) for v in qd_rad_s]
