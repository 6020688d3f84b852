"""Re-planning's core (purpose_planner/replan.py) for a planar arm of another joint count: the
4-link arm (issue 15: the robot an input). ROS-free; the graph still re-plans the reference arm
only (the planner node and run_stack refuse ``replan`` with another robot)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from purpose_planner import replan as rp
from purpose_planner.arm import planner_robot
from purpose_planner.manipulability import fk_np
from purpose_planner.planner import Planner, PlanRequest
from purpose_robot.robot_files import shipped_robot

GRID = 12  # (a coarse grid: the 4-link arm's default 30 takes tens of seconds uncompiled)


@pytest.fixture(scope="module")
def four_link() -> tuple[Any, PlanRequest, Any, np.ndarray, np.ndarray]:
    planner = Planner(robot=planner_robot(shipped_robot("planar4_arm")))
    req = PlanRequest(task="strong", grid=GRID)
    plan = planner.plan(req)
    assert plan.q.shape == (GRID + 1, 4) and plan.max_constraint_violation < 1e-4, plan.status
    lx, lg, step = rp.initial_multipliers(planner, req, plan, splice="knot")
    assert step < 1e-3   # at the plan's KKT point the step is ~0, its multipliers the NLP's
    return planner, req, plan, lx, lg


def test_a_4_link_arm_on_its_plan_is_re_planned_by_a_usable_real_time_iteration(four_link: tuple) -> None:
    planner, req, plan, lx, lg = four_link
    in_force = rp.InForce(plan, 0.0, lx, lg)
    for t_state in (0.3, 1.0):
        q, qd, _, _ = plan.sample(plan.t[0] + t_state)
        res = rp.replan(planner, req, in_force, t_state, q, qd, rp.ReplanOptions(splice="knot", lead_s=0.3))
        assert res.ok, res.status
        assert res.plan is not None and res.plan.q.shape[1] == 4 and res.intervals == GRID - (res.knot or 0)
        assert res.violation < rp.RTI_MAX_VIOLATION
        assert res.jump_q_rad < 1e-6 and res.jump_u_nm < 1e-6   # on the plan: no jump at the splice
        np.testing.assert_allclose(res.plan.q[-1], plan.q[-1], atol=1e-3)


def test_a_4_link_arm_re_planned_to_a_moved_target_ends_there(four_link: tuple) -> None:
    planner, req, plan, lx, lg = four_link
    robot = planner.robot
    target = np.asarray(req.validated(robot).target) + np.array([0.05, -0.05])
    q, qd, _, _ = plan.sample(plan.t[0] + 1.0)
    res = rp.replan(planner, req, rp.InForce(plan, 0.0, lx, lg), 1.0, q + 0.003, qd,
                    rp.ReplanOptions(lead_s=0.3), target_m=(float(target[0]), float(target[1])), full=True)
    assert res.ok and res.method == "full", res.status
    assert res.plan is not None
    assert np.linalg.norm(fk_np(res.plan.q[-1], robot.lengths_m)[0] - target) < 1e-4
    # the start: the plan in force at the splice, the measured error held (the prediction)
    q_splice = plan.sample(plan.t[0] + res.splice_s)[0]
    np.testing.assert_allclose(res.plan.q[0], np.clip(q_splice + 0.003, robot.q_min, robot.q_max), atol=1e-9)
    assert np.abs(res.plan.qd[-1]).max() < 1e-4   # at rest


def test_a_spatial_arm_is_refused_by_name() -> None:
    planner = Planner(robot=planner_robot(shipped_robot("panda")))
    res = rp.replan(planner, PlanRequest(task="strong"), rp.InForce(None, 0.0), 0.0,  # type: ignore[arg-type]
                    np.zeros(7), np.zeros(7), rp.ReplanOptions())
    assert not res.ok and res.status.startswith("unsupported: re-planning is for planar arms")


def test_a_planner_with_free_interval_lengths_is_refused_by_name() -> None:
    from purpose_planner.tasks import PlannerOptions

    planner = Planner(options=PlannerOptions(free_intervals=(0.6, 1.2)))
    res = rp.replan(planner, PlanRequest(task="strong"), rp.InForce(None, 0.0), 0.0,  # type: ignore[arg-type]
                    np.zeros(3), np.zeros(3), rp.ReplanOptions())
    assert not res.ok and res.status.startswith("unsupported: re-planning keeps equal intervals")
