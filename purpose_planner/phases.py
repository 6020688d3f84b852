"""Stages with their own purpose (issue 16 item 1; the paper's discussion: "different pose
weights for each stage based on force/velocity priority"), solved as ONE optimisation.

A request's ``phases`` (:class:`purpose_planner.tasks.Phase`) become one transcription
(:func:`purpose_planner.collocation.build_transcription` with ``phases``): each phase has its own
intervals and free duration, the pose terms and weights of its task, and its end condition at
its last knot (the EE at a target at rest or passing it, or a release along a direction); the
phases share their boundary knots, so the state (q, qd) and the torque (linear between knots)
are continuous from one phase into the next. A release ends the last phase and is followed by
the braking to rest of the fast task (``PlannerOptions.brake_grid`` intervals, torque cost only).

This module makes the transcription's structure, parameters and initial guess from a request,
and checks a plan's phase ends (:func:`phase_report`). The reference example is
``purpose_planner/examples/lift_then_throw.json`` (``python -m purpose_planner plan --phases FILE``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from purpose_planner.arm import Arm, gravity_vector, is_spatial, planner_model, release_frame, task_dims
from purpose_planner.collocation import N_RELEASE_PARAM, PhaseSpec, Transcription, phase_npar, phase_par0
from purpose_planner.errors import InvalidRequest
from purpose_planner.tasks import InitialGuess, PlannerOptions, PlanRequest

if TYPE_CHECKING:
    from purpose_planner.plan import Plan
    from purpose_planner.planner import Planner

EXAMPLES = Path(__file__).resolve().parent / "examples"
GUESS_DURATION_S = 1.5        # a rest / via phase's guess duration (within its bounds)
END_TOL_M = 1e-4              # a phase's EE end point on the plan, m (the NLP holds it to ~1e-6)
END_TOL_SPEED = 1e-3          # at rest: |qd| (rad/s); a release: direction (rad) and speed (m/s)


def specs(req: PlanRequest, options: PlannerOptions) -> tuple[PhaseSpec, ...]:
    """The transcription's phases of a validated phases request (a release adds the braking)."""
    assert req.phases is not None
    out = [PhaseSpec(kind=ph.task, grid=int(ph.grid), end=ph.end.type,
                     release_speed=ph.end.type == "release" and ph.end.speed_mps is not None)
           for ph in req.phases]
    if req.phases[-1].end.type == "release" and options.brake_grid > 0:
        out.append(PhaseSpec(kind="brake", grid=options.brake_grid, end="stop", weights_of=len(req.phases) - 1))
    return tuple(out)


def structure_key(req: PlanRequest, degree: int, options: PlannerOptions) -> tuple[Any, ...]:
    """The planner's cache key of a phases request (same key: same NLP)."""
    return ("phases", specs(req, options), degree, req.direction_mode, bool(req.pose_magnitude))


def load_force(req: PlanRequest, robot: Arm) -> np.ndarray:
    """The load on the EE, N: the payload's weight and the expected external force."""
    if is_spatial(robot):
        return req.payload * gravity_vector(robot) + np.array(req.external_force_n, dtype=float)
    return np.array([0.0, -req.payload * robot.gravity_mps2]) + np.array(req.external_force_n, dtype=float)


def force_direction(req: PlanRequest, robot: Arm) -> np.ndarray:
    force = load_force(req, robot)
    if is_spatial(robot):
        norm = float(np.linalg.norm(force))
        g = gravity_vector(robot)
        return force / norm if norm > 1e-9 else g / np.linalg.norm(g)
    norm = float(np.hypot(*force))
    return force / norm if norm > 1e-9 else np.array([0.0, -1.0])


def parameters(req: PlanRequest, robot: Arm, options: PlannerOptions) -> np.ndarray:
    """The parameter vector of a phases transcription (layout: ``collocation.phase_par0``,
    ``phase_npar``; a spatial arm's release: its direction r and two unit normals)."""
    assert req.phases is not None
    D = task_dims(robot)
    rows = [np.concatenate([[req.payload], force_direction(req, robot), load_force(req, robot)])]
    for ph in specs(req, options):
        src = req.phases[len(rows) - 1] if ph.weights_of is None else req.phases[ph.weights_of]
        end = src.end
        target = np.array(end.target_m if end.target_m is not None else (0.0,) * D, dtype=float)
        if D == 3:
            rdir = release_frame(np.array(end.direction)) if end.direction is not None else np.zeros(N_RELEASE_PARAM)
        else:
            angle = math.radians(end.angle_deg) if end.angle_deg is not None else 0.0
            rdir = np.array([math.cos(angle), math.sin(angle)])
        speed = end.speed_mps if end.speed_mps is not None else 0.0
        rows.append(np.concatenate([src.task_weights.as_vector(), target, rdir, [speed]]))
    par = np.concatenate(rows)
    assert len(par) == phase_par0(D) + phase_npar(robot.n_joints, D) * (len(rows) - 1)
    return par


def initial_guess(planner: Planner, tr: Transcription, req: PlanRequest) -> np.ndarray:
    """The first pass's guess, phase after phase, each from where the one before ends.

    A rest or via phase: the paper's joint-space line (plus the phase guess's bend) to its
    ``initial_guess.final_q_rad`` or a pose reaching its target (``Planner._ik_guess``), at rest
    (strong, blend) or at the path's speed (fast), over its guess duration (default 1.5 s within
    its bounds). A release phase: the fast task's line to the release pose
    (``planner.FAST_RELEASE_Q`` rotated so the arm's EE velocity points along the release
    direction, or the phase guess's end pose) at the path's speed; then the braking guess of the
    fast task (every joint slowing uniformly to rest).
    """
    from purpose_planner import planner as planner_mod

    assert req.phases is not None and tr.phases is not None
    robot = planner.robot
    nj = robot.n_joints
    q_prev = np.array(req.start_q_rad, dtype=float)
    X_parts: list[np.ndarray] = []
    Xc_parts: list[np.ndarray] = []
    durations: list[float] = []
    for i, ph in enumerate(req.phases):
        g = ph.initial_guess or InitialGuess()
        lo, hi = ph.duration_s
        if ph.end.type == "release":
            if g.final_q_rad is not None:
                q_end = np.array(g.final_q_rad)
            elif is_spatial(robot):
                # the fast guess's release pose for the phase's direction, from where the phase starts
                q_end = planner._fast_release_q(dataclasses.replace(req, release_direction=ph.end.direction,
                                                                    start_q_rad=tuple(q_prev.tolist())))
            else:
                # the fast guess's release pose releases along +45 deg; joint 1 turns the whole arm
                rel = planner._fast_release_q(req).copy()
                rel[0] += math.radians(float(ph.end.angle_deg or 45.0) - 45.0)
                q_end = rel
            T0 = g.duration_s or planner_mod.FAST_GUESS_DURATION_S
        else:
            target = np.array(ph.end.target_m, dtype=float)
            if g.final_q_rad is not None:
                q_end = np.array(g.final_q_rad)
            elif is_spatial(robot):
                q_end = planner._ik_guess(target, q_prev)      # (damped least squares from the phase's start)
            else:
                q_end = planner._ik_guess(target)
            T0 = g.duration_s or GUESS_DURATION_S
        T0 = float(np.clip(T0, lo, hi))
        bend = np.array([0.0, *(g.bend_rad or (0.0,) * (nj - 1))])
        moving = ph.task == "fast" or ph.end.type == "release"
        n = int(ph.grid)

        def state(s: np.ndarray, q0: np.ndarray = q_prev, q1: np.ndarray = q_end, T: float = T0,
                  b: np.ndarray = bend, mv: bool = moving) -> np.ndarray:
            q = q0 + np.outer(s, q1 - q0) + np.sin(np.pi * s)[:, None] * b
            qd = ((q1 - q0) + (np.pi * np.cos(np.pi * s))[:, None] * b) / T if mv else np.zeros_like(q)
            return np.hstack([q, qd])

        X = state(np.linspace(0.0, 1.0, n + 1))
        X_parts.append(X if i == 0 else X[1:])
        Xc_parts.append(np.stack([state((k + tr.tau[1:]) / n) for k in range(n)]))
        durations.append(T0)
        q_prev = q_end
    if tr.phases[-1].kind == "brake":
        N2 = tr.phase_grid[-1]
        T2 = planner_mod.FAST_GUESS_BRAKE_S
        x_r = X_parts[-1][-1]

        def brake(s: np.ndarray) -> np.ndarray:
            q = x_r[:nj] + np.outer(T2 * (s - s**2 / 2), x_r[nj:])
            q = np.clip(q, robot.q_min, robot.q_max)
            return np.hstack([q, np.outer(1.0 - s, x_r[nj:])])

        X_parts.append(brake(np.linspace(0.0, 1.0, N2 + 1))[1:])
        Xc_parts.append(np.stack([brake((k + tr.tau[1:]) / N2) for k in range(N2)]))
        durations.append(T2)
    X_all = np.vstack(X_parts)
    Xc_all = np.concatenate(Xc_parts)
    # the rest ends of the phases: the guess's speed there is zero (the bounds say so anyway)
    for spec, k in zip(tr.phases, tr.phase_end_knots, strict=True):
        if spec.end in ("rest", "stop"):
            X_all[k, nj:] = 0.0
    return tr.pack(np.array(durations), X_all, Xc_all, np.zeros((tr.n_torque_knots, nj)))


def phase_report(plan: Plan, req: PlanRequest, robot: Arm) -> list[dict[str, Any]]:
    """Per phase of the request: its time span and how its end condition is met on the plan
    (EE end point error, end speed, release direction and speed), computed from the plan's knots
    with the model's kinematics."""
    assert req.phases is not None
    model = planner_model(robot)
    ends = np.cumsum([int(ph.grid) for ph in req.phases])
    out = []
    start = 0
    for ph, k in zip(req.phases, ends, strict=True):
        k = int(k)
        p = np.asarray(model.fk(plan.q[k])).ravel()
        pd = np.asarray(model.ee_velocity(plan.q[k], plan.qd[k])).ravel()
        row: dict[str, Any] = {"task": ph.task, "end": ph.end.type, "knot": k,
                               "start_s": float(plan.t[start] - plan.t[0]), "end_s": float(plan.t[k] - plan.t[0]),
                               "ee_end_m": p.tolist(), "ee_end_speed_mps": float(np.linalg.norm(pd)),
                               "joint_end_speed_rad_s": float(np.abs(plan.qd[k]).max())}
        if ph.end.target_m is not None:
            row["target_error_m"] = float(np.linalg.norm(p - np.array(ph.end.target_m)))
        if ph.end.type == "release" and ph.end.direction is not None:
            cos = float(np.dot(pd, ph.end.direction) / max(float(np.linalg.norm(pd)), 1e-12))
            row["release_direction_error_deg"] = float(math.degrees(math.acos(min(1.0, max(-1.0, cos)))))
        elif ph.end.type == "release":
            row["release_angle_deg"] = float(math.degrees(math.atan2(pd[1], pd[0])))
        out.append(row)
        start = k
    return out


def load_request(path: Path | str) -> dict[str, Any]:
    """A phases file (JSON): either a whole planning request with ``phases`` or just the list of
    phases. Raises InvalidRequest with the reason when it cannot be read."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except OSError as exc:
        raise InvalidRequest(f"--phases {path}: cannot read it ({exc.strerror or exc})") from exc
    except ValueError as exc:
        raise InvalidRequest(f"--phases {path}: not JSON ({exc})") from exc
    if isinstance(doc, list):
        doc = {"phases": doc}
    if not isinstance(doc, dict) or "phases" not in doc:
        raise InvalidRequest(f"--phases {path}: expected a request object with \"phases\" or a list of phases")
    doc.pop("request_id", None)
    return doc
