"""Figures like the paper's: joint trajectories and the arm with its ellipses (Figs. 2, 3, 5-7),
and each joint's plan on the torque-speed plane inside its actuator envelope."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from purpose_planner.manipulability import fk_np, jacobian_np  # noqa: E402
from purpose_planner.plan import Plan  # noqa: E402
from purpose_robot.description import REFERENCE_ROBOT, Robot  # noqa: E402
from purpose_robot.envelope import link_torque_interval, motor_torque_limits, motor_torque_needed  # noqa: E402

VELOCITY_COLOUR = "tab:blue"
FORCE_COLOUR = "tab:red"
ELLIPSE_SCALE_M = 0.08          # drawn size of a unit-radius ellipse axis (m per (m/s) or per N/Nm)
ELLIPSE_MAX_AXIS_M = 0.35       # singular force ellipses are infinite: clip the drawing


def arm_points(q: np.ndarray, robot: Robot = REFERENCE_ROBOT) -> np.ndarray:
    """Joint and EE positions (n + 1, 2) of one configuration of a planar arm."""
    phi = np.cumsum(q)
    pts = [np.zeros(2)]
    for length, angle in zip(robot.lengths_m, phi, strict=True):
        pts.append(pts[-1] + length * np.array([np.sin(angle), -np.cos(angle)]))
    return np.array(pts)


def ellipse_outline(shape: np.ndarray, centre: np.ndarray, scale: float = ELLIPSE_SCALE_M,
                    max_axis: float = ELLIPSE_MAX_AXIS_M, n: int = 60) -> np.ndarray:
    """Outline (n, 2) of {centre + scale * A^(1/2) z : |z| = 1} for a 2x2 PSD shape matrix A."""
    evals, evecs = np.linalg.eigh(shape)
    radii = np.minimum(scale * np.sqrt(np.maximum(evals, 0.0)), max_axis)
    th = np.linspace(0, 2 * np.pi, n)
    circle = np.stack([np.cos(th), np.sin(th)])
    return (centre[:, None] + evecs @ (radii[:, None] * circle)).T


def style_workspace_axes(ax: Any, lim_m: float) -> None:
    """Square workspace axes of half-width ``lim_m`` (m), equal scale, light grid, labelled."""
    ax.set_xlim(-lim_m, lim_m)
    ax.set_ylim(-lim_m, lim_m)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def draw_arm(ax: Any, q: np.ndarray, robot: Robot = REFERENCE_ROBOT, alpha: float = 1.0,
             ellipses: bool = True, colour: Any = "k") -> None:
    """Draw the arm at q with its velocity (blue, J J') and force (red, (J J')^-1) ellipses."""
    pts = arm_points(q, robot)
    ax.plot(pts[:, 0], pts[:, 1], "-o", color=colour, alpha=alpha, lw=2, ms=3)
    if ellipses:
        J = jacobian_np(q[None, :], robot.lengths_m)[0]
        A = J @ J.T
        ax.plot(*ellipse_outline(A, pts[-1]).T, color=VELOCITY_COLOUR, alpha=alpha, lw=1)
        ax.plot(*ellipse_outline(np.linalg.inv(A + 1e-6 * np.eye(2)), pts[-1]).T,
                color=FORCE_COLOUR, alpha=alpha, lw=1)


def draw_envelope(ax: Any, plan: Plan, joint: int, robot: Any = REFERENCE_ROBOT,
                  measured: dict[str, np.ndarray] | None = None, margin: float | None = None) -> None:
    """Joint ``joint``'s plan on the torque-speed plane (x: motor speed qd + u'/k, joint side).

    Black: the drive's motor-torque limits (``purpose_robot.envelope.motor_torque_limits``, the
    simulator's). Grey: the link torques the envelope leaves at steady speed (motor rows less the
    gear friction, and the continuous torque); dashed: less the planner's margin. Coloured: the
    planned link torque u (the command) and, dotted, the motor torque it needs (u + rotor inertia
    x qdd + gear friction), which must stay inside the black lines. ``measured`` (``t_s``,
    ``qd_rad_s``, ``tau_nm`` (n, 3)): a run's measured speed and spring torque, drawn in red.
    """
    act = robot.actuators[joint]
    dense = plan.dense()
    w = dense["qd"][:, joint] + plan.torque_rate_many(dense["t"] + plan.t[0])[:, joint] / act.spring_stiffness_nm_rad
    u = dense["u"][:, joint]
    tau_m = motor_torque_needed(act, u, w, dense["qdd"][:, joint])
    span = 1.15 * max(float(robot.qd_max[joint]), float(np.abs(w).max()))
    ws = np.linspace(-span, span, 301)
    m_lo, m_hi = motor_torque_limits(act, ws)
    lo, hi = link_torque_interval(act, ws)
    ax.fill_between(ws, lo, hi, color="0.85", label="envelope (link torque, steady speed)")
    if margin:
        lo_m, hi_m = link_torque_interval(act, ws, margin_nm=margin * act.peak_torque_nm)
        ax.plot(ws, hi_m, "--", color="0.5", lw=0.8, label=f"less the planner's {100 * margin:g} % margin")
        ax.plot(ws, lo_m, "--", color="0.5", lw=0.8)
    ax.plot(ws, m_hi, "k-", lw=1.2, label="drive limit (motor torque)")
    ax.plot(ws, m_lo, "k-", lw=1.2)
    for x in (-robot.qd_max[joint], robot.qd_max[joint]):
        ax.axvline(x, color="0.4", ls=":", lw=0.8)
    colour = f"C{joint}"
    ax.plot(w, u, color=colour, lw=1.5, label="planned link torque u")
    ax.plot(w, tau_m, color=colour, ls=":", lw=1.2, label="motor torque it needs")
    if plan.release_index is not None:
        k = int(np.argmin(np.abs(dense["t"] - (plan.t[plan.release_index] - plan.t[0]))))
        ax.plot(w[k], u[k], "m*", ms=10, label="release")
    if measured is not None:
        ax.plot(measured["qd_rad_s"][:, joint], measured["tau_nm"][:, joint], color="tab:red", lw=0.8,
                alpha=0.7, label="measured spring torque")
    ax.set_xlim(-span, span)
    ax.set_ylim(-1.1 * act.peak_torque_nm, 1.1 * act.peak_torque_nm)
    ax.grid(alpha=0.3)
    many = len(robot.actuators) > 4   # narrow panels: the labels on two lines
    gap = "\n" if many else " "
    ax.set_xlabel(f"joint {joint + 1} motor speed{gap}(rad/s, joint side)", fontsize=8 if many else None)
    ax.set_ylabel("torque (Nm)")
    ax.set_title(f"joint {joint + 1}: peak {act.peak_torque_nm:g} Nm,{gap}no-load {act.no_load_speed_rad_s:g} rad/s, "
                 f"continuous {act.continuous_torque_nm:g} Nm", fontsize=6 if many else 8)


def plot_plan(plan: Plan, path: str | Path, robot: Any = REFERENCE_ROBOT, n_frames: int = 7,
              measured: dict[str, np.ndarray] | None = None, margin: float | None = None) -> Path:
    """Joint angles, speeds and torques against time, the arm at ``n_frames`` instants, and each
    joint's plan in its actuator envelope (:func:`draw_envelope`; ``measured`` and ``margin`` are
    passed on). Any number of joints; a spatial arm (``purpose_planner.arm.SpatialArm``): the arm,
    its EE path and its ellipsoids' shadows projected on the x-z and x-y planes."""
    from purpose_planner.arm import is_spatial, planner_robot

    robot = planner_robot(robot)
    n = robot.n_joints
    dense = plan.dense()
    t = dense["t"]
    fig = plt.figure(figsize=(13, 12))
    outer = fig.add_gridspec(2, 1, height_ratios=[3.0, 1.25], hspace=0.25)
    grid = outer[0].subgridspec(3, 2, width_ratios=[1.0, 1.15])
    labels = [f"q{i + 1}" for i in range(n)]
    ax_q = fig.add_subplot(grid[0, 0])
    ax_qd = fig.add_subplot(grid[1, 0], sharex=ax_q)
    ax_u = fig.add_subplot(grid[2, 0], sharex=ax_q)
    for i in range(n):
        ax_q.plot(t, dense["q"][:, i], label=labels[i])
        ax_qd.plot(t, dense["qd"][:, i], label=labels[i].replace("q", "qd"))
        ax_u.plot(t, dense["u"][:, i], label=f"u{i + 1}")
    for i, c in enumerate(f"C{j}" for j in range(n)):
        ax_qd.axhline(robot.qd_max[i], color=c, ls=":", lw=0.8)
        ax_qd.axhline(-robot.qd_max[i], color=c, ls=":", lw=0.8)
        ax_u.axhline(robot.u_max[i], color=c, ls=":", lw=0.8)
        ax_u.axhline(-robot.u_max[i], color=c, ls=":", lw=0.8)
    if plan.release_index is not None:
        t_r = plan.t[plan.release_index] - plan.t[0]
        for ax in (ax_q, ax_qd, ax_u):
            ax.axvline(t_r, color="m", lw=0.8, ls="--")
    ax_q.plot(plan.t, plan.q, "k.", ms=3)
    ax_q.set_ylabel("joint angle (rad)")
    ax_qd.set_ylabel("joint speed (rad/s)")
    ax_u.set_ylabel("torque (Nm)")
    ax_u.set_xlabel("time (s)")
    for ax in (ax_q, ax_qd, ax_u):
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8, ncol=3)
    m = plan.metrics
    ax_u.plot(plan.t, plan.u, "k.", ms=3)
    ax_q.set_title(
        f"{plan.task}: {plan.payload_kg:g} kg, {plan.duration_s:.2f} s, peak |u| "
        f"{np.round(m.get('peak_abs_torque_nm', [np.nan] * n), 1).tolist()} Nm, "
        f"RMS {m.get('rms_torque_nm', float('nan')):.1f} Nm", fontsize=9)

    if is_spatial(robot):
        _plot_spatial_paths(fig, grid, plan, dense, robot, n_frames)
    else:
        _plot_planar_arm(fig, grid, plan, dense, robot, n_frames)
    env_grid = outer[1].subgridspec(1, n, wspace=0.3)
    for j in range(n):
        ax_env = fig.add_subplot(env_grid[0, j])
        draw_envelope(ax_env, plan, j, robot, measured, margin)
        if j == 0:
            ax_env.legend(loc="lower left", fontsize=6)
    fig.subplots_adjust(left=0.06, right=0.98, top=0.96, bottom=0.05)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


PROJECTIONS = ((0, 2), (0, 1))  # a spatial arm's views: x-z (side) and x-y (top)
AXIS_NAMES = "xyz"


def frame_indices(n_points: int, n_frames: int) -> np.ndarray:
    """``n_frames`` evenly spread indices of a dense plan of ``n_points`` (first and last included)."""
    return np.linspace(0, n_points - 1, n_frames).round().astype(int)


def draw_spatial_arm(ax: Any, robot: Any, q: np.ndarray, axes: tuple[int, int], alpha: float = 1.0,
                     colour: Any = "k", ellipses: bool = True) -> np.ndarray:
    """A spatial arm at q projected on the plane of base axes ``axes`` (e.g. (0, 2): x-z): the
    stick figure from the base origin through the joint origins to the payload frame, and the
    shadows of its velocity (J J') and force ((J J')^-1) ellipsoids at the EE: the orthogonal
    projection of the ellipsoid {A^(1/2) z : |z| <= 1} on a plane is the ellipse of the 2 x 2
    block of A on those axes. Returns the (n + 2, 3) points drawn."""
    from purpose_planner.arm import chain_points, planner_model

    pts = np.vstack([np.zeros(3), chain_points(robot, q)])
    a, b = axes
    ax.plot(pts[:, a], pts[:, b], "-o", color=colour, alpha=alpha, lw=2, ms=3)
    if ellipses:
        J = np.asarray(planner_model(robot).jac(q))
        A = J @ J.T
        block = np.ix_([a, b], [a, b])
        centre = pts[-1, [a, b]]
        ax.plot(*ellipse_outline(A[block], centre).T, color=VELOCITY_COLOUR, alpha=alpha, lw=1)
        ax.plot(*ellipse_outline(np.linalg.inv(A + 1e-6 * np.eye(3))[block], centre).T,
                color=FORCE_COLOUR, alpha=alpha, lw=1)
    return pts


def _ee_path(robot: Any, q: np.ndarray) -> np.ndarray:
    from purpose_planner.arm import planner_model

    return np.asarray(planner_model(robot).fk.map(len(q))(q.T)).T


def _draw_spatial_view(ax: Any, plan: Plan, dense: dict[str, np.ndarray], robot: Any, axes: tuple[int, int],
                       n_frames: int) -> None:
    """One projection of a spatial plan: the arm at ``n_frames`` instants (light to dark) with its
    ellipsoids' shadows, the EE path, the target (strong / blend) or the release (fast)."""
    a, b = axes
    cmap = plt.get_cmap("viridis")
    idx = frame_indices(len(dense["t"]), n_frames)
    for f, i in enumerate(idx):
        pts = draw_spatial_arm(ax, robot, dense["q"][i], axes, alpha=0.35 + 0.65 * f / max(n_frames - 1, 1),
                               colour=cmap(f / max(n_frames - 1, 1)))
        ax.annotate(f"{f + 1}", pts[-1, [a, b]], fontsize=8, xytext=(4, 4), textcoords="offset points")
    ee = _ee_path(robot, dense["q"])
    ax.plot(ee[:, a], ee[:, b], "--", color="grey", lw=1, label="EE path")
    ax.plot([], [], color=VELOCITY_COLOUR, label="velocity ellipsoid (J J'), shadow")
    ax.plot([], [], color=FORCE_COLOUR, label="force ellipsoid ((J J')^-1), shadow")
    m = plan.metrics
    target = plan.request.get("target_m") if plan.task != "fast" else None
    if target is not None and len(target) == 3:
        ax.plot(target[a], target[b], "rx", ms=9, mew=2, label="target")
    if plan.task == "fast" and "release" in m:
        r = m["release"]
        p_r, v = np.array(r["position_m"]), np.array(r["velocity_mps"])
        ax.arrow(p_r[a], p_r[b], 0.05 * v[a], 0.05 * v[b], width=0.005, color="m",
                 label=f"release {r['speed_mps']:.2f} m/s, t = {r['time_s']:.2f} s")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.set_xlabel(f"{AXIS_NAMES[a]} (m)")
    ax.set_ylabel(f"{AXIS_NAMES[b]} (m)")


def _plot_spatial_paths(fig: Any, grid: Any, plan: Plan, dense: dict[str, np.ndarray], robot: Any,
                        n_frames: int) -> None:
    """A spatial arm's poses, EE path and ellipsoid shadows on x-z (top) and x-y (bottom)."""
    for row, axes in enumerate(PROJECTIONS):
        ax = fig.add_subplot(grid[slice(0, 2) if row == 0 else slice(2, 3), 1])
        _draw_spatial_view(ax, plan, dense, robot, axes, n_frames)
        ax.legend(loc="lower right", fontsize=7)
    fig.axes[-2].set_title(f"frames 1-{n_frames} (light to dark), projected on x-z and x-y (base frame)",
                           fontsize=9)


def plot_robot_path(plan: Plan, path: str | Path, robot: Any, n_frames: int = 6, title: str = "") -> Path:
    """The arm of a plan (the README's robot figures): a planar arm in its plane at ``n_frames``
    instants with its velocity and force ellipses and the EE path; a spatial arm in 3-D and
    projected on x-z and x-y, with its ellipsoids' shadows in the projections."""
    from purpose_planner.arm import is_spatial, planner_robot

    robot = planner_robot(robot)
    dense = plan.dense()
    if not is_spatial(robot):
        fig, ax = plt.subplots(figsize=(6.4, 6.4))
        _draw_planar_frames(ax, plan, dense, robot, n_frames)
        target = plan.request.get("target_m") if plan.task != "fast" else None
        if target is not None and len(target) == 2:
            ax.plot(target[0], target[1], "rx", ms=9, mew=2, label="target")
        ax.legend(loc="lower right", fontsize=7)
    else:
        fig = plt.figure(figsize=(15, 5.6))
        gs = fig.add_gridspec(1, 3, width_ratios=[1.1, 1.0, 1.0], wspace=0.25)
        ax3 = fig.add_subplot(gs[0, 0], projection="3d")
        cmap = plt.get_cmap("viridis")
        from purpose_planner.arm import chain_points

        drawn = []
        for f, i in enumerate(frame_indices(len(dense["t"]), n_frames)):
            pts = np.vstack([np.zeros(3), chain_points(robot, dense["q"][i])])
            c = cmap(f / max(n_frames - 1, 1))
            ax3.plot(pts[:, 0], pts[:, 1], pts[:, 2], "-o", color=c, lw=2, ms=3,
                     alpha=0.35 + 0.65 * f / max(n_frames - 1, 1))
            drawn.append(pts)
        ee = _ee_path(robot, dense["q"])
        ax3.plot(ee[:, 0], ee[:, 1], ee[:, 2], "--", color="grey", lw=1)
        target = plan.request.get("target_m") if plan.task != "fast" else None
        if target is not None and len(target) == 3:
            ax3.plot([target[0]], [target[1]], [target[2]], "rx", ms=9, mew=2)
        ax3.set_xlabel("x (m)")
        ax3.set_ylabel("y (m)")
        ax3.set_zlabel("z (m)")
        allp = np.vstack(drawn + [ee])
        centre = 0.5 * (allp.min(axis=0) + allp.max(axis=0))
        half = 0.5 * float(np.max(allp.max(axis=0) - allp.min(axis=0))) + 0.05
        for setter, c in zip((ax3.set_xlim, ax3.set_ylim, ax3.set_zlim), centre, strict=True):
            setter(c - half, c + half)
        ax3.set_box_aspect((1, 1, 1))   # equal scale on the three axes
        ax3.view_init(elev=15, azim=-60)
        ax3.set_title(f"3-D, frames 1-{n_frames} light to dark", fontsize=9)
        for k, axes in enumerate(PROJECTIONS):
            ax = fig.add_subplot(gs[0, 1 + k])
            _draw_spatial_view(ax, plan, dense, robot, axes, n_frames)
            ax.set_title(f"projected on {AXIS_NAMES[axes[0]]}-{AXIS_NAMES[axes[1]]}", fontsize=9)
            if k == 0:
                ax.legend(loc="lower left", fontsize=7)
    fig.suptitle(title or f"{plan.task}: {plan.payload_kg:g} kg, {plan.duration_s:.2f} s", fontsize=10)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return out


def _plot_planar_arm(fig: Any, grid: Any, plan: Plan, dense: dict[str, np.ndarray], robot: Robot,
                     n_frames: int) -> None:
    ax_arm = fig.add_subplot(grid[:, 1])
    _draw_planar_frames(ax_arm, plan, dense, robot, n_frames)
    ax_arm.legend(loc="lower right", fontsize=8)


def _draw_planar_frames(ax_arm: Any, plan: Plan, dense: dict[str, np.ndarray], robot: Robot, n_frames: int) -> None:
    """A planar arm at ``n_frames`` instants with its ellipses, the EE path and the release."""
    m = plan.metrics
    t = dense["t"]
    idx = frame_indices(len(t), n_frames)
    cmap = plt.get_cmap("viridis")
    for f, i in enumerate(idx):
        draw_arm(ax_arm, dense["q"][i], robot, alpha=0.35 + 0.65 * f / max(n_frames - 1, 1),
                 colour=cmap(f / max(n_frames - 1, 1)))
        pts = arm_points(dense["q"][i], robot)
        ax_arm.annotate(f"{f + 1}", pts[-1], fontsize=8, xytext=(4, 4), textcoords="offset points")
    ee = fk_np(dense["q"], robot.lengths_m)
    ax_arm.plot(ee[:, 0], ee[:, 1], "--", color="grey", lw=1, label="EE path")
    ax_arm.plot([], [], color=VELOCITY_COLOUR, label="velocity ellipse (J J')")
    ax_arm.plot([], [], color=FORCE_COLOUR, label="force ellipse ((J J')^-1)")
    if plan.task == "fast" and "release" in m:
        r = m["release"]
        p_r, v = np.array(r["position_m"]), np.array(r["velocity_mps"])
        ax_arm.arrow(p_r[0], p_r[1], 0.05 * v[0], 0.05 * v[1], width=0.005, color="m",
                     label=f"release {r['speed_mps']:.2f} m/s at {r['angle_deg']:.0f} deg, t = {r['time_s']:.2f} s "
                           f"(bound {m['release_speed_bound_mps']:.2f})")
    style_workspace_axes(ax_arm, robot.reach_m + 0.15)
    ax_arm.set_title(f"frames 1-{n_frames} (light to dark), ellipses at the EE", fontsize=9)
