"""Command watchdog of the driver: no fresh command for ``timeout_s`` -> the safe state.

Pure and clock-agnostic: feed it the time (s) of every accepted command and ask for the
torque to apply at time ``t_s`` (simulated time in sim mode, the tick time in real-time
mode, so it behaves the same in both). Modes (the ``mode`` attribute, reported in
``/sea/diagnostics``):

- ``tracking``: a command at most ``timeout_s`` old exists; it is applied as it is.
- ``hold`` (safe mode, the driver's default): the arm keeps its payload where it was,
  ``tau = g(q) + K_p (q_hold - q) - D qd`` with ``g`` the gravity torque of the one model
  (:class:`GravityTorque`: ``purpose_robot.model``'s CasADi ``gravity`` with the configured
  payload, injected as ``hold_torque``), ``q_hold`` the position measured when the hold began
  and modest gains. Leaving ``tracking`` it blends linearly from the last command to the hold
  law over ``blend_s``, so the torque does not step.
- ``zero_torque`` (safe mode on request): damped zero torque ``-D0 qd``; a released arm falls
  and settles instead of swinging forever.

Before the first command (and after :meth:`Watchdog.reset`) the watchdog is in its safe mode.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Callable, Sequence
from typing import Any

from sea_driver_sim.errors import InvalidConfig

TRACKING = "tracking"
HOLD = "hold"
ZERO_TORQUE = "zero_torque"
SAFE_MODES = (HOLD, ZERO_TORQUE)
MODES = (TRACKING, HOLD, ZERO_TORQUE)

# Defaults of the hold, per joint (the driver's parameters use them; docs/sea_driver_sim.md "Safe
# state" has the measurements). Joint damping rendered through the SEA torque loop (30 Hz DOB) goes
# unstable above about 35 Nm s/rad on joints 1-2 and 9 on the light joint 3 (a 50-60 Hz buzz); the
# defaults keep a margin of 1.4-1.8x (measured in every test pose, 4-6 kg).
HOLD_STIFFNESS_NM_RAD = (200.0, 200.0, 60.0)
HOLD_DAMPING_NMS_RAD = (25.0, 25.0, 5.0)
HOLD_BLEND_S = 0.02

HoldTorque = Callable[[Sequence[float]], Sequence[float]]


def check_safe_mode(safe_mode: object) -> str:
    """``safe_mode`` if it is one of :data:`SAFE_MODES`, else :class:`InvalidConfig`."""
    if not isinstance(safe_mode, str) or safe_mode not in SAFE_MODES:
        raise InvalidConfig(f"safe_mode must be one of {', '.join(repr(m) for m in SAFE_MODES)}, "
                            f"got {safe_mode!r}")
    return safe_mode


def _check_gain(name: str, value: float) -> float:
    if not (math.isfinite(value) and value >= 0.0):
        raise InvalidConfig(f"{name} must be finite and >= 0, got {value!r}")
    return float(value)


def _check_gains(name: str, value: float | Sequence[float], n_joints: int = 3) -> list[float]:
    """One gain for every joint, or one per joint (n_joints); each finite and >= 0."""
    vals = [value] * n_joints if isinstance(value, int | float) else list(value)
    if len(vals) == 1:
        vals = vals * n_joints
    if len(vals) != n_joints:
        raise InvalidConfig(f"{name} must be one number or {n_joints} (per joint), got {value!r}")
    try:
        return [_check_gain(name, float(v)) for v in vals]
    except (TypeError, ValueError) as exc:
        raise InvalidConfig(f"{name} must be numbers, got {value!r}") from exc


def robot_hold_gains(continuous_torque_nm: Sequence[float]) -> tuple[list[float], list[float]]:
    """Default hold gains of a robot other than the reference arm, per joint from its continuous
    torque u: K_p = u Nm/rad, D = 0.3 u Nm s/rad where u > 50 Nm and 0.1 u on lighter joints (the
    gains ``tests/test_sea_any_robot.py`` holds the 4-link arm and the Panda with; 0.3 u on the
    4-link arm's 36 Nm joints buzzed)."""
    u = [float(v) for v in continuous_torque_nm]
    return u, [(0.3 if v > 50.0 else 0.1) * v for v in u]


class GravityTorque:
    """g(q) (n,) Nm of the robot's model for the current payload: one CasADi call per use.

    The model's ``gravity(q, payload_kg)`` Function is evaluated through its preallocated
    buffer (``Function.buffer``: about 0.6 us a call instead of 25-40 us for a normal call
    with conversions). Not thread-safe (the driver calls it with its lock held).

    Args:
        payload_kg: the payload (kg), or a function returning the current one (the driver's
            payload changes with ``/sea/reset``); read at every call.
        robot: the arm (default the reference robot; ``purpose_robot.model``'s hand model); or
        dynamics: a model with a ``gravity(q, payload_kg)`` Function (a robot's URDF dynamics,
            ``RobotModel.dynamics()``), used instead.
    """

    def __init__(self, payload_kg: float | Callable[[], float], robot: Any = None, dynamics: Any = None):
        if dynamics is not None:
            self._fn = dynamics.gravity
        else:
            from purpose_robot.description import REFERENCE_ROBOT
            from purpose_robot.model import arm_model

            self._fn = arm_model(REFERENCE_ROBOT if robot is None else robot).gravity
        n = self.n_joints = int(self._fn.size1_in(0))
        self._payload = payload_kg if callable(payload_kg) else (lambda m=float(payload_kg): m)
        self._q = array("d", [0.0] * n)
        self._m = array("d", [0.0])
        self._g = array("d", [0.0] * n)
        buf, self._eval = self._fn.buffer()
        # (the stubs ask for a size argument; the SWIG binding takes it from the buffer itself)
        buf.set_arg(0, memoryview(self._q))  # type: ignore[call-arg]
        buf.set_arg(1, memoryview(self._m))  # type: ignore[call-arg]
        buf.set_res(0, memoryview(self._g))  # type: ignore[call-arg]
        self._buf = buf  # keeps the buffer alive

    def __call__(self, q_rad: Sequence[float]) -> list[float]:
        if self.n_joints == 3:
            self._q[0], self._q[1], self._q[2] = q_rad[0], q_rad[1], q_rad[2]
        else:
            self._q[:] = array("d", q_rad)
        self._m[0] = self._payload()
        self._eval()
        return list(self._g)


class Watchdog:
    """Decide between the latest command (tracking) and the safe mode (hold or zero torque).

    Args:
        timeout_s: a command older than this (s) is stale (> 0).
        damping_nms_rad: joint damping rendered in zero-torque mode (Nm per rad/s, >= 0).
        safe_mode: ``"hold"`` or ``"zero_torque"`` (default: zero torque, which needs no model).
        hold_torque: g(q) for the hold (e.g. :class:`GravityTorque`); required for ``"hold"``
            and called only while holding.
        hold_stiffness_nm_rad: K_p of the hold towards the position where it began (Nm/rad, >= 0;
            one value or one per joint).
        hold_damping_nms_rad: D of the hold (Nm per rad/s, >= 0; one value or one per joint).
        blend_s: leaving tracking, the hold torque is blended in linearly from the last command
            over this time (s, >= 0; 0: at once).

    Raises:
        InvalidConfig: timeout not > 0, a gain negative / non-finite, an unknown safe mode or
            ``"hold"`` without ``hold_torque``.
    """

    def __init__(self, timeout_s: float, damping_nms_rad: float, safe_mode: str = ZERO_TORQUE,
                 hold_torque: HoldTorque | None = None,
                 hold_stiffness_nm_rad: float | Sequence[float] = HOLD_STIFFNESS_NM_RAD,
                 hold_damping_nms_rad: float | Sequence[float] = HOLD_DAMPING_NMS_RAD,
                 blend_s: float = HOLD_BLEND_S, n_joints: int = 3):
        if not (math.isfinite(timeout_s) and timeout_s > 0.0):
            raise InvalidConfig(f"watchdog_timeout_s must be > 0 s, got {timeout_s!r}")
        self.timeout_s = float(timeout_s)
        self.damping_nms_rad = _check_gain("zero_torque_damping_nms_rad", damping_nms_rad)
        self.safe_mode = check_safe_mode(safe_mode)
        if self.safe_mode == HOLD and hold_torque is None:
            raise InvalidConfig("safe_mode 'hold' needs a gravity-torque function (hold_torque)")
        self.hold_torque = hold_torque
        self.n_joints = int(n_joints)
        self.hold_stiffness_nm_rad = _check_gains("hold_stiffness_nm_rad", hold_stiffness_nm_rad, self.n_joints)
        self.hold_damping_nms_rad = _check_gains("hold_damping_nms_rad", hold_damping_nms_rad, self.n_joints)
        self.blend_s = _check_gain("hold_blend_s", blend_s)
        self.trips = 0
        self.reset()

    def reset(self) -> None:
        """Forget the last command: safe mode (a hold re-captures its position) until a fresh one."""
        self._last_t_s: float | None = None
        self._tau_nm: list[float] = [0.0] * self.n_joints
        self.mode = self.safe_mode
        self.hold_q_rad: list[float] | None = None  # where the running hold holds (None: not holding)
        self._blend_from: list[float] | None = None  # the last command, blended out of the hold
        self._safe_since_s: float | None = None

    def feed(self, t_s: float, tau_nm: Sequence[float]) -> None:
        """Record an accepted (already validated) command received at time ``t_s``."""
        self._last_t_s = float(t_s)
        self._tau_nm = [float(v) for v in tau_nm]

    def command(self, t_s: float, qd_rad_s: Sequence[float],
                q_rad: Sequence[float] | None = None) -> list[float]:
        """The torque (n,) Nm to send to the SEAs at ``t_s``; updates ``mode`` and ``trips``.

        Args:
            t_s: now (s).
            qd_rad_s: measured joint velocities (n,).
            q_rad: measured joint positions (n,); required in hold mode.
        """
        # 1 ns slack: times are sums of 1 ms periods, so an age of exactly the timeout is fresh.
        fresh = self._last_t_s is not None and (t_s - self._last_t_s) <= self.timeout_s + 1e-9
        if fresh:
            self.mode = TRACKING
            self.hold_q_rad = None
            return list(self._tau_nm)
        if self.mode == TRACKING:
            self.trips += 1
            self._blend_from = list(self._tau_nm)
            self._safe_since_s = float(t_s)
        self.mode = self.safe_mode
        if self.safe_mode == ZERO_TORQUE:
            return [-self.damping_nms_rad * float(v) for v in qd_rad_s]
        return self._hold(t_s, qd_rad_s, q_rad)

    def _hold(self, t_s: float, qd: Sequence[float], q: Sequence[float] | None) -> list[float]:
        if q is None:
            raise ValueError("the hold needs the measured position q_rad")
        if self.hold_q_rad is None:
            self.hold_q_rad = [float(v) for v in q]
        assert self.hold_torque is not None
        g = self.hold_torque(q)
        kp, d, qh = self.hold_stiffness_nm_rad, self.hold_damping_nms_rad, self.hold_q_rad
        tau = [g[i] + kp[i] * (qh[i] - q[i]) - d[i] * qd[i] for i in range(self.n_joints)]
        src = self._blend_from
        if src is not None and self._safe_since_s is not None:
            a = 1.0 if self.blend_s <= 0.0 else (t_s - self._safe_since_s) / self.blend_s
            if a >= 1.0:
                self._blend_from = None
            else:
                a = max(a, 0.0)
                tau = [src[i] + a * (tau[i] - src[i]) for i in range(self.n_joints)]
        return tau
