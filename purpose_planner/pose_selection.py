"""Kinematic pose selection with velocity and force ellipses (seed section II-A, Figs. 2-3).

The paper's motivating example, before any dynamics: a discrete workspace path is given; the
joint space is grid-sampled and mapped to the workspace by eq. (1); the k = 50 samples nearest
each waypoint are its candidate poses, and among them

* the **strong** pose maximises the force-ellipse radius beta along gravity (0, -1) (eq. 3),
* the **fast** pose maximises the velocity-ellipse radius alpha along the motion direction,
  the unit vector from the waypoint to the next one (the last waypoint keeps the previous
  direction) (eq. 2),
* the **balanced** pose (our addition, the paper only says a balanced trajectory "would fall
  between these two extremes") maximises alpha_bar * beta_bar, both radii divided by their
  maximum over the same candidates, i.e. eq. (8)'s relative radii taken literally over the
  candidate set; the product is the geometric mean of the two, so neither may be near zero.

Each frame is then treated as quasi-static (Fig. 3):

* holding torque: the EE must push the payload up with f = (0, m g), so tau = J' f. With the
  arm's own weight added this is the gravity vector g(q) of eq. (4) at payload m
  (``purpose_robot.model``); both are reported, ``tau_payload_nm`` and ``tau_total_nm``.
  (The force the payload exerts on the arm is (0, -m g); the holding torque is its negative.)
* speed potential: the largest EE speed along the motion direction v that the joint speed
  caps allow, sum_i |v . J_i| qd_max_i (``robot-model.md``): each joint runs at its cap with the
  sign that helps; "mapping the joint velocity limit to workspace by J and projecting onto the
  motion direction", the box of joint speeds mapped by J (a zonotope) projected onto v.

Since the payload's holding torque is |tau_payload| = m g / beta_gravity exactly, the strong
poses minimise it among the candidates at every waypoint; the speed potential is not alpha
(alpha is the 2-norm ball, the caps are a box), so "fast has the higher speed potential" is a
measured, not a built-in, result.

Pure numpy (plus the CasADi model for g(q)); plots with matplotlib's Agg backend.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from purpose_planner.errors import PlanningError
from purpose_planner.manipulability import alpha_np, beta_np, fk_np, jacobian_np
from purpose_planner.workspace import K_NEIGHBOURS, WorkspaceSamples, sample_joint_space
from purpose_robot.description import GRAVITY_MPS2, REFERENCE_ROBOT, TASK_PAYLOAD_KG, Robot

# The example of Fig. 2: "we assume there is a 6 kg payload attached to EE" (sec. II-A).
EXAMPLE_PAYLOAD_KG = TASK_PAYLOAD_KG["strong"]
# Force direction of the strong poses: gravity (unit, workspace frame).
GRAVITY_DIRECTION = np.array([0.0, -1.0])
# The example path: an elliptic arc in front of the base, from low front to high front,
# x = a cos(theta), y = b sin(theta); well inside the 0.86 m reach (at most 0.70 m from the base).
EXAMPLE_PATH_SEMI_AXES_M = (0.40, 0.75)
EXAMPLE_PATH_THETA_RAD = (np.deg2rad(-60.0), np.deg2rad(65.0))
EXAMPLE_N_WAYPOINTS = 18
# Waypoint whose two candidate poses are drawn in Fig. 2 (left).
EXAMPLE_CANDIDATE_WAYPOINT = 5


class PoseSelectionError(PlanningError, ValueError):
    """The workspace path is malformed (too short, not finite, repeated or unreachable points)."""

    status = "invalid_path"


@dataclass(frozen=True)
class PoseSelection:
    """Candidate and chosen poses along a workspace path of n waypoints.

    Attributes:
        waypoints_m: (n, 2) EE path, m.
        directions: (n, 2) unit motion directions (to the next waypoint; the last repeats).
        neighbour_idx: (n, k) indices into the workspace samples of each waypoint's candidates.
        neighbour_radius_m: (n,) distance from the waypoint to its k-th nearest sample, m.
        strong_q_rad: (n, 3) poses with the largest beta along gravity.
        fast_q_rad: (n, 3) poses with the largest alpha along the motion direction.
        balanced_q_rad: (n, 3) poses with the largest alpha_bar * beta_bar (module docstring).
        strong_idx, fast_idx, balanced_idx: (n,) the chosen sample indices.
    """

    waypoints_m: np.ndarray
    directions: np.ndarray
    neighbour_idx: np.ndarray
    neighbour_radius_m: np.ndarray
    strong_idx: np.ndarray
    fast_idx: np.ndarray
    balanced_idx: np.ndarray
    strong_q_rad: np.ndarray
    fast_q_rad: np.ndarray
    balanced_q_rad: np.ndarray


@dataclass(frozen=True)
class FrameMetrics:
    """Quasi-static metrics of one pose sequence, one row per frame (waypoint).

    Attributes:
        q_rad: (n, 3) poses.
        ee_m: (n, 2) EE positions, m.
        alpha_motion: (n,) velocity-ellipse radius along the motion direction,
            m/s per unit 2-norm of joint speed (rad/s).
        beta_gravity: (n,) force-ellipse radius along gravity, N per unit 2-norm of torque (Nm).
        tau_payload_nm: (n, 3) joint torque holding the payload only, J' (0, m g).
        tau_total_nm: (n, 3) joint torque holding payload and arm, g(q) of eq. (4).
        speed_potential_mps: (n,) EE speed along the motion direction the speed caps allow.
    """

    q_rad: np.ndarray
    ee_m: np.ndarray
    alpha_motion: np.ndarray
    beta_gravity: np.ndarray
    tau_payload_nm: np.ndarray
    tau_total_nm: np.ndarray
    speed_potential_mps: np.ndarray

    @property
    def tau_payload_norm_nm(self) -> np.ndarray:
        """(n,) 2-norm of the payload-only holding torque, Nm (= m g / beta_gravity)."""
        return np.linalg.norm(self.tau_payload_nm, axis=1)

    @property
    def tau_total_norm_nm(self) -> np.ndarray:
        """(n,) 2-norm of the holding torque with the arm's own weight, Nm."""
        return np.linalg.norm(self.tau_total_nm, axis=1)


def example_path(n_waypoints: int = EXAMPLE_N_WAYPOINTS) -> np.ndarray:
    """The Fig. 2 style path: (n, 2) waypoints on an arc from low front to high front, m."""
    if n_waypoints < 2:
        raise PoseSelectionError(f"a path needs at least 2 waypoints, got {n_waypoints}")
    a, b = EXAMPLE_PATH_SEMI_AXES_M
    theta = np.linspace(*EXAMPLE_PATH_THETA_RAD, n_waypoints)
    return np.stack([a * np.cos(theta), b * np.sin(theta)], axis=1)


def motion_directions(waypoints_m: np.ndarray) -> np.ndarray:
    """Unit vectors (n, 2) from each waypoint to the next; the last repeats the previous one.

    Raises:
        PoseSelectionError: fewer than 2 waypoints, non-finite or repeated consecutive points.
    """
    w = _checked_path(waypoints_m, reach_m=np.inf)
    d = np.diff(w, axis=0)
    d = np.vstack([d, d[-1:]])
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _checked_path(waypoints_m: np.ndarray, reach_m: float) -> np.ndarray:
    w = np.asarray(waypoints_m, dtype=float)
    if w.ndim != 2 or w.shape[1] != 2 or w.shape[0] < 2:
        raise PoseSelectionError(f"waypoints must be (n >= 2, 2) in m, got shape {w.shape}")
    if not np.all(np.isfinite(w)):
        raise PoseSelectionError("waypoints must be finite")
    if np.any(np.linalg.norm(np.diff(w, axis=0), axis=1) < 1e-9):
        raise PoseSelectionError("consecutive waypoints must differ (the motion direction is undefined)")
    dist = np.linalg.norm(w, axis=1)
    if np.any(dist > reach_m):
        i = int(np.argmax(dist))
        raise PoseSelectionError(
            f"waypoint {i} at {dist[i]:.3f} m from the base is beyond the {reach_m:.2f} m reach")
    return w


def select_poses(waypoints_m: np.ndarray, samples: WorkspaceSamples | None = None,
                 k: int = K_NEIGHBOURS, robot: Robot = REFERENCE_ROBOT) -> PoseSelection:
    """Strong, fast and balanced poses among the k nearest joint-space samples of each waypoint.

    Args:
        waypoints_m: (n, 2) workspace path, m, within the arm's reach.
        samples: joint-space samples (default: ``sample_joint_space(robot)``, 10 deg grid).
        k: candidates per waypoint (the paper's 50).
        robot: the arm.

    Raises:
        PoseSelectionError: malformed or unreachable path, or k out of range.
    """
    w = _checked_path(waypoints_m, robot.reach_m)
    samples = samples if samples is not None else sample_joint_space(robot)
    if not 1 <= k <= len(samples.q):
        raise PoseSelectionError(f"k must be in [1, {len(samples.q)}], got {k}")
    directions = motion_directions(w)
    dist, idx = samples.tree.query(w, k=k)
    idx = np.asarray(idx).reshape(len(w), k)
    dist = np.asarray(dist).reshape(len(w), k)
    J = samples.J[idx]                                            # (n, k, 2, 3)
    beta_g = beta_np(J, GRAVITY_DIRECTION[None, None, :])         # (n, k)
    alpha_v = alpha_np(J, directions[:, None, :])                 # (n, k)
    score_balanced = (alpha_v / alpha_v.max(axis=1, keepdims=True)) * (
        beta_g / beta_g.max(axis=1, keepdims=True))
    rows = np.arange(len(w))
    strong = idx[rows, np.argmax(beta_g, axis=1)]
    fast = idx[rows, np.argmax(alpha_v, axis=1)]
    balanced = idx[rows, np.argmax(score_balanced, axis=1)]
    return PoseSelection(
        waypoints_m=w, directions=directions, neighbour_idx=idx, neighbour_radius_m=dist[:, -1],
        strong_idx=strong, fast_idx=fast, balanced_idx=balanced,
        strong_q_rad=samples.q[strong], fast_q_rad=samples.q[fast], balanced_q_rad=samples.q[balanced],
    )


def speed_potential_np(J: np.ndarray, v: np.ndarray, qd_max_rad_s: np.ndarray) -> np.ndarray:
    """Largest EE speed along unit v (..., 2) the caps allow: sum_i |v . J_i| qd_max_i, m/s."""
    return np.sum(np.abs(np.einsum("...r,...rj->...j", v, J)) * qd_max_rad_s, axis=-1)


def quasi_static_metrics(q_rad: np.ndarray, directions: np.ndarray,
                         payload_kg: float = EXAMPLE_PAYLOAD_KG,
                         robot: Robot = REFERENCE_ROBOT) -> FrameMetrics:
    """Quasi-static holding torque and speed potential of each frame (Fig. 3).

    Args:
        q_rad: (n, 3) poses.
        directions: (n, 2) unit motion directions.
        payload_kg: EE point mass, kg (finite, >= 0).
        robot: the arm.

    Raises:
        PoseSelectionError: inconsistent shapes or a bad payload.
    """
    from purpose_robot.model import arm_model

    q = np.atleast_2d(np.asarray(q_rad, dtype=float))
    v = np.atleast_2d(np.asarray(directions, dtype=float))
    if q.shape[1] != 3 or v.shape != (q.shape[0], 2):
        raise PoseSelectionError(f"need q (n, 3) and directions (n, 2), got {q.shape} and {v.shape}")
    if not np.isfinite(payload_kg) or payload_kg < 0:
        raise PoseSelectionError(f"payload must be a finite mass >= 0 kg, got {payload_kg!r}")
    J = jacobian_np(q, robot.lengths_m)
    f_hold_n = np.array([0.0, payload_kg * GRAVITY_MPS2])         # EE pushes the payload up
    tau_payload = np.einsum("nrj,r->nj", J, f_hold_n)
    model = arm_model(robot)
    tau_total = np.array([np.asarray(model.gravity(qi, payload_kg)).ravel() for qi in q])
    return FrameMetrics(
        q_rad=q, ee_m=fk_np(q, robot.lengths_m),
        alpha_motion=alpha_np(J, v), beta_gravity=beta_np(J, GRAVITY_DIRECTION[None, :]),
        tau_payload_nm=tau_payload, tau_total_nm=tau_total,
        speed_potential_mps=speed_potential_np(J, v, robot.qd_max),
    )


@dataclass(frozen=True)
class KinematicExample:
    """Everything of the Fig. 2-3 example: samples, selection and the metrics of each sequence."""

    samples: WorkspaceSamples
    selection: PoseSelection
    strong: FrameMetrics
    fast: FrameMetrics
    balanced: FrameMetrics
    payload_kg: float


def kinematic_example(waypoints_m: np.ndarray | None = None, payload_kg: float = EXAMPLE_PAYLOAD_KG,
                      robot: Robot = REFERENCE_ROBOT) -> KinematicExample:
    """Select and evaluate the three pose sequences along ``waypoints_m`` (default: example path)."""
    w = example_path() if waypoints_m is None else waypoints_m
    samples = sample_joint_space(robot)
    sel = select_poses(w, samples, robot=robot)
    metrics = {name: quasi_static_metrics(q, sel.directions, payload_kg, robot)
               for name, q in (("strong", sel.strong_q_rad), ("fast", sel.fast_q_rad),
                               ("balanced", sel.balanced_q_rad))}
    return KinematicExample(samples, sel, metrics["strong"], metrics["fast"], metrics["balanced"],
                            payload_kg)


# --------------------------------------------------------------------------------------- plots

SEQUENCE_COLOURS = {"strong": "tab:red", "fast": "tab:blue", "balanced": "tab:purple"}
# Drawn ellipse sizes: velocity ellipse axis sqrt(eig(J J')) (m/s per rad/s) times 0.25 m; force
# ellipse axis 1/sqrt(eig(J J')) (N per Nm) times 0.06 m, clipped at 0.25 m (singular: infinite).
VELOCITY_ELLIPSE_SCALE_M = 0.25
FORCE_ELLIPSE_SCALE_M = 0.06
ELLIPSE_CLIP_M = 0.25
ARROW_LENGTH_M = 0.07
FRAME_STRIDE = 3          # draw every 3rd frame's ellipses in the sequence panels


def _draw_pose(ax: Any, q: np.ndarray, robot: Robot, colour: str, alpha: float = 1.0) -> None:
    """The arm at q with its velocity (blue) and force (red) ellipses at the EE."""
    from purpose_planner.plotting import FORCE_COLOUR, VELOCITY_COLOUR, draw_arm, ellipse_outline

    draw_arm(ax, q, robot, alpha=alpha, ellipses=False, colour=colour)
    J = jacobian_np(q[None, :], robot.lengths_m)[0]
    A = J @ J.T
    ee = fk_np(q[None, :], robot.lengths_m)[0]
    vel = ellipse_outline(A, ee, scale=VELOCITY_ELLIPSE_SCALE_M, max_axis=ELLIPSE_CLIP_M)
    force = ellipse_outline(np.linalg.inv(A + 1e-9 * np.eye(2)), ee, scale=FORCE_ELLIPSE_SCALE_M,
                            max_axis=ELLIPSE_CLIP_M)
    ax.plot(*vel.T, color=VELOCITY_COLOUR, alpha=alpha, lw=1.2)
    ax.plot(*force.T, color=FORCE_COLOUR, alpha=alpha, lw=1.2)


def plot_pose_selection(ex: KinematicExample, path: str | Path,
                        candidate_waypoint: int = EXAMPLE_CANDIDATE_WAYPOINT,
                        robot: Robot = REFERENCE_ROBOT) -> Path:
    """Fig. 2: samples, path, neighbours, directions and two candidates (left); sequences (right)."""
    from purpose_planner.plotting import (
        FORCE_COLOUR,
        VELOCITY_COLOUR,
        arm_points,
        draw_arm,
        style_workspace_axes,
    )

    plt = _pyplot()

    sel = ex.selection
    n = len(sel.waypoints_m)
    c = int(np.clip(candidate_waypoint, 0, n - 1))
    fig, axes = plt.subplots(1, 3, figsize=(18, 6.6))
    lim = robot.reach_m + 0.12

    ax = axes[0]
    ax.plot(*ex.samples.p.T, ".", color="c", ms=1.0, alpha=0.5, label="workspace samples")
    nb = ex.samples.p[sel.neighbour_idx.ravel()]
    ax.plot(*nb.T, ".", color="k", ms=2.0, label=f"{sel.neighbour_idx.shape[1]} nearest neighbours")
    ax.plot(*sel.waypoints_m.T, "o", color="b", ms=4, label="path waypoints")
    ax.quiver(*sel.waypoints_m.T, *sel.directions.T, color="m", angles="xy", scale_units="xy",
              scale=1 / ARROW_LENGTH_M, width=0.005, headwidth=4, label="motion direction", zorder=5)
    for name, q in (("strong", sel.strong_q_rad[c]), ("fast", sel.fast_q_rad[c])):
        _draw_pose(ax, q, robot, SEQUENCE_COLOURS[name])
        ax.annotate(name, arm_points(q, robot)[1], color=SEQUENCE_COLOURS[name], fontsize=10,
                    xytext=(-36, 4), textcoords="offset points", weight="bold")
    ax.annotate(f"waypoint {c + 1}", sel.waypoints_m[c], fontsize=9, xytext=(8, -14),
                textcoords="offset points")
    ax.plot([], [], color=VELOCITY_COLOUR, label="velocity ellipse (J J')")
    ax.plot([], [], color=FORCE_COLOUR, label="force ellipse ((J J')^-1), clipped")
    ax.set_title("candidate poses: workspace samples, path, kNN, motion direction", fontsize=10)
    ax.legend(loc="lower left", fontsize=7.5, markerscale=2)

    for ax, name in ((axes[1], "strong"), (axes[2], "fast")):
        q_seq = getattr(sel, f"{name}_q_rad")
        ax.plot(*sel.waypoints_m.T, "o", color="b", ms=3, alpha=0.6)
        frames = sorted({*range(0, n, FRAME_STRIDE), n - 1})
        for f in range(n):
            draw_arm(ax, q_seq[f], robot, alpha=0.2, ellipses=False, colour="grey")
        for j, f in enumerate(frames):
            shade = 0.35 + 0.65 * j / max(len(frames) - 1, 1)
            _draw_pose(ax, q_seq[f], robot, SEQUENCE_COLOURS[name], alpha=shade)
            ax.annotate(f"{f + 1}", arm_points(q_seq[f], robot)[-1], fontsize=7, xytext=(3, 3),
                        textcoords="offset points")
        key = "force ellipse radius along gravity" if name == "strong" else \
            "velocity ellipse radius along the motion"
        shown = ", ".join(str(f + 1) for f in frames)
        ax.set_title(f'"{name}" poses: largest {key}\n(all {n} frames grey; frames {shown} with ellipses)',
                     fontsize=10)
    for ax in axes:
        ax.plot(0, 0, "ks", ms=6)
        style_workspace_axes(ax, lim)
    fig.suptitle(f"Kinematic pose selection (seed Fig. 2), {ex.samples.q.shape[0]} joint-space samples, "
                 f"k = {sel.neighbour_idx.shape[1]}", fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


def plot_pose_metrics(ex: KinematicExample, path: str | Path, robot: Robot = REFERENCE_ROBOT) -> Path:
    """Fig. 3: per frame, holding torque and speed potential of the strong and fast sequences."""
    plt = _pyplot()
    n = len(ex.selection.waypoints_m)
    frames = np.arange(1, n + 1)
    seqs = (("strong", ex.strong), ("fast", ex.fast), ("balanced", ex.balanced))
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8))

    ax = axes[0]
    for name, m in seqs:
        lw = 1.0 if name == "balanced" else 1.8
        ax.plot(frames, m.tau_total_norm_nm, "-o", color=SEQUENCE_COLOURS[name], lw=lw, ms=3,
                label=f"{name}: payload + arm")
        ax.plot(frames, m.tau_payload_norm_nm, "--", color=SEQUENCE_COLOURS[name], lw=lw,
                label=f"{name}: payload only")
    ax.set_ylabel("|tau| holding torque, 2-norm (Nm)")
    ax.set_ylim(0, 1.45 * max(m.tau_total_norm_nm.max() for _, m in seqs))
    ax.set_title(f"torque to hold {ex.payload_kg:g} kg (quasi-static)", fontsize=10)

    ax = axes[1]
    for i, style in enumerate(("-", "--", ":")):
        for name, m in seqs[:2]:
            ax.plot(frames, np.abs(m.tau_total_nm[:, i]), style, color=SEQUENCE_COLOURS[name],
                    marker="o" if i == 0 else None, ms=3, label=f"{name} |tau_{i + 1}|")
    for i, style in enumerate(("-", "--", ":")):
        ax.axhline(robot.u_max[i], color="grey", ls=style, lw=0.8)
    ax.text(1, robot.u_max[2] + 1, "torque limits 65, 65, 36 Nm (grey)", fontsize=7, color="grey")
    ax.set_ylabel("|tau_i| per joint, payload + arm (Nm)")
    ax.set_title("per-joint holding torque", fontsize=10)

    ax = axes[2]
    for name, m in seqs:
        ax.plot(frames, m.speed_potential_mps, "-o", color=SEQUENCE_COLOURS[name],
                lw=1.0 if name == "balanced" else 1.8, ms=3, label=name)
    ax.set_ylim(0, 1.25 * max(m.speed_potential_mps.max() for _, m in seqs))
    ax.set_ylabel("EE speed along motion direction (m/s)")
    ax.set_title("velocity potential: sum_i |v . J_i| qd_max_i", fontsize=10)

    axes[1].set_ylim(0, 1.3 * robot.u_max[0])
    for ax, ncol in zip(axes, (2, 3, 3), strict=True):
        ax.set_xlabel("frame (waypoint)")
        ax.set_xticks(frames[::2] if n > 12 else frames)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7.5, loc="upper center", ncol=ncol)
    fig.suptitle("Quasi-static metrics per frame (seed Fig. 3): strong holds with less torque, "
                 "fast has the higher velocity potential", fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


def _pyplot() -> Any:
    """matplotlib.pyplot on the non-interactive Agg backend (as ``purpose_planner.plotting``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: str | Path) -> Path:
    plt = _pyplot()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def summary_lines(ex: KinematicExample) -> list[str]:
    """Human-readable comparison of the three sequences (means over the frames)."""
    sel = ex.selection
    s, f, b = ex.strong, ex.fast, ex.balanced
    n = len(sel.waypoints_m)
    lines = [
        f"kinematic pose selection: {n} waypoints, {len(ex.samples.q)} joint-space samples, "
        f"k = {sel.neighbour_idx.shape[1]}, payload {ex.payload_kg:g} kg, "
        f"neighbour radius {1000 * sel.neighbour_radius_m.min():.0f}-"
        f"{1000 * sel.neighbour_radius_m.max():.0f} mm",
        "  mean over frames           strong    fast  balanced",
    ]
    rows = (
        ("holding torque, payload (Nm)", "tau_payload_norm_nm"),
        ("holding torque, total (Nm)", "tau_total_norm_nm"),
        ("speed potential (m/s)", "speed_potential_mps"),
        ("beta along gravity (N/Nm)", "beta_gravity"),
        ("alpha along motion (m/rad)", "alpha_motion"),
    )
    for label, attr in rows:
        vals = [float(np.mean(getattr(m, attr))) for m in (s, f, b)]
        lines.append(f"  {label:<28}{vals[0]:7.2f} {vals[1]:7.2f} {vals[2]:9.2f}")
    lower = int(np.sum(s.tau_total_norm_nm < f.tau_total_norm_nm))
    faster = int(np.sum(f.speed_potential_mps > s.speed_potential_mps))
    lines.append(f"  strong needs less total holding torque on {lower}/{n} frames; "
                 f"fast has the higher speed potential on {faster}/{n} frames")
    peak = np.abs(s.tau_total_nm).max(axis=0), np.abs(f.tau_total_nm).max(axis=0)
    lines.append("  peak |tau_i| total: strong " + np.array2string(peak[0], precision=1)
                 + " Nm, fast " + np.array2string(peak[1], precision=1) + " Nm")
    return lines


def run_kinematic_example(plot_dir: str | Path) -> list[str]:
    """Run the Fig. 2-3 example, write ``fig2_pose_selection.png`` and ``fig3_pose_metrics.png``.

    Args:
        plot_dir: folder for the two PNGs (created if missing).

    Returns:
        Summary lines (mean holding torque and speed potential per sequence, file names).
    """
    ex = kinematic_example()
    out = Path(plot_dir)
    f2 = plot_pose_selection(ex, out / "fig2_pose_selection.png")
    f3 = plot_pose_metrics(ex, out / "fig3_pose_metrics.png")
    return [*summary_lines(ex), f"  figures: {f2}, {f3}"]
