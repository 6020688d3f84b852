"""Command line of the planning core (no ROS graph needed).

    python -m purpose_planner plan --task strong [--payload KG] [--target X Y [Z]] [--grid N]
                                   [--robot ARM.urdf --actuators ARM.yaml] [--release-direction X Y Z]
                                   [--guess-end Q1 .. Qn] [--guess-bend B2 .. Bn] [--guess-duration S]
                                   [--force-margin M [--force-margin-on-path]]
                                   [--direction-mode toward_target] [--pose-magnitude]
                                   [--out plan.json] [--plot plan.png] [--quiet]
    python -m purpose_planner plan --phases FILE [--payload KG] [--start Q1 Q2 Q3] [--out ...]
                                   # stages with their own purpose, solved as one optimisation
    python -m purpose_planner poses [--plot-dir DIR]      # kinematic pose selection, Figs. 2-3

Vectors are sized by the robot (default: the reference arm, 3 joints, planar): joint vectors
(--start, --guess-end) one value per joint, --guess-bend one per joint after the first, points and
forces (--target, --force) 2 values (x, y) for a planar arm and 3 (x, y, z) for a spatial one; a
mismatch is a clear error (exit 2).

A solve longer than 0.5 s prints the solver's progress on stderr every 0.5 s (--quiet: none).

Exit codes: 0 plan ok, 1 the optimisation failed (status and reason printed, plan written),
2 bad input (clear message, no traceback).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from purpose_planner.arm import Arm
    from purpose_planner.planner import Planner

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m purpose_planner", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("plan", help="solve one task-specific trajectory optimisation")
    p.add_argument("--task", default=None, help="strong (eq. 6), fast (eq. 7) or blend (eq. 8); "
                                                "required unless --phases")
    p.add_argument("--phases", type=Path, default=None, metavar="FILE",
                   help="a JSON file of phases (a request with \"phases\", or their list; e.g. "
                        "purpose_planner/examples/lift_then_throw.json): stages with their own purpose, "
                        "solved as one optimisation (docs/planner.md, Phases)")
    p.add_argument("--direction-mode", default=None, choices=("next_point", "toward_target"),
                   help="motion direction of the velocity pose term (fast, blend): to the next grid point "
                        "(default, the paper's) or toward the target (docs/planner.md)")
    p.add_argument("--pose-magnitude", action="store_true",
                   help="weight the pose terms by the required force / speed magnitude at each knot")
    p.add_argument("--payload", type=_finite_float, default=None, metavar="KG",
                   help="EE payload in kg (default: 6 strong/blend, 2 fast)")
    p.add_argument("--target", type=_finite_float, nargs="+", default=None, metavar="X",
                   help="EE target in m, X Y (planar) or X Y Z (spatial) (default: the reference arm's upright "
                        "0 0.86, another planar arm's upright at full reach, a spatial arm's in front and above; "
                        "not used by fast)")
    p.add_argument("--start", type=_finite_float, nargs="+", default=None, metavar="Q",
                   help="start joint angles in rad, one per joint, at rest (default: hanging 0 .. 0; a spatial "
                        "arm: its ready pose)")
    p.add_argument("--release-direction", type=_finite_float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="fast task on a spatial arm: the release direction (normalised; default forward and up "
                        "at 45 deg, 1 0 1)")
    p.add_argument("--grid", type=int, default=None, metavar="N",
                   help="collocation intervals (default 20; another planar arm than a 3-joint one: 30)")
    p.add_argument("--degree", type=int, default=None, help="collocation degree (default 5)")
    p.add_argument("--force", type=_finite_float, nargs="+", default=None, metavar="F",
                   help="expected external EE force in N, FX FY (planar) or FX FY FZ (spatial), constant over "
                        "the plan: in the dynamics (the torque carries J' F) and the strong-pose force "
                        "direction")
    p.add_argument("--guess-end", type=_finite_float, nargs="+", default=None, metavar="Q",
                   help="initial guess: end of its joint-space path, rad, one per joint (default: upright 3.14 0 0; "
                        "-3.14 0 0 swings the other way)")
    p.add_argument("--guess-bend", type=_finite_float, nargs="+", default=None, metavar="B",
                   help="initial guess: extra bend of joints 2..n at mid-path, rad (default 0 .. 0)")
    p.add_argument("--guess-duration", type=_finite_float, default=None, metavar="S",
                   help="initial guess: duration, s (default 3; fast 2)")
    p.add_argument("--weight", action="append", default=[], metavar="NAME=VALUE",
                   help="override a Table I weight of the task (R_t, R_v, R_pf, R_pv; R_u=A,B,C); repeatable")
    p.add_argument("--force-margin", type=_finite_float, default=None, metavar="M",
                   help="disturbance margin: keep the smallest singular value of J at the end pose >= M m "
                        "(reference arm: 0 < M <= 0.3, another robot: up to its own largest; not at a full-reach "
                        "target; docs/planner.md, Disturbance margin)")
    p.add_argument("--force-margin-on-path", action="store_true",
                   help="keep the --force-margin at every knot after the start as well")
    p.add_argument("--route", default="near_optimal", choices=("paper", "near_optimal"),
                   help="near_optimal (default): a finer grid per task, within 2 %% of the grid-converged optimum "
                        "on the 11 problems measured (without --grid / --degree, reference arm); paper: the "
                        "request's grid, the paper's transcription (docs/planner.md, 'The near-optimal route')")
    p.add_argument("--compiled", action="store_true",
                   help="compile the solver to C with gcc (minutes the first time per problem structure, "
                        "cached in ~/.cache/purpose; then about 1.6x faster solves)")
    p.add_argument("--quiet", action="store_true",
                   help="no solver progress on stderr (by default a solve longer than 0.5 s prints its iteration, "
                        "objective and constraint violation every 0.5 s; not with --compiled)")
    p.add_argument("--out", type=Path, default=None, help="write the plan JSON here")
    p.add_argument("--plot", type=Path, default=None, help="write a PNG of the plan here")
    p.add_argument("--robot", type=Path, default=None, metavar="ARM.urdf",
                   help="plan for this robot's URDF (with --actuators; default: the reference arm): a planar "
                        "arm in the reference convention (any number of links) or a spatial serial arm "
                        "(docs/robot_model.md)")
    p.add_argument("--actuators", type=Path, default=None, metavar="ARM.yaml",
                   help="the robot's actuator file (with --robot)")
    k = sub.add_parser("poses", help="kinematic pose selection of sec. II-A (Figs. 2 and 3)")
    k.add_argument("--plot-dir", type=Path, default=Path("out"), help="folder for fig2/fig3 PNGs")
    return parser


def _summary(plan: object) -> str:
    from purpose_planner.plan import Plan

    assert isinstance(plan, Plan)
    m = plan.metrics
    lines = [
        f"task {plan.task}: status {plan.status} ({plan.message})",
        f"  route {plan.route}: {len(plan.t) - 1} intervals, degree {len(plan.colloc_tau) - 1}",
        f"  solve {plan.solve_time_s:.2f} s, {plan.iterations} iterations: "
        + "; ".join(f"{p['solver']} {p['status']} {p['iterations']} it {p['time_s']:.2f} s" for p in plan.passes),
        f"  interval error {plan.interval_error_q_rad:.2e} rad, {plan.interval_error_qd_rad_s:.2e} rad/s; "
        f"constraint violation {plan.max_constraint_violation:.1e}; limit excess {plan.limit_violation:.1e}",
    ]
    if m:
        peak = ", ".join(f"{x:.1f}" for x in m["peak_abs_torque_nm"])
        lines.append(f"  duration {m['duration_s']:.2f} s, peak |u| [{peak}] Nm, RMS {m['rms_torque_nm']:.1f} Nm")
        pF, vF = m["ee_final_position_m"], m["ee_final_velocity_mps"]
        lines.append(f"  final EE ({', '.join(f'{x:.3f}' for x in pF)}) m, velocity "
                     f"({', '.join(f'{x:.2f}' for x in vF)}) m/s, speed {m['ee_final_speed_mps']:.2f} m/s")
        if "target_error_m" in m:
            lines.append(f"  target error {1000 * m['target_error_m']:.2f} mm; naive horizontal hold "
                         f"{m['naive_horizontal_hold_torque_nm']:.1f} Nm at joint 1")
        if "release" in m:
            r = m["release"]
            angle = (f"{r['angle_deg']:.1f} deg" if "direction_error_deg" not in r else
                     f"{r['angle_deg']:.1f} deg elevation, {r['direction_error_deg']:.2f} deg from the "
                     f"release direction")
            lines.append(f"  release at t = {r['time_s']:.3f} s: {r['speed_mps']:.2f} m/s at {angle}, "
                         f"{100 * r['speed_mps'] / m['release_speed_bound_mps']:.1f} % of the "
                         f"{m['release_speed_bound_mps']:.2f} m/s the speed caps and the actuator envelope allow "
                         f"({m['release_pose_speed_limit_mps']:.2f} m/s at the release pose); then braking to rest")
        for i, ph in enumerate(m.get("phases", [])):
            end = (f"target error {1000 * ph['target_error_m']:.3f} mm" if "target_error_m" in ph
                   else f"release at {ph['release_angle_deg']:.1f} deg" if "release_angle_deg" in ph
                   else f"release {ph['release_direction_error_deg']:.3f} deg from its direction")
            lines.append(f"  phase {i} ({ph['task']}, {ph['end']}): {ph['start_s']:.3f}-{ph['end_s']:.3f} s, {end}, "
                         f"EE speed {ph['ee_end_speed_mps']:.3f} m/s at its end")
    return "\n".join(lines)


def _planner(args: argparse.Namespace, robot: Arm) -> Planner:
    """The planner of ``plan``: with the solver's progress on stderr unless --quiet."""
    from purpose_planner.collocation import OBJECTIVE_SCALE
    from purpose_planner.planner import Planner
    from purpose_planner.progress import SolverProgress
    from purpose_planner.tasks import PlannerOptions

    log = not args.quiet and not args.compiled
    return Planner(robot=robot, options=PlannerOptions(compiled=args.compiled, solver_log=log, route=args.route),
                   progress=SolverProgress(objective_scale=OBJECTIVE_SCALE) if log else None)


def _robot(args: argparse.Namespace) -> Arm:
    """The arm of ``--robot ARM.urdf --actuators ARM.yaml`` (both or neither; RobotFileError)."""
    from purpose_planner.arm import planner_robot
    from purpose_robot.description import REFERENCE_ROBOT
    from purpose_robot.robot_files import RobotFileError, planning_robot

    if args.robot is None and args.actuators is None:
        return REFERENCE_ROBOT
    if args.robot is None or args.actuators is None:
        raise RobotFileError("--robot ARM.urdf and --actuators ARM.yaml go together")
    return planner_robot(planning_robot(args.robot, args.actuators))


def _plan(args: argparse.Namespace) -> int:
    from purpose_planner.errors import PlanningError
    from purpose_planner.tasks import PlannerOptions, PlanRequest

    try:
        robot = _robot(args)
    except ValueError as exc:  # a RobotFileError: what is wrong with the robot files
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    from purpose_planner.arm import default_grid

    fields: dict[str, object] = {"task": args.task,
                                 "grid": default_grid(robot, args.task) if args.grid is None else args.grid}
    try:
        if args.phases is not None:
            from purpose_planner.phases import load_request

            if args.task is not None or args.grid is not None:
                raise PlanningError("--task and --grid are not used with --phases (each phase has its own)")
            fields = load_request(args.phases)
        elif args.task is None:
            raise PlanningError("--task is required (or --phases FILE)")
    except PlanningError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.direction_mode is not None:
        fields["direction_mode"] = args.direction_mode
    if args.pose_magnitude:
        fields["pose_magnitude"] = True
    if args.payload is not None:
        fields["payload_kg"] = args.payload
    if args.target is not None:
        fields["target_m"] = list(args.target)
    if args.start is not None:
        fields["start_q_rad"] = list(args.start)
    if args.degree is not None:
        fields["degree"] = args.degree
    if args.force is not None:
        fields["external_force_n"] = list(args.force)
    if args.release_direction is not None:
        import numpy as np

        norm = float(np.linalg.norm(args.release_direction))
        if norm < 1e-9:
            print("error: --release-direction: a direction, not the zero vector", file=sys.stderr)
            return EXIT_BAD_INPUT
        fields["release_direction"] = [x / norm for x in args.release_direction]
    if args.force_margin is not None:
        fields["force_margin_m"] = args.force_margin
    if args.force_margin_on_path:
        fields["force_margin_on_path"] = True
    guess = {key: value for key, value in (("final_q_rad", args.guess_end), ("bend_rad", args.guess_bend),
                                           ("duration_s", args.guess_duration)) if value is not None}
    if guess:
        fields["initial_guess"] = guess
    try:
        if args.weight:
            fields["weights"] = _weights(args.weight)
        request = PlanRequest.from_dict(fields).validated(robot)
        plan = _planner(args, robot).plan(request)
    except PlanningError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(_summary(plan))
    if args.out is not None:
        from msgs_json import validate

        doc = plan.to_json()
        validate("plan", doc)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(doc))
        print(f"  plan written to {args.out}")
    if args.plot is not None and plan.metrics:
        from purpose_planner.plotting import plot_plan

        print(f"  plot written to {plot_plan(plan, args.plot, robot=robot, margin=PlannerOptions().envelope_margin)}")
    return EXIT_OK if plan.ok else EXIT_FAILED


def _weights(items: list[str]) -> dict[str, object]:
    """``["R_t=50", "R_u=5,5,5"]`` -> the request's ``weights`` object (InvalidRequest if malformed)."""
    from purpose_planner.errors import InvalidRequest

    weights: dict[str, object] = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or not name:
            raise InvalidRequest(f"--weight {item}: expected NAME=VALUE")
        try:
            values = [_finite_float(v) for v in text.split(",")]
        except argparse.ArgumentTypeError as exc:
            raise InvalidRequest(f"--weight {item}: {exc}") from exc
        if name != "R_u" and len(values) != 1:
            raise InvalidRequest(f"--weight {item}: {name} takes one value")
        weights[name] = values if name == "R_u" else values[0]
    return weights


def _poses(args: argparse.Namespace) -> int:
    from purpose_planner.pose_selection import run_kinematic_example

    for line in run_kinematic_example(args.plot_dir):
        print(line)
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse already printed a clear message; 2 on bad input
        return int(exc.code or 0)
    if args.command == "plan":
        return _plan(args)
    return _poses(args)


if __name__ == "__main__":
    sys.exit(main())
