"""PlannerOptions.route "near_optimal" (issue 16 item 5; docs/planner.md, "The near-optimal
route"): per task a finer grid than the paper's, the strong task by refining the paper's plan."""

import dataclasses

import numpy as np
import pytest

from msgs_json import validate
from purpose_planner import planner as planner_mod
from purpose_planner.planner import NEAR_OPTIMAL_ROUTE, Planner, interval_error, limit_excess
from purpose_planner.tasks import PlannerOptions, PlanRequest


def _cost(plan):
    return next(p["objective"] for p in reversed(plan.passes) if p["success"])


@pytest.fixture(scope="module")
def strong():
    route = Planner(options=PlannerOptions(route="near_optimal"))
    req = PlanRequest(task="strong", target_m=(0.0, 0.84))    # (a full-reach plan starts no warm re-solve)
    return route, req, route.plan(req)


def test_the_strong_route_refines_the_paper_plan_onto_a_finer_grid_at_a_lower_cost(strong):
    """The paper's plan (grid 20) is refined on grid 40 at degree 4: ok, accurate, within limits,
    and cheaper than the paper's plan by more than the 2 % the route is for (measured at the upright
    target: 3166.0 against 3291.7; the strong task's pose term is a thousandth of its cost, so the
    two quadratures' costs compare)."""
    route, req, plan = strong
    how, factor, degree, _ = NEAR_OPTIMAL_ROUTE["strong"]
    assert plan.ok, plan.message
    assert len(plan.t) == factor * req.grid + 1 and len(plan.colloc_tau) == degree + 1
    assert plan.transcription == {"route": "near_optimal", "intervals": factor * req.grid, "degree": degree}
    validate("plan", plan.to_json())
    solvers = [p["solver"] for p in plan.passes]
    assert solvers[0] == "grid 20 fatrop" and solvers[-1] == planner_mod.REFINE_PASSES[0], solvers
    assert plan.iterations == sum(p["iterations"] for p in plan.passes)
    paper = route._route_step().plan(req)
    assert _cost(plan) < 0.98 * _cost(paper), (_cost(plan), _cost(paper))     # (3196.6 vs 3294.1 here)
    eq, eqd = interval_error(plan)
    assert eq <= PlannerOptions().max_interval_error_q_rad and eqd <= PlannerOptions().max_interval_error_qd_rad_s
    assert limit_excess(plan.dense(), route.robot)[0] <= PlannerOptions().limit_tol
    assert not plan.warm_started


def test_a_warm_resolve_of_a_route_plan_stays_on_its_grid(strong):
    """The target moved 2 cm: one warm pass on the fine grid, not the two-step cold route; a start
    the warm pass cannot use (a paper plan: another grid) is said and the cold route runs."""
    route, req, plan = strong
    moved = PlanRequest(task="strong", target_m=(0.02, 0.84))
    again = route.plan(moved, warm_start=plan)
    assert again.ok and again.warm_started, again.message
    assert [p["solver"] for p in again.passes] == ["fatrop_warm"]
    assert len(again.t) == len(plan.t) and np.allclose(again.metrics["ee_final_position_m"], [0.02, 0.84], atol=1e-4)
    paper = route._route_step().plan(req)
    cold = route.plan(moved, warm_start=paper)
    assert cold.ok and not cold.warm_started and len(cold.t) == len(plan.t)
    assert cold.passes[0]["status"].startswith("skipped: the warm-start plan has another grid or degree")


def test_a_refinement_that_fails_leaves_the_paper_plan_with_its_reasons(strong, monkeypatch):
    """Every refinement pass fails (each stands in for a solve that stopped at 7 iterations): the
    paper's plan stands, the failed passes in its report, their iterations and time counted."""
    route, req, _ = strong
    step = route._near_optimal_request(req)[2]
    real = step._plan

    def failing(request, warm_start=None, cold_retry=True, warm_pass=None):
        if warm_pass is None:
            return real(request, warm_start, cold_retry)
        report = {"solver": warm_pass, "status": "Maximum_Iterations_Exceeded", "success": False,
                  "iterations": 7, "time_s": 0.5}
        return dataclasses.replace(warm_start, status="solver_failed", passes=[report], solve_time_s=0.5)

    monkeypatch.setattr(step, "_plan", failing)
    paper = route._route_step().plan(req)
    plan = route.plan(req)
    assert plan.ok and len(plan.t) == req.grid + 1, plan.message
    assert np.allclose(plan.q, paper.q) and "the paper's plan stands" in plan.message
    assert plan.transcription == {"route": "paper", "intervals": req.grid, "degree": PlannerOptions().degree}
    tail = plan.passes[-len(planner_mod.REFINE_PASSES):]
    assert [p["solver"] for p in tail] == list(planner_mod.REFINE_PASSES)
    assert all("not taken (solver_failed)" in p["status"] and not p["success"] for p in tail)
    assert plan.iterations == paper.iterations + 7 * len(tail)
    assert plan.solve_time_s >= 0.5 * len(tail)


def test_phases_and_bad_routes():
    """Phases keep the paper's transcription; an unknown route or free intervals with it: an error."""
    with pytest.raises(ValueError, match="route"):
        Planner(options=PlannerOptions(route="fastest")).plan(PlanRequest(task="strong"))
    with pytest.raises(ValueError, match="free_intervals"):
        both = PlannerOptions(route="near_optimal", free_intervals=(0.6, 1.2))
        Planner(options=both).plan(PlanRequest(task="strong"))


def test_the_route_reaches_the_cli_run_stack_and_the_node_whose_replanned_requests_keep_the_paper():
    """``--route`` (CLI), ``--planner-route`` (run_stack -> the node's planner_route); in the node's
    service a request that will be re-planned is solved by the paper-route planner, others by the
    route's."""
    from test_graph_planner_node import FakePlanner, fake_parse

    from purpose_planner.__main__ import _parser
    from purpose_planner.node import PlannerService
    from purpose_tools import stack as run_stack

    assert _parser().parse_args(["plan", "--task", "strong", "--route", "near_optimal"]).route == "near_optimal"
    args = run_stack.parse_args(["--planner-route", "near_optimal"])
    planner_argv = run_stack.child_commands(args, run_stack.build_request(args, "t"))["planner"]
    assert "planner_route:=near_optimal" in planner_argv

    route, paper, sessions = FakePlanner(), FakePlanner(), []
    results = []
    svc = PlannerService(route, results.append, lambda rid, a: None, fake_parse, queue_depth=4,
                         on_plan=lambda req, plan: sessions.append(plan), replan_planner=paper)
    svc.submit('{"request_id": "a", "task": "strong"}')
    svc.submit('{"request_id": "b", "task": "strong", "replan": true}')
    svc.process_one()
    svc.process_one()
    assert len(route.calls) == 1 and len(paper.calls) == 1
    assert sessions == [paper.returned[0]]
    for res in results:      # the result says how its plan was transcribed
        validate("planning_result", res)
        assert res["transcription"] == {"route": "paper", "intervals": 5, "degree": 1}
