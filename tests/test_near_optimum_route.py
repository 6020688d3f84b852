"""Free interval lengths (PlannerOptions.free_intervals; issue 16 item 5, docs/planner.md "Plans near
the optimum"): h_k = (T / N) s_k with s_k free in (s_min, s_max) and sum s_k = N."""

import numpy as np
import pytest

from purpose_planner.planner import Planner, interval_error, limit_excess
from purpose_planner.tasks import PlannerOptions, PlanRequest

FREE = (0.6, 1.2)


@pytest.fixture(scope="module")
def strong_plans():
    req = PlanRequest(task="strong")
    free_planner = Planner(options=PlannerOptions(free_intervals=FREE))
    # the default planner: the free planner's equal-interval step (PlannerOptions(), checked below)
    default = free_planner._equal_intervals().plan(req)
    return default, free_planner.plan(req), free_planner


def _cost(plan):
    return next(p["objective"] for p in reversed(plan.passes) if p["success"])


def test_free_intervals_plan_strong_below_the_equal_grids_cost(strong_plans):
    """The same 20 intervals, their lengths free: a lower cost than the default grid-20 plan's, the
    duration still the sum of the intervals, every interval within its bounds."""
    default, free, _ = strong_plans
    assert default.ok and free.ok, (default.message, free.message)
    assert [p["solver"] for p in free.passes][-1] == "fatrop_warm"     # the free step was taken
    assert _cost(free) < _cost(default) - 10.0                          # (measured: 3202.8 vs 3291.7)
    h = np.diff(free.t)
    assert len(h) == 20
    scale = h / h.mean()
    assert scale.min() >= FREE[0] - 1e-6 and scale.max() <= FREE[1] + 1e-6
    assert np.ptp(scale) > 0.1                                          # not the equal grid
    assert np.isclose(h.sum(), free.duration_s)


def test_free_intervals_plan_is_dynamically_consistent_and_within_limits(strong_plans):
    _, free, _ = strong_plans
    eq, eqd = interval_error(free)
    assert eq <= PlannerOptions().max_interval_error_q_rad and eqd <= PlannerOptions().max_interval_error_qd_rad_s
    dense = free.dense()
    excess, where = limit_excess({**dense, "udot": free.torque_rate_many(dense["t"] + free.t[0])})
    assert excess <= PlannerOptions().limit_tol, where
    assert free.max_constraint_violation < 1e-5


def test_free_intervals_layout_round_trips_and_leaves_the_equal_step_default(strong_plans):
    """pack / unpack / knot_times of a free transcription carry the scales; the equal-interval step
    is the default NLP (its options differ from the defaults in nothing)."""
    _, free, planner = strong_plans
    assert planner._equal_intervals().options == PlannerOptions()
    tr = planner._transcription(PlanRequest(task="strong").validated(planner.robot))
    w = planner._pack_plan(tr, free)
    parts = tr.unpack(w)
    assert np.allclose(tr.knot_times(parts["durations"], parts["s"]), free.t)
    ix = tr.index()
    assert np.allclose(w[ix["Sigma"]:ix["end"]], np.concatenate([[0.0], np.cumsum(parts["s"])]))
    assert np.isclose(w[ix["end"] - 1], 20.0)
    assert len(w) == tr.n_w and np.array_equal(tr.from_nlp(tr.to_nlp(w)), w)
    with pytest.raises(ValueError, match="free_intervals"):
        Planner(options=PlannerOptions(free_intervals=(1.2, 2.0))).plan(PlanRequest(task="strong"))


def test_the_refinement_retry_from_a_larger_barrier_refines_the_default_plan(strong_plans):
    """``fatrop_refine_mu`` (the refinement's retry, mu 1e-2 instead of the warm 1e-4): the default
    plan carried to grid 40 converges, at or below the grid-20 cost, dynamically accurate."""
    from purpose_planner.plan import resampled

    default, _, _ = strong_plans
    planner = Planner(options=PlannerOptions(passes=("fatrop_refine_mu",), fallback=None))
    req = PlanRequest(task="strong", grid=40)
    plan = planner.plan(req, warm_start=resampled(default, 40))
    assert plan.ok and [p["solver"] for p in plan.passes] == ["fatrop_refine_mu"], plan.message
    assert _cost(plan) <= _cost(default) + 1e-6
    assert plan.max_constraint_violation < 1e-6 and limit_excess(plan.dense(), planner.robot)[0] <= 1e-6
