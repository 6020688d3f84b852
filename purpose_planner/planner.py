"""The planning entry point: request in, :class:`~purpose_planner.plan.Plan` out.

    planner = Planner()                       # caches one compiled NLP per problem structure
    plan = planner.plan(PlanRequest(task="strong"))
    plan.ok, plan.metrics, plan.dense()

Solver passes (paper sec. II-C, ``PlannerOptions.passes``): an interior-point pass (fatrop; if it
fails, fatrop again with other barrier settings, ``FATROP_RETRIES``, then IPOPT as the fallback)
from the paper's initial guess (a straight line in
joint space from the start to the upright pose, zero speeds and torques; a wind-up for the fast
task), then a CasADi SQP pass (HPIPM QPs) warm-started from it.
``planner.plan(request, warm_start=previous_plan)`` skips the cold pass and re-solves with a
warm-started interior-point pass (receding-horizon use); if that fails (a start the new problem
linearises badly, e.g. the fully extended end of an upright plan for a target just inside it),
the cold pass and then the fallback run from the initial guess.

A request's nonzero ``external_force_n`` (the expected force on the EE, constant over the plan)
enters the dynamics, M qdd + C qd + g = u + J' F_ext, and so the planned torque carries its share
(another problem structure, ``collocation.build_transcription(external_force=True)``; zero: the
NLP of before); with phases it sets the strong cost's force direction only.

A plan is "ok" only if a pass converged, the NLP constraints hold, the plan is dynamically
consistent (interval error within tolerance) and the 1 ms dense plan respects every joint, speed
and torque limit; otherwise its status ("solver_failed", "inaccurate", "limit_violation") says
what failed.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from purpose_planner import phases
from purpose_planner.arm import (
    Arm,
    SpatialArm,
    gravity_vector,
    ik_numeric,
    is_spatial,
    lever_arms,
    planner_model,
    planner_robot,
    release_frame,
)
from purpose_planner.collocation import (
    OBJECTIVE_SCALE,
    Transcription,
    bounds,
    build_transcription,
    collocation_tables,
)
from purpose_planner.errors import InvalidRequest
from purpose_planner.plan import Plan, resampled, subdivided
from purpose_planner.tasks import ROUTES, InitialGuess, PlannerOptions, PlanRequest
from purpose_robot.description import REFERENCE_ROBOT
from purpose_robot.envelope import envelope_excess, slope_nm_s

INTERVAL_CHECK_DT_S = 5e-4  # RK4 step of the dynamic-consistency check
CONSTRAINT_TOL = 1e-5       # NLP constraint violation accepted as converged
# Between constrained points a polynomial may dip past a range bound it touches (the strong task
# rides q2 = q3 = 0): up to 2 mrad (0.11 deg) is accepted, far below encoder-level accuracy.
RANGE_TOL_RAD = 2e-3
# Fast-task initial guess: an underhand throw. Joint 1 swings back (to about -1.1 rad) and then
# forward through the hanging pose to the release at q1 = 45 deg, nearly extended, where turning
# every joint positive moves the EE along +45 deg. (The overhand throw of the speed-cap-limited
# plans, released at q1 = -135 deg, lifts the arm against gravity all the way and must brake
# joints 2 and 3 at their range bound 0: under the actuator envelope it reached 4.24 m/s, the
# underhand 4.76 m/s, from three guesses of 2-3 s with 1.5-2.5 rad of backswing.) A slower
# guess with less backswing converges in fewer iterations to the same optimum: 59 instead of 75
# on the reference task, 641 instead of 702 over nine fast problems (moved starts, payloads
# 1-3 kg; docs/planner.md, "Solve times").
FAST_RELEASE_Q = (0.25 * math.pi, 0.3, 0.3)
# Another planar arm's release pose: joint 1 at 45 deg, the same 0.6 rad of bend shared by the
# other joints. A spatial arm's: the pose reaching FAST_SPATIAL_RELEASE_M times its reach bound
# from joint 1 along the release direction's horizontal part (then up), found numerically.
FAST_PLANAR_BEND_RAD = 0.6
FAST_SPATIAL_RELEASE_M = (0.45, 0.0, 0.25)
FAST_SPATIAL_GUESS_DURATION_S = 1.0   # a spatial arm's guess: the line from the start to it, no backswing
FAST_WINDUP_RAD = 0.0
FAST_BACKSWING_RAD = 1.5
FAST_GUESS_DURATION_S = 3.0
FAST_GUESS_BRAKE_S = 0.3
# A cold fatrop pass that fails is retried from the same guess with other barrier settings
# before the IPOPT fallback (collocation.FATROP_RETRY_OPTIONS): on fine grids (60-80 intervals)
# fatrop stalls on most cold solves with the barrier stuck at 0.1, where IPOPT takes 5-35 s
# (docs/planner.md, "Fine grids").
FATROP_RETRIES: tuple[str, ...] = ("fatrop_push", "fatrop_mu1")
# Before those retries, a fine grid's failed cold pass restarts warm from the same request solved
# on this grid, resampled (measured at grid 60: 7 s where IPOPT took 1445 s; docs/planner.md).
COARSE_GRID = 20
# A fine grid's fatrop passes stop after FINE_MAX_ITER_BASE + FINE_MAX_ITER_PER_INTERVAL x grid
# iterations (180 at grid 40, 260 at 80) instead of options.fatrop_max_iter (400): every cold pass
# that converged on grids 40-80 did so within 121 (grid 40) and 179 (grid 80) iterations, the
# others stalled to the cap, and those stalls were most of a failed fine solve's time before the
# restart from grid 20 (docs/planner.md, "Fine grids"). The restart's fatrop_refine shares the cap.
FINE_MAX_ITER_BASE = 100
FINE_MAX_ITER_PER_INTERVAL = 2
# options.free_intervals: the free-interval step's warm pass (from the equal-interval plan) stops
# after this many iterations, not options.warm_max_iter (60): fast and blend's free steps hit 60
# unconverged (docs/planner.md, "Plans near the optimum").
FREE_WARM_MAX_ITER = 150
# options.route "near_optimal" (issue 16 item 5; docs/planner.md, "The near-optimal route"): per
# task (how, the fine grid over the request's grid, degree, pose quadrature). "refine": the paper's
# plan (the request as route "paper" solves it) subdivided onto the fine grid (fast: its throw
# intervals) and re-solved warm, REFINE_PASSES in turn (the paper's plan stands where all fail);
# "cold": the fine grid solved cold (with its restart from grid 20, retries and fallback). Chosen
# by measurement on 11 problems (docs/planner.md): strong solved cold on grid 40 stays in another
# optimum at 6 kg (+5.4 %), refined it does not, and at degree 4 it is within 1.9 % where degree 3
# missed one target by 0.01 point; fast refined reaches the plans of a cold grid-40 solve in fewer
# iterations (59 + 35 instead of 123 at 2 kg); blend's refinements stall and its cold grid-40 pass
# fails on its reference problem, while grid 30 solved cold is within 1.7 % on all four.
NEAR_OPTIMAL_ROUTE: dict[str, tuple[str, float, int, str]] = {
    "strong": ("refine", 2, 4, "collocation"),
    "fast": ("refine", 2, 3, "knot"),
    "blend": ("cold", 1.5, 3, "collocation"),
}
# the refinement: the warm re-solve's pass first (the same compiled solver serves both; on the
# four strong problems 31-47 iterations where fatrop_refine's cold tolerance took 39-54, the costs
# within 0.03 %), then the warm barrier with the cold cap, a larger barrier (blend's refinements
# stalled at 1e-4), IPOPT
REFINE_PASSES = ("fatrop_warm", "fatrop_refine", "fatrop_refine_mu", "ipopt_warm")


@dataclass
class Planner:
    """Task-specific trajectory optimiser with a cache of compiled transcriptions."""

    robot: Arm = REFERENCE_ROBOT   # a planar Robot, a SpatialArm, or a RobotModel (converted)
    options: PlannerOptions = field(default_factory=PlannerOptions)
    _cache: dict[tuple[Any, ...], Transcription] = field(default_factory=dict, repr=False)
    _limit_where: str = field(default="", repr=False)
    _equal: Planner | None = field(default=None, repr=False)   # free_intervals: the equal-interval step's
    _free: dict[tuple[float, float], Planner] = field(default_factory=dict, repr=False)  # free_interval_planner
    _routes: dict[str, Planner] = field(default_factory=dict, repr=False)   # route "near_optimal": its steps'
    progress: Any = None   # a purpose_planner.progress.SolverProgress: runs each pass (CLI)

    def __post_init__(self) -> None:
        # a RobotModel (or the tracker's UrdfArm): its planar Robot or a SpatialArm
        self.robot = planner_robot(self.robot)

    # --- public API -----------------------------------------------------------------
    def warm_up(self, requests: list[PlanRequest] | None = None, warm_start_pass: bool = False) -> float:
        """Compile the transcriptions of ``requests`` (default: the three reference tasks) and
        their solver passes (with ``warm_start_pass`` also the warm re-solve's); s."""
        t0 = time.perf_counter()
        if self.options.route == "near_optimal":
            for req in requests or [PlanRequest(task=t) for t in ("strong", "fast", "blend")]:
                if not self._route_applies(req):
                    self._route_step().warm_up([req], warm_start_pass)
                    continue
                how, fine, step = self._near_optimal_request(req)
                if how == "refine":   # the paper's passes, then the refinement's first (the warm re-solve's)
                    self._route_step().warm_up([req])
                    step._transcription(fine.validated(self.robot)).solver(REFINE_PASSES[0])
                else:
                    step.warm_up([fine], warm_start_pass)
            return time.perf_counter() - t0
        names = list(self.options.passes)
        if self.options.free_intervals is not None:    # cold: equal intervals, then free ones warm
            self._equal_intervals().warm_up(requests, warm_start_pass)
            names = [names[0] + "_warm"] if names[0] in ("fatrop", "ipopt") else names
        if warm_start_pass and names[0] in ("fatrop", "ipopt"):
            names.append(names[0] + "_warm")
        names = list(dict.fromkeys(names))
        for req in requests or [PlanRequest(task=t) for t in ("strong", "fast", "blend")]:
            tr = self._transcription(req.validated(self.robot))
            for name in names:
                tr.solver(name)
        return time.perf_counter() - t0

    def plan(self, request: PlanRequest, warm_start: Plan | None = None) -> Plan:
        """Solve ``request``.

        With ``options.free_intervals`` a cold solve is two: the request on equal intervals (the
        default NLP), then on free intervals warm from that plan (cold from the guess, free
        intervals ended at worse optima or inaccurate plans: docs/planner.md, "Plans near the
        optimum"); where the second fails or costs more, the equal-interval plan is returned.

        Raises:
            InvalidRequest: a malformed or out-of-range field (the message names it).
            InfeasibleTarget: the target is out of reach.
        """
        if self.options.route not in ROUTES:
            raise ValueError(f"PlannerOptions.route: expected one of {', '.join(ROUTES)}, got {self.options.route!r}")
        if self.options.route == "near_optimal":
            if self.options.free_intervals is not None:
                raise ValueError("PlannerOptions.route 'near_optimal' sets its own grids: not with free_intervals")
            if not self._route_applies(request):
                return self._route_step().plan(request, warm_start)
            return self._plan_near_optimal(request, warm_start)
        if self.options.free_intervals is not None and warm_start is None and request.phases is None:
            return self._plan_free_intervals(request)
        return self._plan(request, warm_start)

    def _route_applies(self, request: PlanRequest) -> bool:
        """Whether route "near_optimal" makes ``request``'s plan: a single-phase request of a task
        in ``NEAR_OPTIMAL_ROUTE`` on the paper's grid (``COARSE_GRID``, the degree unset), for a
        planar 3-joint arm (where it was measured). A request naming another grid or a degree, or
        for another arm, gets the transcription it names."""
        return (request.phases is None and request.task in NEAR_OPTIMAL_ROUTE and request.grid == COARSE_GRID
                and request.degree is None and self.robot.n_joints == 3 and not is_spatial(self.robot))

    def _route_step(self, pose_quadrature: str | None = None) -> Planner:
        """The planner of these options on route "paper" (``pose_quadrature``: with that one
        instead), cached: the near-optimal route's steps."""
        quadrature = pose_quadrature or self.options.pose_quadrature
        if quadrature not in self._routes:
            self._routes[quadrature] = Planner(self.robot, dataclasses.replace(
                self.options, route="paper", pose_quadrature=quadrature), progress=self.progress)
        return self._routes[quadrature]

    def _near_optimal_request(self, request: PlanRequest) -> tuple[str, PlanRequest, Planner]:
        """(how, the fine request, its planner) of ``request`` on the near-optimal route."""
        how, factor, degree, quadrature = NEAR_OPTIMAL_ROUTE[request.task]
        fine = dataclasses.replace(request, grid=int(round(factor * request.grid)), degree=degree)
        return how, fine, self._route_step(quadrature)

    def _plan_near_optimal(self, request: PlanRequest, warm_start: Plan | None) -> Plan:
        """Route "near_optimal" (``NEAR_OPTIMAL_ROUTE``): a warm start on the fine grid re-solves
        there (one warm pass); otherwise, or where that fails, the task's cold route."""
        how, fine, step = self._near_optimal_request(request)
        before: list[dict[str, Any]] = []
        spent = 0.0
        if warm_start is not None:
            checked = fine.validated(self.robot)
            unusable = step._warm_start_unusable(step._transcription(checked), checked, warm_start)
            if unusable is None:
                plan = step._plan(fine, warm_start, cold_retry=False)
                plan.route = "near_optimal"
                if plan.ok:
                    return plan
                before, spent = _not_taken(plan.passes, plan.status), plan.solve_time_s
            else:
                before = [{"solver": "warm", "status": f"skipped: {unusable}; solved cold", "success": False,
                           "iterations": 0, "time_s": 0.0}]
        if how == "cold":
            plan = step.plan(fine)
            plan.route = "near_optimal"
            return _prefixed(plan, before, spent)
        paper = self._route_step().plan(request)
        paper.passes = [{**p, "solver": f"grid {request.grid} {p['solver']}"} for p in paper.passes]
        if not paper.ok:
            return _prefixed(paper, before, spent)
        start = subdivided(paper, (int(NEAR_OPTIMAL_ROUTE[request.task][1]), 1),
                           collocation_tables(fine.degree)[0])
        failed: list[dict[str, Any]] = []
        for name in REFINE_PASSES:
            plan = step._plan(fine, start, cold_retry=False, warm_pass=name)
            if plan.ok:
                plan.warm_started = False      # (a cold solve: the paper's plan, refined)
                plan.route = "near_optimal"
                return _prefixed(plan, before + paper.passes + failed, spent + paper.solve_time_s
                                 + sum(p["time_s"] for p in failed))
            failed += _not_taken(plan.passes, plan.status)
        paper.message += f"; its refinement on grid {fine.grid} failed, the paper's plan stands"
        return _prefixed(paper, before, spent, after=failed)

    def _equal_intervals(self) -> Planner:
        """The planner of the same options on equal intervals (the free-interval solve's first step)."""
        if self._equal is None:
            self._equal = Planner(self.robot, dataclasses.replace(self.options, free_intervals=None),
                                  progress=self.progress)
        return self._equal

    def free_interval_planner(self, scales: tuple[float, float]) -> Planner:
        """The planner of the same options with ``free_intervals=scales`` (cached; its own
        transcriptions). Re-planning splices anywhere on it: a first interval shorter than the
        rest, the scales fixed by bounds (``purpose_planner/replan.py``)."""
        if self.options.free_intervals == scales:
            return self
        if scales not in self._free:
            self._free[scales] = Planner(self.robot, dataclasses.replace(self.options, free_intervals=scales),
                                         progress=self.progress)
        return self._free[scales]

    def _plan_free_intervals(self, request: PlanRequest) -> Plan:
        """Equal intervals cold, then free intervals warm from that plan (no cold retry: the
        equal-interval plan stands where the free one fails)."""
        tr = self._transcription(request.validated(self.robot))    # (a bad option raises here, first)
        tr.solver(self.options.passes[0] + "_warm")
        first = self._equal_intervals().plan(request)
        first.passes = [{**p, "solver": "equal " + p["solver"]} for p in first.passes]
        if not first.ok:
            return first
        plan = self._plan(request, first, cold_retry=False)

        def cost(p: Plan) -> float:
            return next(x["objective"] for x in reversed(p.passes) if x["success"])

        if not plan.ok or cost(plan) > cost(first):
            first.passes += [{**p, "status": f"{p['status']}; not taken ({plan.status})", "success": False}
                             for p in plan.passes]
            first.iterations = sum(p["iterations"] for p in first.passes)
            first.solve_time_s += plan.solve_time_s
            return first
        plan.passes = first.passes + plan.passes
        plan.iterations += first.iterations
        plan.solve_time_s += first.solve_time_s
        plan.warm_started = False
        return plan

    def _plan(self, request: PlanRequest, warm_start: Plan | None = None, cold_retry: bool = True,
              warm_pass: str | None = None) -> Plan:
        """:meth:`plan` on this planner's transcription; ``cold_retry`` False: a warm pass that
        fails is not followed by the cold pass, its retries and the fallback; ``warm_pass``: the
        pass run from ``warm_start`` (default: the first pass's warm variant)."""
        req = request.validated(self.robot)
        tr = self._transcription(req)
        final_q = self._final_pose(req) if tr.fixed_final_pose else None
        max_T = req.max_duration_s or self.options.max_duration_s
        lbw, ubw = bounds(tr, self.robot, np.array(req.start_q_rad), final_q,
                          self.options.min_duration_s, max_T, req.payload,
                          None if req.phases is None else [ph.duration_s for ph in req.phases])
        par = self._parameters(req, tr.external_force)
        passes: list[dict[str, Any]] = []
        lam_x = lam_g = None
        guess = np.clip(self._initial_guess(tr, req, final_q), lbw, ubw)
        first = self.options.passes[0]
        unusable = None if warm_start is None else self._warm_start_unusable(tr, req, warm_start)
        if warm_start is not None and unusable is None:
            w0 = np.clip(self._pack_plan(tr, warm_start), lbw, ubw)
            sequence = [warm_pass or (first + "_warm" if first in ("fatrop", "ipopt") else first)]
        else:
            w0 = guess
            sequence = list(self.options.passes)
            if unusable is not None:
                passes.append({"solver": first + "_warm", "status": f"skipped: {unusable}; solved cold",
                               "success": False, "iterations": 0, "time_s": 0.0})
        fallback = self.options.fallback
        for name in sequence:  # compile outside the timed solve (the rare fallback compiles when used)
            tr.solver(name)
        t_start = time.perf_counter()
        w = w0
        best_ok = False
        for i, name in enumerate(sequence):
            if name == "sqp" and not best_ok:
                # The SQP pass polishes a converged interior-point solution; from a failed one
                # (an infeasible problem) it only burns time in its QP subproblems.
                passes.append({"solver": name, "status": "skipped: the previous pass did not converge",
                               "success": False, "iterations": 0, "time_s": 0.0})
                continue
            attempts = [(name, w)]  # the later ones only run when the ones before fail
            if i == 0 and name != first:
                attempts.append((first, guess))      # a warm start that fails: the cold pass
            if i == 0 and first == "fatrop" and self._coarse_applies(tr, req):
                attempts.append(("fatrop_refine", lambda: self._coarse_start(tr, req, lbw, ubw, passes)))
            if i == 0 and first == "fatrop":
                attempts += [(retry, guess) for retry in FATROP_RETRIES]
            if i == 0 and fallback and fallback not in (name, first):
                attempts.append((fallback, guess))
            if not cold_retry and warm_start is not None and unusable is None:
                attempts = attempts[:1]              # (the free-interval step: the equal plan stands)
            for solver_name, start in attempts:
                if solver_name != name and best_ok:
                    break
                coarse = callable(start)
                if coarse:
                    start = start()      # the fine-grid start from a coarse solve (None: it failed)
                    if start is None:
                        continue
                result = self._solve_pass(tr, solver_name, start, par, lbw, ubw,
                                          (lam_x, lam_g) if name == "sqp" else None)
                if coarse:
                    result["report"]["solver"] = f"fatrop_refine from grid {COARSE_GRID}"
                passes.append(result["report"])
                # A later pass only replaces the solution if it is at least as good.
                if result["converged"] or not best_ok:
                    w, lam_x, lam_g = result["w"], result["lam_x"], result["lam_g"]
                    best_ok = best_ok or result["converged"]
        solve_time = time.perf_counter() - t_start
        plan = self._make_plan(tr, req, w, par, lbw, ubw)
        plan.solve_time_s = solve_time
        plan.passes = passes
        # warm-started: the accepted solution came from the warm pass (not from a cold fallback)
        plan.warm_started = any(p["success"] and p["solver"].endswith("_warm") for p in passes)
        plan.iterations = sum(p["iterations"] for p in passes)
        if not best_ok:
            last = passes[-1]
            plan.status = "solver_failed"
            plan.message = f"no solver pass converged ({', '.join(p['solver'] + ': ' + p['status'] for p in passes)})"
            if req.force_margin_m is not None and (self.robot.n_joints != 3 or is_spatial(self.robot)):
                # (the bound checked before the solve on this arm is an estimate: tasks.max_sigma_min_at_target)
                end = float(np.linalg.svd(np.asarray(planner_model(self.robot).jac(plan.q[-1])), compute_uv=False)[-1])
                plan.message = (f"the force margin could not be kept: force_margin_m {req.force_margin_m:g} m may be "
                                f"more than this target's poses reach (the check before the solve is an estimate) "
                                f"or than the solver could find (its last pass ended at a smallest singular value of "
                                f"J of {end:.3f} m at the end pose); lower the margin or move the target inward. "
                                + plan.message)
        elif (plan.interval_error_q_rad > self.options.max_interval_error_q_rad
              or plan.interval_error_qd_rad_s > self.options.max_interval_error_qd_rad_s):
            plan.status = "inaccurate"
            plan.message = (f"the plan is not dynamically consistent: integrating the true dynamics over an "
                            f"interval misses the next knot by {plan.interval_error_q_rad:.3g} rad, "
                            f"{plan.interval_error_qd_rad_s:.3g} rad/s (tolerance "
                            f"{self.options.max_interval_error_q_rad} rad, "
                            f"{self.options.max_interval_error_qd_rad_s} rad/s); refine the grid or degree")
        elif plan.limit_violation > self.options.limit_tol:
            plan.status = "limit_violation"
            plan.message = (f"the 1 ms plan exceeds a limit by {plan.limit_violation:.3g} "
                            f"({self._limit_where})")
        else:
            last = next(p for p in reversed(passes) if p["success"])
            plan.status = "ok"
            plan.message = f"converged ({last['solver']}: {last['status']})"
        return plan

    # --- internals ------------------------------------------------------------------
    def _solve_pass(self, tr: Transcription, name: str, w0: np.ndarray, par: np.ndarray, lbw: np.ndarray,
                    ubw: np.ndarray, multipliers: tuple[Any, Any] | None) -> dict[str, Any]:
        """Run one solver pass from ``w0`` (planner layout); its report and solution."""
        solver = tr.solver(name)
        lbz, ubz = tr.bounds_to_nlp(lbw, ubw)
        args: dict[str, Any] = {"x0": tr.to_nlp(w0), "p": par, "lbx": lbz, "ubx": ubz,
                                "lbg": tr.lbg, "ubg": tr.ubg}
        if multipliers is not None and multipliers[0] is not None:
            args["lam_x0"], args["lam_g0"] = multipliers
        t_pass = time.perf_counter()
        if self.progress is None:
            sol = solver(**args)
        else:
            with self.progress.solving(name):
                sol = solver(**args)
        stats = solver.stats()
        w_new = tr.from_nlp(np.asarray(sol["x"]).ravel())
        viol = self._violation(tr, w_new, par, lbw, ubw)
        converged = bool(stats.get("success", False)) and viol < CONSTRAINT_TOL
        report = {
            "solver": name,
            "status": _return_status(name, stats),
            "success": converged,
            "iterations": int(stats.get("iter_count", 0)),
            "time_s": time.perf_counter() - t_pass,
            "objective": float(sol["f"]) / OBJECTIVE_SCALE,
            "constraint_violation": viol,
        }
        return {"report": report, "converged": converged, "w": w_new,
                "lam_x": np.asarray(sol["lam_x"]).ravel(), "lam_g": np.asarray(sol["lam_g"]).ravel()}

    def _coarse_applies(self, tr: Transcription, req: PlanRequest) -> bool:
        """A fine-grid cold solve that fails is restarted from the grid-``COARSE_GRID`` plan of
        the same request (one phase only: the fast task's and a phases request's grids are split)."""
        return tr.grid > COARSE_GRID and tr.n_phases == 1 and req.phases is None

    def _coarse_start(self, tr: Transcription, req: PlanRequest, lbw: np.ndarray, ubw: np.ndarray,
                      passes: list[dict[str, Any]]) -> np.ndarray | None:
        """The start of the fine grid's warm pass: the same request solved on grid
        ``COARSE_GRID`` (cold, the passes and retries as any), resampled onto ``tr``'s grid; its
        solve is reported as one pass. None if no pass of it converged."""
        coarse = self.plan(dataclasses.replace(req, grid=COARSE_GRID))
        converged = any(p["success"] for p in coarse.passes)
        passes.append({"solver": f"grid {COARSE_GRID}", "status": coarse.status, "success": False,
                       "iterations": coarse.iterations, "time_s": coarse.solve_time_s,
                       "objective": next((p["objective"] for p in reversed(coarse.passes) if p["success"]),
                                         float("nan"))})
        if not converged:
            return None
        return np.clip(self._pack_plan(tr, resampled(coarse, tr.grid)), lbw, ubw)

    def _warm_start_unusable(self, tr: Transcription, req: PlanRequest, plan: Plan) -> str | None:
        """Why ``plan`` cannot warm-start ``req`` (None: it can)."""
        if req.phases is not None or plan.request.get("phases") is not None:
            return "a request with phases is solved cold, and a plan with phases starts no other"
        if not plan.ok:
            return f"the warm-start plan is not ok ({plan.status})"
        if plan.colloc_q.shape[:2] != (tr.grid, tr.degree + 1) or plan.release_index != tr.release_knot:
            return "the warm-start plan has another grid or degree"
        end = plan.metrics.get("ee_final_position_m")
        if not tr.fixed_final_pose and req.task != "fast" and end is not None and self._at_full_reach(end):
            # Measured: fatrop fails from such a start (4 of 4 targets 2-5 cm inside full reach)
            return ("the warm-start plan ends fully extended, a singular pose at which this target's "
                    "end-point constraint cannot be linearised")
        return None

    @staticmethod
    def force_dynamics(req: PlanRequest) -> bool:
        """Whether ``req``'s transcription carries its external force in the dynamics: a nonzero
        force, not with phases (their parameters have no room for it: the force direction only)."""
        return req.phases is None and any(float(f) != 0.0 for f in req.external_force_n)

    def _structure(self, req: PlanRequest, force_dynamics: bool | None = None) -> tuple[Any, ...]:
        """The cache key of ``req``'s problem structure; ``force_dynamics`` (None: from the request,
        :meth:`force_dynamics`) puts J' F_ext into the dynamics (the re-planning's: one structure
        whatever the estimated force, zero included)."""
        degree = req.degree or self.options.degree
        if req.phases is not None:
            return phases.structure_key(req, degree, self.options)
        fixed = req.task != "fast" and not is_spatial(self.robot) and self._at_full_reach(req.target)
        margin = None if req.force_margin_m is None else "path" if req.force_margin_on_path else "end"
        key: tuple[Any, ...] = (req.task, req.grid, degree, fixed)      # the default NLP (and compiled cache)
        if margin is not None:
            key += (margin,)
        if req.direction_mode != "next_point" or req.pose_magnitude:
            key += (req.direction_mode, req.pose_magnitude, margin)
        if self.force_dynamics(req) if force_dynamics is None else force_dynamics:
            key += ("external_force",)
        return key

    def _transcription(self, req: PlanRequest, force_dynamics: bool | None = None) -> Transcription:
        key = self._structure(req, force_dynamics)
        if key not in self._cache:
            if req.phases is not None:
                self._cache[key] = build_transcription(req.task, req.grid, key[2], False, self.robot, self.options,
                                                       direction=req.direction_mode, magnitude=req.pose_magnitude,
                                                       phases=phases.specs(req, self.options))
            else:
                task, grid, degree, fixed = key[:4]
                margin = None if req.force_margin_m is None else "path" if req.force_margin_on_path else "end"
                options = self.options
                if options.free_intervals is not None:
                    options = dataclasses.replace(options, warm_max_iter=max(options.warm_max_iter, FREE_WARM_MAX_ITER))
                if grid > COARSE_GRID:     # a fine grid's stalling cold pass stops early (FINE_MAX_ITER_*)
                    options = dataclasses.replace(options, fatrop_max_iter=min(
                        options.fatrop_max_iter, FINE_MAX_ITER_BASE + FINE_MAX_ITER_PER_INTERVAL * grid))
                self._cache[key] = build_transcription(task, grid, degree, fixed, self.robot, options, margin,
                                                       direction=req.direction_mode, magnitude=req.pose_magnitude,
                                                       external_force=key[-1] == "external_force")
        return self._cache[key]

    def _at_full_reach(self, target: Any) -> bool:
        if is_spatial(self.robot):
            return False     # (a spatial arm's reach_m is a bound, not its reach)
        return float(np.hypot(*target)) >= self.robot.reach_m - self.options.full_reach_tol_m

    def _final_pose(self, req: PlanRequest) -> np.ndarray:
        """The extended pose pointing at a full-reach target (the only pose that reaches it, up
        to a full turn of joint 1: the turn nearest the initial guess's end, default +pi)."""
        x, y = req.target
        q1 = math.atan2(x, -y)
        guess = req.initial_guess
        near = guess.final_q_rad[0] if guess is not None and guess.final_q_rad is not None else q1
        turns = [q1 + 2 * math.pi * n for n in (-1, 0, 1)]
        inside = [t for t in turns if self.robot.q_min[0] - 1e-9 <= t <= self.robot.q_max[0] + 1e-9]
        q1 = min(inside, key=lambda t: (abs(t - near), -t))
        return np.array([q1] + [0.0] * (self.robot.n_joints - 1))

    def _parameters(self, req: PlanRequest, force_dynamics: bool = False) -> np.ndarray:
        """The NLP parameters of ``req``; ``force_dynamics``: for a transcription with the external
        force in its dynamics (``Transcription.external_force``: F_ext appended)."""
        if req.phases is not None:
            return phases.parameters(req, self.robot, self.options)
        m = req.payload
        release: list[float] = []
        if not is_spatial(self.robot):
            force = np.array([0.0, -m * self.robot.gravity_mps2]) + np.array(req.external_force_n)
            norm = float(np.hypot(*force))
            fdir = force / norm if norm > 1e-9 else np.array([0.0, -1.0])
            target = np.array(req.target if req.task != "fast" else (0.0, 0.0))
        else:
            # the strong direction: gravity on the payload (the base frame's, -z) plus the external force
            g = gravity_vector(self.robot)
            force = m * g + np.array(req.external_force_n)
            norm = float(np.linalg.norm(force))
            fdir = force / norm if norm > 1e-9 else g / np.linalg.norm(g)
            target = np.array(req.target if req.task != "fast" else (0.0, 0.0, 0.0))
            release = release_frame(np.array(req.release_direction)).tolist() if req.task == "fast" else []
        margin = [] if req.force_margin_m is None else [req.force_margin_m**2]
        load = force.tolist() if req.pose_magnitude else []     # the magnitude weights' load force
        f_ext = list(map(float, req.external_force_n)) if force_dynamics else []
        return np.concatenate([target, [m], fdir, req.task_weights.as_vector(), margin, load, release, f_ext])

    def _initial_guess(self, tr: Transcription, req: PlanRequest, final_q: np.ndarray | None) -> np.ndarray:
        """Initial guess of the first pass.

        strong, blend: the paper's, a joint-space line from the start to the final pose (upright
        for the reference tasks), zero speed and torque.
        fast: the paper's line converges to a bent-arm throw at ~82 % of the reachable speed, so
        the guess is an underhand swing instead: joint 1 swings back by ``FAST_BACKSWING_RAD``
        (a -sin(pi s) bump) and forward to the release pose ``FAST_RELEASE_Q`` (q1 = 45 deg,
        joints 2 and 3 bent 0.3 rad), with the path's speeds; then (braking phase) every joint
        slows uniformly to rest over ``FAST_GUESS_BRAKE_S``.
        ``req.initial_guess`` overrides the end pose (the release pose for fast; the backswing
        is then off), the bend and the duration.
        """
        if req.phases is not None:
            return phases.initial_guess(self, tr, req)
        N1 = tr.phase_grid[0]
        n = self.robot.n_joints
        q0 = np.array(req.start_q_rad)
        g = req.initial_guess or InitialGuess()
        backswing = 0.0
        if req.task == "fast":
            q_end = np.array(g.final_q_rad or self._fast_release_q(req))
            bend = np.array(g.bend_rad or (FAST_WINDUP_RAD,) * (n - 1))
            spatial = isinstance(self.robot, SpatialArm)
            T0 = g.duration_s or (FAST_SPATIAL_GUESS_DURATION_S if spatial else FAST_GUESS_DURATION_S)
            if g.final_q_rad is None and not spatial:
                # (a spatial arm's joint 1 turns about the vertical: no wind-up in the throw's plane)
                backswing = FAST_BACKSWING_RAD
        else:
            if final_q is not None:
                q_end = final_q
            elif g.final_q_rad is not None:
                q_end = np.array(g.final_q_rad)
            else:
                q_end = self._ik_guess(np.array(req.target), q0)
            bend = np.array(g.bend_rad or (0.0,) * (n - 1))
            T0 = g.duration_s or self.options.initial_duration_s
        bend3 = np.array([-backswing, *bend])

        def state(s: np.ndarray) -> np.ndarray:
            bump = np.sin(np.pi * s)[:, None] * bend3
            dbump = (np.pi * np.cos(np.pi * s))[:, None] * bend3
            q = q0 + np.outer(s, q_end - q0) + bump
            # the paper's guess for strong and blend rests; the fast wind-up moves at its path's speed
            qd = (np.tile(q_end - q0, (len(s), 1)) + dbump) / T0 if req.task == "fast" else np.zeros_like(q)
            return np.hstack([q, qd])

        X = state(np.linspace(0.0, 1.0, N1 + 1))
        Xc = np.stack([state((k + tr.tau[1:]) / N1) for k in range(N1)])
        durations = [T0]
        if tr.n_phases > 1:
            # braking: every joint slows down uniformly from its release speed to rest, within range
            N2 = tr.phase_grid[1]
            T2 = FAST_GUESS_BRAKE_S
            x_r = X[-1]

            def brake(s: np.ndarray) -> np.ndarray:
                q = x_r[:n] + np.outer(T2 * (s - s**2 / 2), x_r[n:])
                q = np.clip(q, self.robot.q_min, self.robot.q_max)
                return np.hstack([q, np.outer(1.0 - s, x_r[n:])])

            X = np.vstack([X, brake(np.linspace(0.0, 1.0, N2 + 1))[1:]])
            Xc = np.concatenate([Xc, np.stack([brake((k + tr.tau[1:]) / N2) for k in range(N2)])])
            durations.append(T2)
        return tr.pack(np.array(durations), X, Xc, np.zeros((tr.n_torque_knots, n)))

    def _fast_release_q(self, req: PlanRequest) -> np.ndarray:
        """The fast guess's release pose (see :data:`FAST_RELEASE_Q`)."""
        n = self.robot.n_joints
        if isinstance(self.robot, SpatialArm):
            r = np.array(req.release_direction, dtype=float)
            horizontal = np.array([r[0], r[1], 0.0])
            h = horizontal / np.linalg.norm(horizontal) if np.linalg.norm(horizontal) > 1e-6 else np.array([1.0, 0, 0])
            a, _, c = FAST_SPATIAL_RELEASE_M
            point = self.robot.reach_centre_m + self.robot.reach_m * (a * h + np.array([0.0, 0.0, c]))
            q = ik_numeric(self.robot, point, [np.array(req.start_q_rad)])
            return np.array(req.start_q_rad) if q is None else q
        if n == 3:
            return np.array(FAST_RELEASE_Q)
        return np.array([0.25 * math.pi] + [FAST_PLANAR_BEND_RAD / (n - 1)] * (n - 1))

    def _ik_guess(self, target: np.ndarray, start_q: np.ndarray | None = None) -> np.ndarray:
        """A pose reaching ``target``: planar: equal bends of joints 2..n, joint 1 aimed at it;
        spatial: damped least squares from the start (``arm.ik_numeric``)."""
        if isinstance(self.robot, SpatialArm):
            seeds = [np.asarray(start_q if start_q is not None else self.robot.default_start_q())]
            seeds.append(0.5 * (self.robot.q_min + self.robot.q_max))
            q = ik_numeric(self.robot, np.asarray(target, dtype=float), seeds)
            return seeds[0] if q is None else q
        lengths = self.robot.lengths_m
        n = len(lengths)
        r = float(np.hypot(*target))

        def reach(b: float) -> tuple[float, float]:
            phi = np.cumsum([0.0] + [b] * (n - 1))
            px, py = np.sum(lengths * np.sin(phi)), -np.sum(lengths * np.cos(phi))
            return float(np.hypot(px, py)), float(math.atan2(px, -py))

        lo, hi = 0.0, math.pi
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if reach(mid)[0] > r else (lo, mid)
        b = 0.5 * (lo + hi)
        q1 = math.atan2(target[0], -target[1]) - reach(b)[1]
        q1 = (q1 + math.pi) % (2 * math.pi) - math.pi
        return np.array([q1] + [b] * (n - 1))

    def _pack_plan(self, tr: Transcription, plan: Plan) -> np.ndarray:
        X = np.hstack([plan.q, plan.qd])
        Xc = np.concatenate([plan.colloc_q[:, 1:, :], plan.colloc_qd[:, 1:, :]], axis=2)
        Ubar = (plan.u if tr.torque == "linear" else plan.u[:-1]) / self.robot.u_max
        if tr.n_phases > 1 and plan.release_index is not None:
            T1 = float(plan.t[plan.release_index] - plan.t[0])
            durations = np.array([T1, plan.duration_s - T1])
        else:
            durations = np.array([plan.duration_s])
        if tr.free_intervals is not None:    # the plan's own interval lengths (equal: all 1)
            return tr.pack(durations, X, Xc, Ubar, tr.interval_scales(plan.t))
        return tr.pack(durations, X, Xc, Ubar)

    def _violation(self, tr: Transcription, w: np.ndarray, par: np.ndarray,
                   lbw: np.ndarray, ubw: np.ndarray) -> float:
        g = np.asarray(tr.funcs["g"](tr.to_nlp(w), par)).ravel()
        vg = np.maximum(tr.lbg - g, 0.0).max(initial=0.0) + 0.0
        vg = max(vg, np.maximum(g - tr.ubg, 0.0).max(initial=0.0))
        vx = max(np.maximum(lbw - w, 0.0).max(), np.maximum(w - ubw, 0.0).max())
        v = max(vg, vx)
        return float(v) if np.isfinite(v) else float("inf")

    def _make_plan(self, tr: Transcription, req: PlanRequest, w: np.ndarray, par: np.ndarray,
                   lbw: np.ndarray, ubw: np.ndarray) -> Plan:
        parts = tr.unpack(w)
        T = parts["durations"]
        X, Xc = parts["X"], parts["Xc"]
        u = parts["Ubar"] * self.robot.u_max
        t = tr.knot_times(T, parts.get("s"))
        n = tr.n_joints
        colloc = np.concatenate([X[:-1, None, :], Xc], axis=1)        # (N, d+1, 2n)
        plan = Plan(
            status="pending", message="", task=req.task, payload_kg=req.payload,
            t=t, q=X[:, :n].copy(), qd=X[:, n:].copy(), u=u if tr.torque == "linear" else np.vstack([u, u[-1:]]),
            colloc_tau=tr.tau.copy(), colloc_q=colloc[:, :, :n].copy(), colloc_qd=colloc[:, :, n:].copy(),
            request=req.to_dict(), torque_interpolation=tr.torque, release_index=tr.release_knot,
        )
        plan.max_constraint_violation = self._violation(tr, w, par, lbw, ubw)
        if not np.all(np.isfinite(w)):
            plan.interval_error_q_rad = plan.interval_error_qd_rad_s = float("inf")
            plan.limit_violation = float("inf")
            return plan
        f_ext = np.array(req.external_force_n, dtype=float) if tr.external_force else None
        plan.interval_error_q_rad, plan.interval_error_qd_rad_s = interval_error(plan, self.robot,
                                                                                 external_force_n=f_ext)
        dense = plan.dense()
        plan.limit_violation, self._limit_where = limit_excess(
            {**dense, "udot": plan.torque_rate_many(dense["t"] + plan.t[0])}, self.robot)
        plan.metrics = compute_metrics(plan, dense, req, self.robot)
        if req.phases is not None:
            plan.metrics["phases"] = phases.phase_report(plan, req, self.robot)
        return plan


def _return_status(name: str, stats: dict[str, Any]) -> str:
    """The solver's return status as text (fatrop reports a number: 0 is success)."""
    status = str(stats.get("return_status", "unknown"))
    if name.startswith("fatrop"):
        return "Solve_Succeeded" if status == "0" else f"not converged (return flag {status})"
    return status


def _rk4_step(robot: Arm, with_force: bool = False) -> ca.Function:
    """One RK4 step of the true dynamics, x = [q, qd], torque u0 + t du over the step (with
    ``with_force`` plus the joint torques J(q)' f of a constant force f on the EE, one more input).
    A planar arm: its hand model's forward dynamics, expanded; a spatial arm: M and the bias from
    the generic RNEA with a numeric linear solve (MX: no symbolic 7 x 7 inverse)."""
    model = planner_model(robot)
    n = robot.n_joints
    x: Any
    u0: Any
    du: Any
    dt: Any
    m: Any
    fe: Any
    if isinstance(robot, SpatialArm):
        x = ca.MX.sym("x", 2 * n)
        u0, du = ca.MX.sym("u0", n), ca.MX.sym("du", n)
        dt, m = ca.MX.sym("dt"), ca.MX.sym("m")
        fe = ca.MX.sym("f_ext", 3)

        def f(xx: Any, uu: Any) -> Any:
            M = model.mass(xx[:n], m)
            tau = uu + model.jac(xx[:n]).T @ fe if with_force else uu
            return ca.vertcat(xx[n:], ca.solve(M, tau - model.bias(xx[:n], xx[n:], m)))
    else:
        x = ca.SX.sym("x", 2 * n)
        u0 = ca.SX.sym("u0", n)
        du = ca.SX.sym("du", n)      # torque rate, Nm/s
        dt = ca.SX.sym("dt")
        m = ca.SX.sym("m")
        fe = ca.SX.sym("f_ext", 2)

        def f(xx: Any, uu: Any) -> Any:
            tau = uu + model.jac(xx[:n]).T @ fe if with_force else uu
            return ca.vertcat(xx[n:], model.forward_dynamics(xx[:n], xx[n:], tau, m))

    k1 = f(x, u0)
    k2 = f(x + dt / 2 * k1, u0 + dt / 2 * du)
    k3 = f(x + dt / 2 * k2, u0 + dt / 2 * du)
    k4 = f(x + dt * k3, u0 + dt * du)
    inputs = [x, u0, du, dt, m] + ([fe] if with_force else [])
    rk4 = ca.Function("rk4", inputs, [x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    return rk4 if isinstance(robot, SpatialArm) else rk4.expand()


_RK4_CACHE: dict[Any, ca.Function] = {}


def interval_error(plan: Plan, robot: Any = REFERENCE_ROBOT,
                   dt_s: float = INTERVAL_CHECK_DT_S,
                   external_force_n: Any = None) -> tuple[float, float]:
    """Largest knot-to-knot gap between the plan and RK4 of the true dynamics (rad, rad/s).

    Every interval is integrated from its own knot under its planned torque (linear between
    the knots or constant, as the plan's ``torque_interpolation``), with the step
    ``h / ceil(h / dt_s)``; all intervals advance together (one mapped CasADi call per step).
    ``robot``: any robot the planner takes (sizes from its joint count). ``external_force_n``:
    a constant force on the EE in the true dynamics (a plan made with it in its dynamics), N.
    """
    robot = planner_robot(robot)
    n = robot.n_joints
    N = len(plan.t) - 1
    h = np.diff(plan.t)
    n_steps = int(np.ceil(h.max() / dt_s))
    step = h / n_steps
    force = () if external_force_n is None else (np.asarray(external_force_n, dtype=float),)
    key = (robot, bool(force))
    if key not in _RK4_CACHE:
        if len(_RK4_CACHE) > 8:
            _RK4_CACHE.clear()
        _RK4_CACHE[key] = _rk4_step(robot, bool(force))
    rk4_map = _RK4_CACHE[key].map(N)
    xs = np.hstack([plan.q[:-1], plan.qd[:-1]]).T           # (2n, N)
    us = plan.u[:-1].T.copy()
    if plan.torque_interpolation == "linear":
        rate = (np.diff(plan.u, axis=0) / h[:, None]).T
    else:
        rate = np.zeros_like(us)
    for _ in range(n_steps):
        xs = np.asarray(rk4_map(xs, us, rate, step[None, :], plan.payload_kg, *force))
        us = us + rate * step[None, :]
    target = np.hstack([plan.q[1:], plan.qd[1:]]).T
    err = np.abs(xs - target)
    if not np.all(np.isfinite(err)):
        return float("inf"), float("inf")
    return float(err[:n].max()), float(err[n:].max())


def limit_violation(dense: dict[str, np.ndarray], robot: Any = REFERENCE_ROBOT) -> float:
    """Largest excess of the dense plan over a limit (0 if none); see :func:`limit_excess`."""
    return limit_excess(dense, robot)[0]


def motor_speed(dense: dict[str, np.ndarray], robot: Any = REFERENCE_ROBOT) -> np.ndarray:
    """Joint-side motor speed of dense samples, w = qd + u'/k (the spring winds at the torque rate
    ``dense["udot"]``; without it, w = qd)."""
    if "udot" not in dense:
        return np.asarray(dense["qd"], dtype=float)
    k = np.array([a.spring_stiffness_nm_rad for a in robot.actuators])
    return np.asarray(dense["qd"], dtype=float) + np.asarray(dense["udot"], dtype=float) / k


def limit_excess(dense: dict[str, np.ndarray], robot: Any = REFERENCE_ROBOT) -> tuple[float, str]:
    """Largest excess over a limit and which one ("joint 2 speed at t = 1.234 s").

    Joint range excess is in rad beyond ``RANGE_TOL_RAD`` (relative to 1 rad); speed and
    torque excess relative to their caps; the actuator envelope (``purpose_robot.envelope``, at
    the motor speed :func:`motor_speed` and the acceleration qdd) relative to the peak torque.
    Any robot (per joint of its actuators and limits).
    """
    robot = planner_robot(robot)
    peak = np.array([a.peak_torque_nm for a in robot.actuators])
    checks = {
        "range": np.maximum(dense["q"] - robot.q_max, robot.q_min - dense["q"]) - RANGE_TOL_RAD,
        "speed": np.abs(dense["qd"]) / robot.qd_max - 1.0,
        "torque": np.abs(dense["u"]) / robot.u_max - 1.0,
    }
    if "qdd" in dense:
        checks["actuator envelope"] = envelope_excess(robot, dense["u"], motor_speed(dense, robot),
                                                      dense["qdd"]) / peak
    worst, where = 0.0, ""
    for name, excess in checks.items():
        if not np.all(np.isfinite(excess)):
            return float("inf"), f"non-finite {name}"
        k, j = np.unravel_index(np.argmax(excess), excess.shape)
        if excess[k, j] > worst:
            worst, where = float(excess[k, j]), f"joint {j + 1} {name} at t = {dense['t'][k]:.3f} s"
    return worst, where


def _torque_rms(plan: Plan) -> np.ndarray:
    """(n,) RMS over the plan of its torque as interpolated (exact for linear and constant)."""
    u0, h = plan.u[:-1], np.diff(plan.t)
    if plan.torque_interpolation == "linear":
        u1 = plan.u[1:]
        sq = (u0**2 + u0 * u1 + u1**2) / 3.0
    else:
        sq = u0**2
    return np.sqrt((h[:, None] * sq).sum(axis=0) / plan.duration_s)


def compute_metrics(plan: Plan, dense: dict[str, np.ndarray], req: PlanRequest, robot: Any) -> dict[str, Any]:
    """The paper's figures of a plan (units in the key names).

    Fast task: ``release`` = {time_s, speed_mps, angle_deg} of the EE at the release knot, next
    to two bounds computed without the solver: ``speed_cap_limit_mps`` (the speed caps alone)
    and ``release_speed_bound_mps`` (the caps and the actuator envelope,
    :func:`release_speed_bound`); ``ee_final_*`` is where the plan ends (at rest after braking).
    Positions and velocities have the robot's task-space size (2 planar, 3 spatial); a spatial
    arm's release ``angle_deg`` is its elevation above the horizontal and
    ``direction_error_deg`` its angle from the requested release direction.
    """
    robot = planner_robot(robot)
    model = planner_model(robot)
    n = robot.n_joints
    T = plan.duration_s
    rms_joint = _torque_rms(plan)
    p_F = np.asarray(model.fk(plan.q[-1])).ravel()
    pd_F = np.asarray(model.ee_velocity(plan.q[-1], plan.qd[-1])).ravel()
    # Smallest singular value of J along the plan: ~0 where the arm passes a singular pose.
    sig_min = min(float(np.linalg.svd(np.asarray(model.jac(q)), compute_uv=False)[-1]) for q in dense["q"][::10])
    if isinstance(robot, SpatialArm):
        # straight out horizontally: the payload at the reach bound, joint 2's lever arm
        naive_hold = float(req.payload * robot.gravity_mps2 * robot.lever_arms_m[1]
                           + abs(np.asarray(model.gravity(plan.q[-1], 0.0)).ravel()[1]))
    else:
        hold_q = np.array([math.pi / 2] + [0.0] * (n - 1))  # straight out horizontally
        naive_hold = float(abs(np.asarray(model.gravity(hold_q, req.payload)).ravel()[0]))
    metrics: dict[str, Any] = {
        "duration_s": T,
        "peak_abs_torque_nm": np.abs(plan.u).max(axis=0).tolist(),
        "rms_torque_nm": float(np.sqrt(np.mean(rms_joint**2))),
        "rms_torque_per_joint_nm": rms_joint.tolist(),
        "ee_final_position_m": p_F.tolist(),
        "ee_final_velocity_mps": pd_F.tolist(),
        "ee_final_speed_mps": _norm(pd_F),
        "peak_abs_speed_rad_s": np.abs(dense["qd"]).max(axis=0).tolist(),
        "min_jacobian_singular_value_m": sig_min,
        "naive_horizontal_hold_torque_nm": naive_hold,
    }
    spatial = isinstance(robot, SpatialArm)
    if req.task != "fast":
        metrics["target_error_m"] = _norm(p_F - np.array(req.target))
    else:
        k = len(plan.t) - 1 if plan.release_index is None else plan.release_index
        pd_r = np.asarray(model.ee_velocity(plan.q[k], plan.qd[k])).ravel()
        if spatial:
            r_dir = np.asarray(req.release_direction, dtype=float)
            direction: Any = tuple(float(x) for x in r_dir / np.linalg.norm(r_dir))
            angle = math.degrees(math.atan2(pd_r[2], float(np.hypot(pd_r[0], pd_r[1]))))
        else:
            direction = (1 / math.sqrt(2), 1 / math.sqrt(2))
            angle = math.degrees(math.atan2(pd_r[1], pd_r[0]))
        metrics["release"] = {"time_s": float(plan.t[k] - plan.t[0]), "speed_mps": _norm(pd_r),
                              "angle_deg": float(angle),
                              "position_m": np.asarray(model.fk(plan.q[k])).ravel().tolist(),
                              "velocity_mps": pd_r.tolist()}
        if spatial:
            cos = float(np.dot(pd_r, direction) / max(float(np.linalg.norm(pd_r)), 1e-12))
            metrics["release"]["direction_error_deg"] = float(math.degrees(math.acos(min(1.0, max(-1.0, cos)))))
        metrics["speed_cap_limit_mps"] = max_ee_speed_along(direction, robot)
        metrics["release_speed_bound_mps"] = release_speed_bound(direction, robot)
        metrics["release_pose_speed_limit_mps"] = pose_speed_limit(direction, plan.q[k], robot)
        if spatial:
            metrics["ee_final_direction_deg"] = float(math.degrees(math.atan2(pd_F[2], float(np.hypot(*pd_F[:2])))))
        else:
            metrics["ee_final_direction_deg"] = float(math.degrees(math.atan2(pd_F[1], pd_F[0])))
    return metrics


def _norm(v: np.ndarray) -> float:
    """|v|: hypot in 2-D (the reference arm's metrics as before), the 2-norm otherwise."""
    v = np.asarray(v, dtype=float).ravel()
    return float(np.hypot(*v)) if len(v) == 2 else float(np.linalg.norm(v))


def max_ee_speed_along(v: tuple[float, ...], robot: Any = REFERENCE_ROBOT) -> float:
    """Largest EE speed along unit v the speed caps allow over all poses: sum_i |v.J_i| qd_max_i.

    Fully extended perpendicular to v every column of J is perpendicular to v with the longest
    lever arms, which gives the 5.16 m/s of robot-model.md. (A spatial arm: its lever-arm bounds,
    ``SpatialArm.lever_arms_m``, so an upper bound.)
    """
    robot = planner_robot(robot)
    lever = lever_arms(robot)  # distance from joint i to the EE, extended
    return float(np.sum(lever * robot.qd_max))


def release_speed_bound(v: tuple[float, ...], robot: Any = REFERENCE_ROBOT) -> float:
    """Largest EE speed along unit v that the speed caps and the actuator envelope allow, over
    all poses: sum_i lever_i min(qd_max_i, w0_i), computed without the solver.

    w0_i is the speed at which the envelope (``purpose_robot.envelope``, rows (3)) leaves joint i
    no motoring torque at all, (peak - Coulomb) / (viscous + peak / no_load): beyond it the motor
    can only brake, so no joint of this arm is driven faster in a plan that respects the envelope
    (3.81 / 3.81 / 6.12 rad/s here). As :func:`max_ee_speed_along`, a kinematic relaxation: the
    envelope bounds torque at speed, and since w0 lies above every cap it does not lower the
    caps' 5.16 m/s. What it costs is dynamic (where the arm can be at its caps), which no
    pointwise bound sees; ``compute_metrics`` adds ``release_pose_speed_limit_mps``, the caps'
    limit at the plan's own release pose.
    """
    robot = planner_robot(robot)
    lever = lever_arms(robot)
    w0 = np.array([(a.peak_torque_nm - a.gear_coulomb_nm) / (a.gear_viscous_nms_rad + slope_nm_s(a))
                   for a in robot.actuators])
    return float(np.sum(lever * np.minimum(robot.qd_max, w0)))


def pose_speed_limit(v: tuple[float, ...], q: np.ndarray, robot: Any = REFERENCE_ROBOT) -> float:
    """Largest EE speed along unit v the speed caps allow at the pose q: sum_i |v.J_i(q)| qd_max_i."""
    robot = planner_robot(robot)
    J = np.asarray(planner_model(robot).jac(q))
    return float(np.sum(np.abs(np.asarray(v) @ J) * robot.qd_max))


__all__ = ["Planner", "PlanRequest", "PlannerOptions", "InvalidRequest", "interval_error",
           "limit_violation", "compute_metrics", "max_ee_speed_along", "release_speed_bound", "pose_speed_limit"]


def _not_taken(passes: list[dict[str, Any]], status: str) -> list[dict[str, Any]]:
    """``passes`` of a step whose plan was not taken (``status``: why)."""
    return [{**p, "status": f"{p['status']}; not taken ({status})", "success": False} for p in passes]


def _prefixed(plan: Plan, before: list[dict[str, Any]], spent_s: float,
              after: list[dict[str, Any]] | None = None) -> Plan:
    """``plan`` with the passes of the steps before it (and after it, not taken) in its report."""
    after = after or []
    plan.passes = before + plan.passes + after
    plan.iterations = sum(p["iterations"] for p in plan.passes)
    plan.solve_time_s += spent_s + sum(float(p.get("time_s", 0.0)) for p in after)
    return plan
