"""Planning requests, task weights (Table I) and planner options, validated at the boundary."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from functools import lru_cache
from typing import Any

import numpy as np

from purpose_planner.arm import (
    Arm,
    default_payload_kg,
    default_start_q,
    default_target,
    is_spatial,
    planner_model,
    planner_robot,
    reach_centre,
    task_dims,
)
from purpose_planner.errors import InfeasibleTarget, InvalidRequest
from purpose_robot.description import (
    HANGING_Q,
    PAYLOAD_MAX_KG,
    REFERENCE_ROBOT,
    TASK_PAYLOAD_KG,
    UPRIGHT_TARGET_M,
    Robot,
)

TASKS = ("strong", "fast", "blend")
ROUTES = ("paper", "near_optimal")   # PlannerOptions.route
GRID_MIN, GRID_MAX = 3, 80          # above 80 intervals a solve takes tens of seconds
DEGREE_MIN, DEGREE_MAX = 2, 8
GUESS_DURATION_RANGE_S = (0.3, 30.0)  # an initial guess's duration (the solver bounds it further)
# Disturbance margin: the smallest singular value of J (m, EE displacement per rad) a plan keeps.
# The largest this arm reaches anywhere is 0.32 m (a random search of the joint range), so a
# margin above 0.3 m is refused as unreachable rather than left to the solver to fail on.
FORCE_MARGIN_RANGE_M = (0.0, 0.3)
# The motion direction of the velocity pose term (collocation.DIRECTION_MODES).
DIRECTION_MODES = ("next_point", "toward_target")
# Phases (a request's "phases"): how many, intervals per phase, duration bounds (s), end kinds.
MAX_PHASES = 6
PHASE_GRID_RANGE = (2, 40)
PHASE_DURATION_RANGE_S = (0.1, 30.0)
PHASE_END_TYPES = ("rest", "via", "release")
MAX_JOINTS = 64                # the largest joint count a request's vectors may have (the schemas' 1..64)
RELEASE_SPEED_MAX_MPS = 5.16   # the speed caps' bound over all poses (planner.max_ee_speed_along)
FULL_REACH_MARGIN_M = 1e-3     # a phase target closer to full reach: its end-point rows are degenerate


@dataclass(frozen=True)
class Weights:
    """Cost weights of eqs. (6)-(8) (Table I). Units make each term a cost per second.

    Attributes:
        R_t: duration weight (1/s).
        R_u: diagonal torque weights (1/(Nm^2 s)), u' diag(R_u) u.
        R_v: final-speed weight of eq. (7), R_v / (pd' pd) (m^2/s^2).
        R_pf: "strong pose on demand" weight, R_pf ubar' ubar / beta (eqs. 6, 8).
        R_pv: "fast pose on demand" weight, R_pv qdbar' qdbar / alpha (eqs. 7, 8).
    """

    R_t: float = 5.0
    R_u: tuple[float, ...] = (5.0, 5.0, 5.0)
    R_v: float = 0.0
    R_pf: float = 0.0
    R_pv: float = 0.0

    def as_vector(self) -> list[float]:
        return [self.R_t, *self.R_u, self.R_v, self.R_pf, self.R_pv]


# Table I of the paper: the defaults of the three reference tasks.
TABLE_I: dict[str, Weights] = {
    "strong": Weights(R_pf=50.0),
    "fast": Weights(R_v=1e6, R_pv=50.0),
    "blend": Weights(R_pf=1000.0, R_pv=1000.0),
}


@dataclass(frozen=True)
class PlannerOptions:
    """Transcription and solver options (one object per algorithm).

    Attributes:
        degree: Legendre collocation degree per interval (state polynomial of that degree,
            torque linear or constant per interval, see ``torque_interpolation``). 5 keeps the
            20-interval plans within 0.01 rad and 0.1 rad/s of the true dynamics (see README).
        passes: solver passes in order. Default ("fatrop", "sqp"): the interior-point pass
            (fatrop, which exploits the stage structure of the collocation NLP with a Riccati
            recursion; IPOPT's algorithm, 1.1-4x faster than IPOPT + MUMPS here), then the paper's
            second pass, CasADi's SQP with the structure-exploiting QP solver HPIPM,
            warm-started from the first (it stops at once when the first pass converged to
            ``tol``; capped at ``sqp_max_iter`` iterations). ("ipopt", "sqp") uses IPOPT first.
        fallback: pass run from the initial guess when the first pass fails (None: none).
        fatrop_max_iter, ipopt_max_iter, sqp_max_iter: iteration caps per pass. fatrop's is low
            (the reference tasks take 50-75 iterations) so that, where it stalls, the IPOPT
            fallback starts after seconds, not after 3000 iterations.
        tol: interior-point convergence tolerance.
        warm_tol: the warm re-solve's tolerance. Looser than ``tol``: re-planning takes 15-25 %
            fewer iterations at 1e-5 than at 1e-7 and the objective moves by about 1e-5 relative
            (measured on the bench's 2 cm moves); constraints, accuracy and limits are checked
            as for every plan.
        warm_max_iter: iteration cap of the warm re-solve (the bench's take 10-26): a warm
            start that has not converged by then is a bad start, and the cold pass runs instead.
        min_duration_s, max_duration_s: bounds on the free duration tF - t0 (the fast task's
            throw). 3.5 s: with the torque linear between knots strong's and blend's costs fall
            slowly with the duration, and on 20 intervals plans of 5 s (0.25 s intervals) rode a
            range bound or the upright pose between collocation points, missing the true dynamics
            by 1.5-2 rad/s over an interval ("inaccurate"), while fatrop often stalled on the flat
            cost (measured, docs/planner.md). A request's ``max_duration_s`` overrides it (with
            a finer grid for longer plans).
        speed_eps_m2_s2: regulariser of R_v / (pd' pd + eps) in eq. (7) (finite at rest).
        direction_eps_m: regulariser of the motion-direction normalisation (m).
        full_reach_tol_m: a target this close to full reach is taken as the extended pose
            (the end-point constraint p(x_F) = p_target is degenerate there).
        limit_tol: tolerance of the limit check on the 1 ms dense plan (relative to the caps;
            rad for the joint range).
        max_interval_error_q_rad, max_interval_error_qd_rad_s: a plan whose interval error
            (RK4 of the true dynamics vs the next knot) exceeds these is "inaccurate", not "ok".
        speed_margin: the NLP keeps the planned speeds within (1 - speed_margin) of the caps
            (headroom for the tracker's feedback).
        compiled: compile the fatrop passes' NLP functions to C with gcc and cache the solvers
            on disk (``cache_dir``, default ``$PURPOSE_CACHE_DIR`` or ``~/.cache/purpose``): each
            iteration 1.5-2x faster; the first use of a problem structure compiles for 2-4 min,
            later processes load it in about a second. Off by default (needs gcc).
        cache_dir: folder of the compiled solvers (None: the default above).
        solver_log: the uncompiled passes write their iteration log to ``sys.stdout`` (fatrop and
            IPOPT print level 5, sqpmethod's rows), for ``purpose_planner.progress`` to read.
        initial_duration_s: duration of the strong / blend initial guess (s); other values
            find other local optima (``bench/bench_blend_vs_strong.py``).
        torque_interpolation: "linear" (default): the torque is continuous, linear between the
            knots (a first-order hold), starting from the hold torque g(q_0) and, at rest at the
            end, ending at g(q_N); "constant": one torque per interval (steps at the knots).
            Chosen by measurement on the simulated SEA arm (``docs/planner.md``).
        envelope_margin: headroom below the actuators' torque-speed envelope
            (``purpose_robot.envelope``) as a fraction of each joint's peak torque, for the
            tracker's feedback on top of the plan (0.05: 6 / 6 / 3.5 Nm).
        brake_grid: intervals of the fast task's braking after the release (0: the plan ends
            at the release, at full speed, as the paper's).
        brake_duration_s: bounds (s) of the braking phase's free duration.
        end_torque_weight: with linear torque, cost per (u / u_max)^2 of the difference between
            the plan's first torque and the hold torque g(q_0), and (plans ending at rest)
            between its last torque and g(q_N): the hand-over to and from the hold without a
            step (1e4: a 1 Nm step costs about as much as 0.5 s of the duration weight).
        pose_quadrature: where the pose terms are evaluated: "knot" (default, the paper's: at
            each grid point, h R_p(x_k, u_k) / G(x_k)) or "collocation" (Gauss quadrature at the
            d Legendre points of every interval, the torque interpolated, the motion direction the
            EE velocity's). The knot rule is exploited between the knots on blend (the default
            plan's pose terms integrated on its interpolant are 23 % above their knot sum);
            "collocation" plans blend 15 % lower in the integrated cost, in fewer iterations
            (docs/planner.md, "Plans near the optimum").
        free_intervals: free interval lengths, (s_min, s_max): interval k of a phase of N_p
            intervals and duration T_p lasts h_k = (T_p / N_p) s_k, s_k a decision variable in
            [s_min, s_max] with sum s_k = N_p (so the duration stays T_p): the solver places the
            knots (the linear torque's pieces) where they lower the cost. None (default): equal
            intervals, the NLP of before bit for bit. Not with phases; the re-planning keeps
            equal intervals (docs/planner.md, "Plans near the optimum").
        route: how a plan is made. "paper" (default here, the paper's transcription: the
            request's grid at ``degree``; the re-planner's). "near_optimal" (the planner node's
            and the CLI's default): per task (``planner.NEAR_OPTIMAL_ROUTE``) a finer grid whose
            cost is within 2 % of the grid-converged optimum on the 11 problems measured: strong
            and fast refine the paper's plan on twice the intervals (degree 4 / 3), blend solves
            1.5 times the intervals cold (degree 3); a warm re-solve of such a plan stays on its
            grid (docs/planner.md, "The near-optimal route"). Only for a request on the default
            grid with no degree, without phases, on a planar 3-joint arm; others: "paper".
    """

    degree: int = 5
    passes: tuple[str, ...] = ("fatrop", "sqp")
    fallback: str | None = "ipopt"
    fatrop_max_iter: int = 400
    ipopt_max_iter: int = 3000
    sqp_max_iter: int = 5
    tol: float = 1e-7
    warm_tol: float = 1e-5
    warm_max_iter: int = 60
    min_duration_s: float = 0.3
    max_duration_s: float = 3.5
    speed_eps_m2_s2: float = 1e-2
    direction_eps_m: float = 1e-3
    full_reach_tol_m: float = 1e-3
    limit_tol: float = 1e-3
    max_interval_error_q_rad: float = 0.01
    max_interval_error_qd_rad_s: float = 0.1
    speed_margin: float = 0.01
    initial_duration_s: float = 3.0
    compiled: bool = False
    cache_dir: str | None = None
    solver_log: bool = False
    torque_interpolation: str = "linear"
    envelope_margin: float = 0.05
    brake_grid: int = 6
    brake_duration_s: tuple[float, float] = (0.1, 1.0)
    end_torque_weight: float = 1e4
    pose_quadrature: str = "knot"
    free_intervals: tuple[float, float] | None = None
    route: str = "paper"


@dataclass(frozen=True)
class InitialGuess:
    """The first pass's initial guess, a path in joint space (None fields: the task's default).

    q(s) = start + s (final_q - start) + sin(pi s) [0, b2, b3], s in [0, 1], over duration_s.
    Speeds: zero for strong and blend (the paper's guess), the path's own for fast; torques zero.

    Attributes:
        final_q_rad: where the path ends. Default: strong, blend: the upright pose [pi, 0, 0] for
            the upright target (a pose reaching the target otherwise); fast: the release pose.
            At a full-reach target the end pose is fixed (extended): its joint 1 angle is then
            the extended one nearest final_q_rad[0] (pi or -pi for the upright target).
        bend_rad: (b2, b3), extra bend of joints 2 and 3 at mid-path. Default (0, 0). (The
            fast task's default guess adds a backswing of joint 1, see ``Planner._initial_guess``.)
        duration_s: duration of the guess. Default ``PlannerOptions.initial_duration_s``
            (strong, blend), 3.0 s (fast, its throw).

    The costs have several local optima; other guesses find other ones (see README, "What the
    plans show", and ``bench/bench_blend_vs_strong.py``).
    """

    final_q_rad: tuple[float, ...] | None = None
    bend_rad: tuple[float, ...] | None = None
    duration_s: float | None = None

    def validated(self, robot: Arm) -> InitialGuess:
        lo, hi = GUESS_DURATION_RANGE_S
        n = robot.n_joints
        if self.final_q_rad is not None:
            q = _vector("initial_guess.final_q_rad", self.final_q_rad, n)
            # a guess is clipped into the bounds anyway; the tolerance admits a rounded pi
            if np.any(q < robot.q_min - 1e-3) or np.any(q > robot.q_max + 1e-3):
                raise InvalidRequest(f"initial_guess.final_q_rad: {q.tolist()} is outside the joint range "
                                     f"[{robot.q_min.tolist()}, {robot.q_max.tolist()}]")
        if self.bend_rad is not None:
            b = _vector("initial_guess.bend_rad", self.bend_rad, n - 1)
            if np.any(np.abs(b) > math.pi):
                raise InvalidRequest(f"initial_guess.bend_rad: {b.tolist()} exceeds pi in magnitude")
        if self.duration_s is not None:
            _finite("initial_guess.duration_s", self.duration_s)
            if not lo <= self.duration_s <= hi:
                raise InvalidRequest(f"initial_guess.duration_s: {self.duration_s} s is outside [{lo}, {hi}] s")
        return self

    @staticmethod
    def from_dict(d: Any) -> InitialGuess:
        if not isinstance(d, dict):
            raise InvalidRequest("initial_guess: expected an object")
        unknown = sorted(set(d) - {"final_q_rad", "bend_rad", "duration_s"})
        if unknown:
            raise InvalidRequest(f"initial_guess.{unknown[0]}: unknown field")
        kw: dict[str, Any] = {}
        if d.get("final_q_rad") is not None:
            kw["final_q_rad"] = tuple(_vector_of("initial_guess.final_q_rad", d["final_q_rad"], 1, MAX_JOINTS).tolist())
        if d.get("bend_rad") is not None:
            kw["bend_rad"] = tuple(_vector_of("initial_guess.bend_rad", d["bend_rad"], 1, MAX_JOINTS - 1).tolist())
        if d.get("duration_s") is not None:
            kw["duration_s"] = _finite("initial_guess.duration_s", d["duration_s"])
        return InitialGuess(**kw)

    def to_dict(self) -> dict[str, Any]:
        return {"final_q_rad": None if self.final_q_rad is None else list(map(float, self.final_q_rad)),
                "bend_rad": None if self.bend_rad is None else list(map(float, self.bend_rad)),
                "duration_s": self.duration_s}


@dataclass(frozen=True)
class PhaseEnd:
    """How a phase ends. type: "rest" (the EE at ``target_m``, at rest), "via" (the EE at
    ``target_m`` at any speed) or "release" (the EE velocity along ``angle_deg`` from +x, at
    ``speed_mps`` if given, else as fast as the phase's R_v makes it; the braking to rest follows,
    as in the fast task; only the last phase). A spatial arm: ``target_m`` (x, y, z) and the
    release along the unit ``direction`` (x, y, z) instead of ``angle_deg``."""

    type: str = "rest"
    target_m: tuple[float, ...] | None = None
    angle_deg: float | None = None
    speed_mps: float | None = None
    direction: tuple[float, ...] | None = None

    @staticmethod
    def from_dict(d: Any, where: str) -> PhaseEnd:
        if not isinstance(d, dict):
            raise InvalidRequest(f"{where}: expected an object")
        unknown = sorted(set(d) - {"type", "target_m", "angle_deg", "speed_mps", "direction"})
        if unknown:
            raise InvalidRequest(f"{where}.{unknown[0]}: unknown field")
        kind = d.get("type")
        if kind not in PHASE_END_TYPES:
            raise InvalidRequest(f"{where}.type: expected one of {', '.join(PHASE_END_TYPES)}, got {kind!r}")
        kw: dict[str, Any] = {"type": kind}
        for key in ("target_m", "direction"):   # 2 (planar) or 3 (spatial) numbers, sized by the robot later
            if d.get(key) is not None:
                x = d[key]
                size = 3 if isinstance(x, list | tuple) and len(x) == 3 else 2
                kw[key] = tuple(_vector(f"{where}.{key}", x, size).tolist())
        for key in ("angle_deg", "speed_mps"):
            if d.get(key) is not None:
                kw[key] = _finite(f"{where}.{key}", d[key])
        return PhaseEnd(**kw)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"type": self.type}
        if self.target_m is not None:
            out["target_m"] = list(map(float, self.target_m))
        if self.angle_deg is not None:
            out["angle_deg"] = float(self.angle_deg)
        if self.speed_mps is not None:
            out["speed_mps"] = float(self.speed_mps)
        if self.direction is not None:
            out["direction"] = list(map(float, self.direction))
        return out


@dataclass(frozen=True)
class Phase:
    """One stage of a multi-phase request, with its own purpose (the paper's discussion:
    "different pose weights for each stage based on force/velocity priority").

    Attributes:
        task: the pose terms and default weights of its intervals: "strong", "fast" or "blend".
        end: its end condition (:class:`PhaseEnd`).
        weights: explicit weights (None: Table I of ``task``; given fields override them).
        grid: its collocation intervals.
        duration_s: (min, max) of its free duration, s.
        initial_guess: its part of the first pass's guess (end pose, bend, duration).
    """

    task: str = "strong"
    end: PhaseEnd = PhaseEnd()
    weights: Weights | None = None
    grid: int = 10
    duration_s: tuple[float, float] = (0.3, 3.5)
    initial_guess: InitialGuess | None = None

    @property
    def task_weights(self) -> Weights:
        return TABLE_I[self.task] if self.weights is None else self.weights

    @staticmethod
    def from_dict(d: Any, where: str) -> Phase:
        if not isinstance(d, dict):
            raise InvalidRequest(f"{where}: expected an object")
        unknown = sorted(set(d) - {"task", "end", "weights", "grid", "duration_s", "initial_guess"})
        if unknown:
            raise InvalidRequest(f"{where}.{unknown[0]}: unknown field")
        kw: dict[str, Any] = {}
        task = d.get("task", "strong")
        if not isinstance(task, str) or task not in TASKS:
            raise InvalidRequest(f"{where}.task: expected one of {', '.join(TASKS)}, got {task!r}")
        kw["task"] = task
        if "end" not in d:
            raise InvalidRequest(f"{where}.end: missing (how the phase ends: rest, via or release)")
        kw["end"] = PhaseEnd.from_dict(d["end"], f"{where}.end")
        if d.get("weights") is not None:
            kw["weights"] = _weights_from_dict(d["weights"], TABLE_I[task], f"{where}.weights")
        if "grid" in d:
            kw["grid"] = d["grid"]
        if d.get("duration_s") is not None:
            kw["duration_s"] = tuple(_vector(f"{where}.duration_s", d["duration_s"], 2).tolist())
        if d.get("initial_guess") is not None:
            try:
                kw["initial_guess"] = InitialGuess.from_dict(d["initial_guess"])
            except InvalidRequest as exc:
                raise InvalidRequest(f"{where}.{exc}") from exc
        return Phase(**kw)

    def to_dict(self) -> dict[str, Any]:
        return {"task": self.task, "end": self.end.to_dict(), "weights": asdict(self.task_weights),
                "grid": int(self.grid), "duration_s": list(map(float, self.duration_s)),
                "initial_guess": None if self.initial_guess is None else self.initial_guess.to_dict()}

    def validate(self, where: str, robot: Arm, last: bool) -> None:
        if self.task not in TASKS:
            raise InvalidRequest(f"{where}.task: expected one of {', '.join(TASKS)}, got {self.task!r}")
        lo, hi = PHASE_GRID_RANGE
        if isinstance(self.grid, bool) or not isinstance(self.grid, int | np.integer) or not lo <= self.grid <= hi:
            raise InvalidRequest(f"{where}.grid: expected an integer in [{lo}, {hi}], got {self.grid!r}")
        dur = _vector(f"{where}.duration_s", self.duration_s, 2)
        dlo, dhi = PHASE_DURATION_RANGE_S
        if not dlo <= dur[0] <= dur[1] <= dhi:
            raise InvalidRequest(f"{where}.duration_s: expected [min, max] with {dlo} <= min <= max <= {dhi} s, "
                                 f"got {dur.tolist()}")
        if self.initial_guess is not None:
            try:
                self.initial_guess.validated(robot)
            except InvalidRequest as exc:
                raise InvalidRequest(f"{where}.{exc}") from exc
        _sized(f"{where}.weights.R_u", self.task_weights.R_u, robot.n_joints, robot)
        for name, value in asdict(self.task_weights).items():
            for x in np.atleast_1d(value):
                _finite(f"{where}.weights.{name}", x)
                if x < 0:
                    raise InvalidRequest(f"{where}.weights.{name}: must be >= 0, got {x}")
        end = self.end
        if not isinstance(end, PhaseEnd) or end.type not in PHASE_END_TYPES:
            raise InvalidRequest(f"{where}.end.type: expected one of {', '.join(PHASE_END_TYPES)}")
        if end.type == "release":
            if not last:
                raise InvalidRequest(f"{where}.end: a release ends the last phase only (the braking to rest "
                                     f"follows it; the payload is not released in the simulator)")
            if end.target_m is not None:
                raise InvalidRequest(f"{where}.end.target_m: a release has a direction (angle_deg), not a target")
            if is_spatial(robot):
                if end.angle_deg is not None:
                    raise InvalidRequest(f"{where}.end.angle_deg: a spatial arm's release takes its direction as "
                                         f"direction (x, y, z), not an angle in a plane")
                if end.direction is None:
                    raise InvalidRequest(f"{where}.end.direction: a release needs its direction, a unit (x, y, z)")
                r = _sized(f"{where}.end.direction", end.direction, 3, robot)
                if abs(float(np.linalg.norm(r)) - 1.0) > 1e-6:
                    raise InvalidRequest(f"{where}.end.direction: {r.tolist()} is not a unit vector (norm "
                                         f"{float(np.linalg.norm(r)):.6f})")
            else:
                if end.direction is not None:
                    raise InvalidRequest(f"{where}.end.direction: for a spatial arm; a planar arm's release "
                                         f"direction is angle_deg")
                if end.angle_deg is None:
                    raise InvalidRequest(f"{where}.end.angle_deg: a release needs its direction, deg from +x")
                angle = _finite(f"{where}.end.angle_deg", end.angle_deg)
                if not -180.0 <= angle <= 180.0:
                    raise InvalidRequest(f"{where}.end.angle_deg: {angle} is outside [-180, 180] deg")
            if end.speed_mps is not None:
                v = _finite(f"{where}.end.speed_mps", end.speed_mps)
                cap = release_speed_cap_mps(robot)
                if not 0.0 < v <= cap:
                    raise InvalidRequest(f"{where}.end.speed_mps: {v} m/s is outside (0, {cap}] "
                                         f"m/s (the speed caps allow at most {cap} m/s)")
            return
        if end.direction is not None:
            raise InvalidRequest(f"{where}.end.direction: belongs to a release end, not {end.type!r}")
        if end.angle_deg is not None or end.speed_mps is not None:
            raise InvalidRequest(f"{where}.end: angle_deg and speed_mps belong to a release end, not {end.type!r}")
        D = task_dims(robot)
        if end.target_m is None:
            raise InvalidRequest(f"{where}.end.target_m: a {end.type!r} end needs the EE target "
                                 f"{'(x, y)' if D == 2 else '(x, y, z)'}, m")
        if last and end.type == "via":
            raise InvalidRequest(f"{where}.end: the last phase ends at rest or with a release (the tracker holds "
                                 f"the plan's last pose), not at a via point")
        if D == 2:
            target = _vector(f"{where}.end.target_m", end.target_m, 2)
            dist, base = float(np.hypot(*target)), "base"
        else:
            target = _sized(f"{where}.end.target_m", end.target_m, 3, robot)
            dist, base = float(np.linalg.norm(target - reach_centre(robot))), "first joint"
        if dist > robot.reach_m + 1e-9:
            raise InfeasibleTarget(f"{where}.end.target_m: {target.tolist()} is {dist:.3f} m from the {base}, "
                                   f"beyond the arm's reach of {robot.reach_m:.2f} m")
        if dist >= robot.reach_m - FULL_REACH_MARGIN_M:
            raise InfeasibleTarget(f"{where}.end.target_m: {target.tolist()} is at full reach ({dist:.4f} m), "
                                   f"where a phase's end-point rows are degenerate; move it at least "
                                   f"{FULL_REACH_MARGIN_M * 1000:.0f} mm inside")


@dataclass(frozen=True)
class PlanRequest:
    """One planning problem.

    Attributes:
        task: "strong" (eq. 6), "fast" (eq. 7) or "blend" (eq. 8).
        payload_kg: EE payload; default per task (6, 2, 6 kg).
        start_q_rad: start configuration, at rest (default hanging, p = (0, -0.86)).
        target_m: EE target (strong, blend), default upright (0, 0.86); ignored by fast.
        grid: number of collocation intervals (paper: 20).
        external_force_n: expected external force on the EE (N), constant over the plan: in
            the dynamics (M qdd + C qd + g = u + J' F; not with phases) and, with gravity, the
            force direction of the "strong" pose cost.
        weights: cost weights; default Table I for the task.
        max_duration_s: upper bound of the free duration.
        degree: collocation degree (None: PlannerOptions default).
        initial_guess: the first pass's initial guess (None: the task's default, see
            :class:`InitialGuess`).
        force_margin_m: disturbance margin near singular poses (the paper's discussion:
            "regularize the minor axis of the force ellipse"): the smallest singular value of
            the position Jacobian J (2 x n planar, 3 x n spatial) at the plan's end pose is kept
            >= this (m; the reference arm: in (0, 0.3]; another arm: up to the largest its joint
            range reaches, :func:`largest_sigma_min`). A hard constraint lambda_min(J J') >=
            margin^2 in a smooth polynomial form (docs/planner.md, "Disturbance margin"). None
            (default): off, the plans of before.
        force_margin_on_path: also keep the margin at every knot after the start (the start
            itself is given, often the singular hanging pose). Needs ``force_margin_m``.
        direction_mode: the motion direction of the velocity pose term (fast, blend; the paper's
            discussion): "next_point" (default, the paper's: from each knot to the next) or
            "toward_target" (from each knot straight to the target; the fast task and a release
            phase: along the release direction), which couples no knots.
        pose_magnitude: weight the pose terms at each knot by the required magnitude, not only
            the direction: the force term by |m a_EE - load| / |load| (1 at rest), the velocity
            term by |pd| / (1 m/s) (docs/planner.md, "Magnitude"). Default False.
        phases: stages with their own purpose, solved as one optimisation (:class:`Phase`;
            docs/planner.md, "Phases"). With phases, ``task`` (``fast`` if the last phase ends in
            a release, else the last phase's task), ``grid`` (the phases' sum) and ``target_m``
            (the last phase's) are derived; ``weights``, ``max_duration_s``, ``initial_guess``
            and the force margin are per phase or not available.
    """

    task: str = "strong"
    payload_kg: float | None = None
    start_q_rad: tuple[float, ...] = HANGING_Q
    target_m: tuple[float, ...] | None = None
    grid: int = 20
    external_force_n: tuple[float, ...] = (0.0, 0.0)
    weights: Weights | None = None
    max_duration_s: float | None = None
    degree: int | None = None
    initial_guess: InitialGuess | None = None
    force_margin_m: float | None = None
    force_margin_on_path: bool = False
    direction_mode: str = "next_point"
    pose_magnitude: bool = False
    phases: tuple[Phase, ...] | None = None
    release_direction: tuple[float, ...] | None = None

    @property
    def payload(self) -> float:
        return float(TASK_PAYLOAD_KG[self.task] if self.payload_kg is None else self.payload_kg)

    @property
    def target(self) -> tuple[float, ...]:
        return UPRIGHT_TARGET_M if self.target_m is None else self.target_m

    def for_robot(self, robot: Any) -> PlanRequest:
        """The request with the defaults of ``robot`` filled in where they differ from the
        reference arm's (a robot other than a 3-joint planar arm): the start (the reference's
        hanging (0, 0, 0) stands for the robot's own default start: hanging for a planar arm, the
        ready pose of a spatial one), the target (``arm.default_target``: upright at full reach
        for a planar arm), the payload of a spatial arm (3 / 1 / 3 kg), R_u per joint (the Table I
        5.0 for every joint), zero external force in 3-D, a spatial arm's release direction
        (forward and up at 45 deg) and its collocation degree (``arm.default_degree``: 3 for strong
        and blend). The reference arm (and any 3-joint planar arm): unchanged."""
        robot = planner_robot(robot)
        n, D = robot.n_joints, task_dims(robot)
        if n == 3 and D == 2:
            return self
        kw: dict[str, Any] = {}
        if tuple(self.start_q_rad) == HANGING_Q:
            kw["start_q_rad"] = tuple(default_start_q(robot).tolist())
        if self.target_m is None and self.task != "fast" and self.phases is None:
            kw["target_m"] = tuple(default_target(robot).tolist())
        task = self.task
        if self.phases is not None and isinstance(self.phases, tuple | list) and self.phases and all(
                isinstance(ph, Phase) and isinstance(ph.end, PhaseEnd) for ph in self.phases):
            task = self.derived_phase_fields()["task"]      # (the payload default of the plan's task)
        if self.payload_kg is None and task in TASKS and default_payload_kg(robot, task) is not None:
            kw["payload_kg"] = default_payload_kg(robot, task)
        if tuple(self.external_force_n) == (0.0, 0.0) and D == 3:
            kw["external_force_n"] = (0.0, 0.0, 0.0)
        if self.phases is not None:
            if isinstance(self.phases, tuple | list) and all(isinstance(ph, Phase) for ph in self.phases):
                kw["phases"] = tuple(replace(ph, weights=_weights_for_joints(ph.task_weights, n))
                                     if ph.task in TASKS and _weights_for_joints(ph.task_weights, n) is not None
                                     else ph for ph in self.phases)
        elif self.task in TASKS or self.weights is not None:
            w = self.task_weights
            if _weights_for_joints(w, n) is not None:
                kw["weights"] = _weights_for_joints(w, n)
        if self.degree is None and self.phases is None:
            from purpose_planner.arm import default_degree

            if (degree := default_degree(robot, self.task)) is not None:
                kw["degree"] = degree
        if self.release_direction is None and D == 3 and self.task == "fast" and self.phases is None:
            from purpose_planner.arm import SPATIAL_RELEASE_DIRECTION

            kw["release_direction"] = SPATIAL_RELEASE_DIRECTION
        return replace(self, **kw) if kw else self

    @property
    def task_weights(self) -> Weights:
        return TABLE_I[self.task] if self.weights is None else self.weights

    def validated(self, robot: Any = REFERENCE_ROBOT) -> PlanRequest:
        """Return self if every field is valid (a phases request: with its derived task, grid and
        target; another robot than a 3-joint planar arm: with its defaults, :meth:`for_robot`),
        else raise InvalidRequest / InfeasibleTarget. Vectors are sized by ``robot``: joint
        vectors n, task-space vectors 2 (planar) or 3 (spatial)."""
        robot = planner_robot(robot)
        n, D = robot.n_joints, task_dims(robot)
        if n != 3 or D != 2:
            return self.for_robot(robot)._validated_task(robot)
        if self.release_direction is not None:
            raise InvalidRequest("release_direction: a planar arm's fast task releases at 45 deg in its plane; "
                                 "the field is for spatial arms")
        return self._validated_task(robot)

    def _validated_task(self, robot: Arm) -> PlanRequest:
        n, D = robot.n_joints, task_dims(robot)
        if self.direction_mode not in DIRECTION_MODES:
            raise InvalidRequest(f"direction_mode: expected one of {', '.join(DIRECTION_MODES)}, "
                                 f"got {self.direction_mode!r}")
        if not isinstance(self.pose_magnitude, bool):
            raise InvalidRequest(f"pose_magnitude: must be true or false, got {self.pose_magnitude!r}")
        if self.phases is not None:
            return self._validated_phases(robot)
        if self.direction_mode != "next_point" and self.task == "strong":
            raise InvalidRequest("direction_mode: the strong task has no motion-direction term (its pose "
                                 "term uses the force direction); use it with fast, blend or phases")
        if self.task not in TASKS:
            raise InvalidRequest(f"task: unknown task {self.task!r}; expected one of {', '.join(TASKS)}")
        _finite("payload_kg", self.payload)
        if not 0.0 <= self.payload <= PAYLOAD_MAX_KG:
            raise InvalidRequest(f"payload_kg: {self.payload} kg is outside [0, {PAYLOAD_MAX_KG}] kg")
        if isinstance(self.grid, bool) or not isinstance(self.grid, int | np.integer):
            raise InvalidRequest(f"grid: must be an integer, got {self.grid!r}")
        if not GRID_MIN <= self.grid <= GRID_MAX:
            raise InvalidRequest(f"grid: {self.grid} intervals is outside [{GRID_MIN}, {GRID_MAX}]")
        if self.degree is not None and not DEGREE_MIN <= self.degree <= DEGREE_MAX:
            raise InvalidRequest(f"degree: {self.degree} is outside [{DEGREE_MIN}, {DEGREE_MAX}]")
        q0 = _sized("start_q_rad", self.start_q_rad, n, robot)
        if np.any(q0 < robot.q_min - 1e-9) or np.any(q0 > robot.q_max + 1e-9):
            raise InvalidRequest(
                f"start_q_rad: {q0.tolist()} is outside the joint range "
                f"[{robot.q_min.tolist()}, {robot.q_max.tolist()}]"
            )
        _sized("external_force_n", self.external_force_n, D, robot)
        if self.release_direction is not None:
            r = _sized("release_direction", self.release_direction, D, robot)
            if abs(float(np.linalg.norm(r)) - 1.0) > 1e-6:
                raise InvalidRequest(f"release_direction: {r.tolist()} is not a unit vector (norm "
                                     f"{float(np.linalg.norm(r)):.6f})")
            if self.task != "fast":
                raise InvalidRequest("release_direction: only the fast task releases")
        if self.max_duration_s is not None:
            _finite("max_duration_s", self.max_duration_s)
            if not 0.5 <= self.max_duration_s <= 30.0:
                raise InvalidRequest(f"max_duration_s: {self.max_duration_s} s is outside [0.5, 30] s")
        if self.initial_guess is not None:
            if not isinstance(self.initial_guess, InitialGuess):
                raise InvalidRequest("initial_guess: expected an InitialGuess")
            self.initial_guess.validated(robot)
        self._validate_force_margin(robot)
        w = self.task_weights
        _sized("weights.R_u", w.R_u, n, robot)
        for name, value in asdict(w).items():
            for x in np.atleast_1d(value):
                _finite(f"weights.{name}", x)
                if x < 0:
                    raise InvalidRequest(f"weights.{name}: must be >= 0, got {x}")
        if self.task != "fast":
            target = _sized("target_m", self.target, D, robot)
            dist = float(np.hypot(*target)) if D == 2 else float(np.linalg.norm(target - reach_centre(robot)))
            if dist > robot.reach_m + 1e-9:
                raise InfeasibleTarget(
                    f"target_m: {target.tolist()} is {dist:.3f} m from the "
                    f"{'base' if D == 2 else 'first joint'}, beyond the arm's reach of {robot.reach_m:.2f} m"
                )
        return self

    def derived_phase_fields(self) -> dict[str, Any]:
        """task, grid and target_m of a phases request (see the class docstring)."""
        assert self.phases is not None
        last = self.phases[-1]
        release = isinstance(last.end, PhaseEnd) and last.end.type == "release"
        return {"task": "fast" if release else last.task,
                "grid": int(sum(int(ph.grid) for ph in self.phases if not isinstance(ph.grid, bool)
                                and isinstance(ph.grid, int | np.integer))),
                "target_m": None if release or not isinstance(last.end, PhaseEnd) else last.end.target_m}

    def _validated_phases(self, robot: Arm) -> PlanRequest:
        phases = self.phases
        if not isinstance(phases, tuple | list) or not 1 <= len(phases) <= MAX_PHASES:
            raise InvalidRequest(f"phases: expected a list of 1 to {MAX_PHASES} phases")
        for i, ph in enumerate(phases):
            if not isinstance(ph, Phase):
                raise InvalidRequest(f"phases[{i}]: expected a Phase")
            ph.validate(f"phases[{i}]", robot, last=i == len(phases) - 1)
        derived = self.derived_phase_fields()
        given = {"weights": self.weights, "max_duration_s": self.max_duration_s,
                 "initial_guess": self.initial_guess, "force_margin_m": self.force_margin_m}
        for name, value in given.items():
            if value is not None:
                raise InvalidRequest(f"{name}: not used with phases (give weights, duration_s and initial_guess "
                                     f"per phase; the force margin is not available with phases)")
        if self.force_margin_on_path:
            raise InvalidRequest("force_margin_on_path: not available with phases")
        for name, default in (("task", "strong"), ("grid", 20), ("target_m", None)):
            value = getattr(self, name)
            if value != default and value != derived[name]:
                raise InvalidRequest(f"{name}: with phases it is derived ({derived[name]!r}: "
                                     f"{'the last phase ends in a release' if name == 'task' else 'from the phases'}); "
                                     f"omit it, got {value!r}")
        if derived["grid"] > GRID_MAX:
            raise InvalidRequest(f"phases: {derived['grid']} intervals in all, more than {GRID_MAX}")
        if self.direction_mode != "next_point" and all(ph.task == "strong" for ph in phases):
            raise InvalidRequest("direction_mode: no phase has a motion-direction term (strong phases use the "
                                 "force direction)")
        _finite("payload_kg", self.payload)
        if not 0.0 <= self.payload <= PAYLOAD_MAX_KG:
            raise InvalidRequest(f"payload_kg: {self.payload} kg is outside [0, {PAYLOAD_MAX_KG}] kg")
        if self.degree is not None and not DEGREE_MIN <= self.degree <= DEGREE_MAX:
            raise InvalidRequest(f"degree: {self.degree} is outside [{DEGREE_MIN}, {DEGREE_MAX}]")
        q0 = _vector("start_q_rad", self.start_q_rad, robot.n_joints)
        if np.any(q0 < robot.q_min - 1e-9) or np.any(q0 > robot.q_max + 1e-9):
            raise InvalidRequest(f"start_q_rad: {q0.tolist()} is outside the joint range "
                                 f"[{robot.q_min.tolist()}, {robot.q_max.tolist()}]")
        _vector("external_force_n", self.external_force_n, task_dims(robot))
        if is_spatial(robot):
            # a spatial arm's release direction is the release phase's (the fast metrics read it)
            end = phases[-1].end
            rdir = tuple(map(float, end.direction)) if end.type == "release" and end.direction is not None else None
            if self.release_direction is not None and (rdir is None or not np.allclose(self.release_direction, rdir)):
                raise InvalidRequest("release_direction: not used with phases (a release phase has its own "
                                     "end.direction)")
            derived["release_direction"] = rdir
        elif self.release_direction is not None:
            raise InvalidRequest("release_direction: not used with phases (a release phase has its own angle_deg)")
        return replace(self, phases=tuple(phases), **derived)

    def _validate_force_margin(self, robot: Arm) -> None:
        if not isinstance(self.force_margin_on_path, bool):
            raise InvalidRequest(f"force_margin_on_path: must be true or false, got {self.force_margin_on_path!r}")
        if self.force_margin_m is None:
            if self.force_margin_on_path:
                raise InvalidRequest("force_margin_on_path: needs force_margin_m (the margin to keep)")
            return
        if robot.n_joints != 3 or is_spatial(robot):
            self._validate_force_margin_any_arm(robot)
            return
        lo, hi = FORCE_MARGIN_RANGE_M
        m = _finite("force_margin_m", self.force_margin_m)
        if not lo < m <= hi:
            raise InvalidRequest(f"force_margin_m: {m} m is outside ({lo}, {hi}] m (the smallest singular value "
                                 f"of J this arm reaches anywhere is 0.32 m)")
        if self.task != "fast":
            dist = float(np.hypot(*np.asarray(self.target, dtype=float)))
            if dist > robot.reach_m + 1e-9:
                return      # beyond the reach: the target's own check says so
            if dist >= robot.reach_m - 1e-3:
                raise InfeasibleTarget(
                    f"force_margin_m: the target {list(map(float, self.target))} is at full reach, where the "
                    f"only end pose is the extended arm, a singular pose (smallest singular value of J = 0): "
                    f"no margin can be kept there; move the target inside the reach or drop the margin")
            assert isinstance(robot, Robot)     # (a 3-joint planar arm, checked above)
            best = max_sigma_min_at_distance(robot, dist)
            if m > best:
                raise InfeasibleTarget(
                    f"force_margin_m: {m} m cannot be kept at the target {list(map(float, self.target))}, "
                    f"{dist:.3f} m from the base: no pose reaching it has a smallest singular value of J above "
                    f"about {best:.3f} m (the closer to full reach, the smaller; 0 at {robot.reach_m:.2f} m)")

    def _validate_force_margin_any_arm(self, robot: Arm) -> None:
        """The margin on an arm other than a 3-joint planar one: within (0, the largest smallest
        singular value of J the robot reaches anywhere] (:func:`largest_sigma_min`, a search of
        its joint range), not at a full-reach target, and not above the best found at the target
        (:func:`max_sigma_min_at_target`, a numeric estimate: the 3-link closed form does not
        apply). A margin below the estimate that the solver still cannot keep: the plan's message
        says the margin could not be kept."""
        m = _finite("force_margin_m", self.force_margin_m)
        hi = largest_sigma_min(robot)
        if not 0.0 < m <= hi:
            raise InvalidRequest(f"force_margin_m: {m} m is outside (0, {hi:.3f}] m (the largest smallest singular "
                                 f"value of J this robot reaches anywhere, a search of its joint range)")
        if self.task == "fast":
            return
        D = task_dims(robot)
        target = np.asarray(self.target, dtype=float)
        if target.shape != (D,):
            return      # the target's own check names the size
        dist = float(np.linalg.norm(target - reach_centre(robot)))
        where = "base" if D == 2 else "first joint"
        if robot.reach_m - FULL_REACH_MARGIN_M <= dist <= robot.reach_m + 1e-9:
            raise InfeasibleTarget(
                f"force_margin_m: the target {target.tolist()} is at full reach ({dist:.4f} m from the {where}, "
                f"reach {robot.reach_m:.3f} m), where the only end pose is the extended arm, a singular pose "
                f"(smallest singular value of J = 0): no margin can be kept there; move the target inside "
                f"the reach or drop the margin")
        if dist > robot.reach_m + 1e-9:
            return      # beyond the reach: the target's own check says so
        best = max_sigma_min_at_target(robot, tuple(target.tolist()))
        if m > best:
            raise InfeasibleTarget(
                f"force_margin_m: {m} m cannot be kept at the target {target.tolist()}, {dist:.3f} m from the "
                f"{where}: no pose reaching it was found with a smallest singular value of J above about "
                f"{best:.3f} m (a numeric estimate, the best of {TARGET_SEARCH_SEEDS} local searches; the closer to "
                f"full reach, the smaller)")

    @staticmethod
    def from_dict(d: dict[str, Any]) -> PlanRequest:
        """Build from a JSON-like dict (planning_request schema fields); unknown keys rejected."""
        if not isinstance(d, dict):
            raise InvalidRequest(f"request: expected an object, got {type(d).__name__}")
        known = {"task", "payload_kg", "start_q_rad", "target_m", "grid", "external_force_n",
                 "weights", "max_duration_s", "degree", "initial_guess", "request_id",
                 "force_margin_m", "force_margin_on_path", "direction_mode", "pose_magnitude", "phases",
                 "release_direction"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InvalidRequest(f"{unknown[0]}: unknown field")
        kw: dict[str, Any] = {k: v for k, v in d.items() if k in known and k != "request_id"}
        if "task" in kw and not isinstance(kw["task"], str):
            raise InvalidRequest(f"task: must be a string, got {kw['task']!r}")
        # sizes checked against the robot by validated(): joints 1..MAX_JOINTS, task space 2 or 3
        for key, lo, hi in (("start_q_rad", 1, MAX_JOINTS), ("target_m", 2, 3), ("external_force_n", 2, 3),
                            ("release_direction", 2, 3)):
            if key in kw and kw[key] is not None:
                kw[key] = tuple(_vector_of(key, kw[key], lo, hi).tolist())
        for key in ("payload_kg", "max_duration_s", "force_margin_m"):
            if key in kw and kw[key] is not None:
                kw[key] = _finite(key, kw[key])
        if kw.get("initial_guess") is not None:
            kw["initial_guess"] = InitialGuess.from_dict(kw["initial_guess"])
        if "weights" in kw and kw["weights"] is not None:
            kw["weights"] = _weights_from_dict(kw["weights"], TABLE_I.get(kw.get("task", "strong"), Weights()),
                                               "weights")
        if kw.get("phases") is not None:
            raw = kw["phases"]
            if not isinstance(raw, list) or not 1 <= len(raw) <= MAX_PHASES:
                raise InvalidRequest(f"phases: expected a list of 1 to {MAX_PHASES} phase objects")
            kw["phases"] = tuple(Phase.from_dict(ph, f"phases[{i}]") for i, ph in enumerate(raw))
            total = sum(ph.grid for ph in kw["phases"] if isinstance(ph.grid, int))
            if "grid" in kw and kw["grid"] != total:    # (to_dict writes the derived sum)
                raise InvalidRequest(f"grid: not used with phases (each phase has its own grid; their sum is "
                                     f"{total}), got {kw['grid']!r}")
        try:
            return PlanRequest(**kw)
        except TypeError as exc:
            raise InvalidRequest(f"request: {exc}") from exc

    def to_dict(self) -> dict[str, Any]:
        margin: dict[str, Any] = {} if self.force_margin_m is None else {
            "force_margin_m": self.force_margin_m, "force_margin_on_path": self.force_margin_on_path}
        if self.direction_mode != "next_point":
            margin["direction_mode"] = self.direction_mode
        if self.pose_magnitude:
            margin["pose_magnitude"] = True
        if self.phases is not None:
            # what PlanRequest.from_dict takes back: the derived fields, no request-level weights
            return {**margin, "phases": [ph.to_dict() for ph in self.phases], "task": self.task,
                    "payload_kg": self.payload, "start_q_rad": list(map(float, self.start_q_rad)),
                    "target_m": None if self.target_m is None else list(map(float, self.target_m)),
                    "grid": int(self.grid), "external_force_n": list(map(float, self.external_force_n)),
                    "weights": None, "max_duration_s": None, "degree": self.degree, "initial_guess": None}
        return {
            **margin,
            "task": self.task,
            "payload_kg": self.payload,
            "start_q_rad": list(map(float, self.start_q_rad)),
            "target_m": list(map(float, self.target)) if self.task != "fast" else None,
            "grid": int(self.grid),
            "external_force_n": list(map(float, self.external_force_n)),
            "weights": asdict(self.task_weights),
            "max_duration_s": self.max_duration_s,
            "degree": self.degree,
            "initial_guess": None if self.initial_guess is None else self.initial_guess.to_dict(),
            **({} if self.release_direction is None
               else {"release_direction": list(map(float, self.release_direction))}),
        }


def release_speed_cap_mps(robot: Arm) -> float:
    """The largest release speed a phase may ask (m/s): :data:`RELEASE_SPEED_MAX_MPS` for a 3-joint
    planar arm, else the speed caps' bound over all poses, sum_i lever_i qd_max_i (the lever arms
    of ``arm.lever_arms``; ``planner.max_ee_speed_along``), rounded down to 0.01 m/s."""
    if robot.n_joints == 3 and not is_spatial(robot):
        return RELEASE_SPEED_MAX_MPS
    from purpose_planner.arm import lever_arms

    return math.floor(100.0 * float(np.sum(lever_arms(robot) * robot.qd_max))) / 100.0


def _weights_for_joints(w: Any, n: int) -> Weights | None:
    """``w`` with its R_u for n joints where it is the Table I form (3 equal values) and n != 3
    (None: nothing to change)."""
    if isinstance(w, Weights) and len(np.atleast_1d(w.R_u)) == 3 and len(set(w.R_u)) == 1 and n != 3:
        return replace(w, R_u=(float(w.R_u[0]),) * n)
    return None


def _weights_from_dict(wd: Any, base: Weights, where: str) -> Weights:
    """A request's ``weights`` object over the task's Table I weights."""
    if not isinstance(wd, dict):
        raise InvalidRequest(f"{where}: expected an object")
    try:
        if "R_u" in wd:
            wd = {**wd, "R_u": tuple(_vector_of(f"{where}.R_u", wd["R_u"], 1, MAX_JOINTS).tolist())}
        return replace(base, **wd)
    except TypeError as exc:
        raise InvalidRequest(f"{where}: {exc}") from exc


def max_sigma_min_at_distance(robot: Robot, dist_m: float, n: int = 4001) -> float:
    """The largest smallest singular value of J (m) over the poses whose EE is ``dist_m`` from the
    base (sigma and the distance do not depend on joint 1), 0 beyond the reach.

    Exact along the self-motion: for each of n values of q3 in its range, the distance fixes q2 in
    closed form (|L1 + L2 e^{i q2} + L3 e^{i (q2 + q3)}| = dist: with c = L2 + L3 e^{i q3},
    cos(q2 + arg c) = (dist^2 - L1^2 - |c|^2) / (2 L1 |c|)), both roots kept within q2's range."""
    L = robot.lengths_m
    q3 = np.linspace(robot.q_min[2], robot.q_max[2], n)
    c = L[1] + L[2] * np.exp(1j * q3)
    cos_arg = (dist_m**2 - L[0] ** 2 - np.abs(c) ** 2) / (2 * L[0] * np.abs(c))
    ok = np.abs(cos_arg) <= 1.0
    if not ok.any():
        return 0.0
    q3, c, cos_arg = q3[ok], c[ok], cos_arg[ok]
    base = np.arccos(cos_arg)
    q2 = np.concatenate([base - np.angle(c), -base - np.angle(c)])
    q2 = (q2 - robot.q_min[1]) % (2 * np.pi) + robot.q_min[1]     # into [q_min, q_min + 2 pi)
    q3 = np.concatenate([q3, q3])
    keep = q2 <= robot.q_max[1] + 1e-12
    if not keep.any():
        return 0.0
    q2, q3 = q2[keep], q3[keep]
    angles = [np.zeros_like(q2), q2, q2 + q3]
    # dp/dq_i = sum_{j >= i} L_j (cos a_j, sin a_j) for p = sum L_j (sin a_j, -cos a_j)
    cx = [sum(L[j] * np.cos(angles[j]) for j in range(i, 3)) for i in range(3)]
    cy = [sum(L[j] * np.sin(angles[j]) for j in range(i, 3)) for i in range(3)]
    a11 = sum(x * x for x in cx)
    a22 = sum(y * y for y in cy)
    a12 = sum(x * y for x, y in zip(cx, cy, strict=True))
    lam = 0.5 * (a11 + a22 - np.sqrt((a11 - a22) ** 2 + 4 * a12**2))
    return float(np.sqrt(np.maximum(lam, 0.0)).max())


@lru_cache(maxsize=8)
def largest_sigma_min(robot: Arm, samples: int = 4000, keep: int = 16, tries: int = 8, steps: int = 150) -> float:
    """The largest smallest singular value of the position Jacobian J (m) over ``robot``'s joint
    range: the best of ``samples`` uniform random poses (fixed seed), each of the ``keep`` best
    then improved by a random local search (``steps`` rounds of ``tries`` perturbations, the step
    shrinking from 10 % to 0.2 % of each range). A lower bound of the true maximum, repeatable;
    two seeds agree to 1e-6 m on the shipped arms (reference 0.3246, 4-link 0.4117, Panda 0.2693
    m). Cached per robot (0.1 s)."""
    model = planner_model(robot)
    n, D = robot.n_joints, task_dims(robot)
    lo, hi = np.asarray(robot.q_min, dtype=float), np.asarray(robot.q_max, dtype=float)
    rng = np.random.default_rng(0)

    def sigma(jac_map: Any, Q: np.ndarray) -> np.ndarray:
        J = np.asarray(jac_map(Q.T)).reshape(D, len(Q), n).transpose(1, 0, 2)   # (horzcat of the J's)
        return np.linalg.svd(J, compute_uv=False)[:, -1]

    Q = rng.uniform(lo, hi, (samples, n))
    s = sigma(model.jac.map(samples), Q)
    best = np.argsort(s)[-keep:]
    Q, s = Q[best], s[best]
    jac_map = model.jac.map(keep * tries)
    rows = np.arange(keep)
    for i in range(steps):
        step = 0.1 * (hi - lo) * 0.02 ** (i / steps)
        C = np.clip(np.repeat(Q, tries, axis=0) + rng.normal(size=(keep * tries, n)) * step, lo, hi)
        sc = sigma(jac_map, C).reshape(keep, tries)
        pick = sc.argmax(axis=1)
        better = sc[rows, pick] > s
        Q[better] = C.reshape(keep, tries, n)[rows, pick][better]
        s = np.where(better, sc[rows, pick], s)
    return float(s.max())


TARGET_SEARCH_SEEDS = 12   # local searches of max_sigma_min_at_target (the Panda's spread 0.155-0.176 m)


@lru_cache(maxsize=64)
def max_sigma_min_at_target(robot: Arm, target: tuple[float, ...], seeds: int = TARGET_SEARCH_SEEDS) -> float:
    """An estimate of the largest smallest singular value of J (m) over the poses in ``robot``'s
    joint range whose EE is at ``target``: the best of ``seeds`` IPOPT solves (uniform random
    starts, fixed seed) of max s subject to fk(q) = target and the margin rows of
    ``collocation.force_margin_rows`` at s^2 (the planner's own form), checked by an SVD. 0 when
    none converges. A lower bound of the true maximum (local searches): on the reference arm it
    equals the exact :func:`max_sigma_min_at_distance` to 1e-6 m (0.0884 m at 0.84 m); every
    start agrees on the 4-link arm, the Panda's local optima spread 0.155-0.176 m at its default
    target (40 starts: none above 0.176). 0.05-0.2 s; cached per target."""
    import casadi as ca

    from purpose_planner.collocation import force_margin_rows

    model = planner_model(robot)
    n = robot.n_joints
    q, s = ca.MX.sym("q", n), ca.MX.sym("s")
    on_target = model.fk(q) - np.asarray(target, dtype=float)
    rows = force_margin_rows(model.jac(q), s**2)
    solver = ca.nlpsol("sigma_at_target", "ipopt", {"x": ca.vertcat(q, s), "f": -s, "g": ca.vertcat(on_target, rows)},
                       {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0, "ipopt.max_iter": 200})
    D, nr = on_target.numel(), rows.numel()
    lo, hi = np.asarray(robot.q_min, dtype=float), np.asarray(robot.q_max, dtype=float)
    rng = np.random.default_rng(0)
    best = 0.0
    for _ in range(seeds):
        out = solver(x0=np.r_[rng.uniform(lo, hi), 0.0], lbx=np.r_[lo, 0.0], ubx=np.r_[hi, ca.inf],
                     lbg=np.zeros(D + nr), ubg=np.r_[np.zeros(D), np.full(nr, np.inf)])
        if not solver.stats()["success"]:
            continue
        qs = np.asarray(out["x"]).ravel()[:n]
        if np.linalg.norm(np.asarray(model.fk(qs)).ravel() - np.asarray(target)) < 1e-6:
            best = max(best, float(np.linalg.svd(np.asarray(model.jac(qs)), compute_uv=False)[-1]))
    return best


def _finite(name: str, x: Any) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float | np.floating | np.integer):
        raise InvalidRequest(f"{name}: must be a number, got {x!r}")
    if not math.isfinite(float(x)):
        raise InvalidRequest(f"{name}: must be finite, got {x!r}")
    return float(x)


def _vector(name: str, x: Any, n: int) -> np.ndarray:
    if not isinstance(x, list | tuple | np.ndarray) or len(x) != n:
        raise InvalidRequest(f"{name}: expected a list of {n} numbers, got {x!r}")
    return np.array([_finite(f"{name}[{i}]", v) for i, v in enumerate(x)])


def _vector_of(name: str, x: Any, lo: int, hi: int) -> np.ndarray:
    """A list of lo..hi finite numbers (its exact size is checked against the robot later)."""
    if not isinstance(x, list | tuple | np.ndarray) or not lo <= len(x) <= hi:
        size = f"{lo}" if lo == hi else f"{lo} to {hi}"
        raise InvalidRequest(f"{name}: expected a list of {size} numbers, got {x!r}")
    return np.array([_finite(f"{name}[{i}]", v) for i, v in enumerate(x)])


def _sized(name: str, x: Any, n: int, robot: Arm) -> np.ndarray:
    """``x`` as n finite numbers, the size of ``robot``'s joints or task space (a clear error
    naming the robot's size otherwise)."""
    if isinstance(x, list | tuple | np.ndarray) and len(x) != n and all(
            isinstance(v, int | float | np.floating | np.integer) and not isinstance(v, bool) for v in x):
        spatial = is_spatial(robot)
        what = (f"{robot.n_joints} joints" + (", spatial: 3-D task space (x, y, z)" if spatial
                                              else ", planar: task space (x, y)"))
        raise InvalidRequest(f"{name}: expected {n} numbers for this robot ({what}), got {len(x)}: {list(x)!r}")
    return _vector(name, x, n)
