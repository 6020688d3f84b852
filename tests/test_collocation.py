"""Transcription details: the Bernstein bound of the limits and the stage-wise solver layout."""

import casadi as ca
import numpy as np

from purpose_planner.collocation import bernstein_matrix, build_transcription
from purpose_planner.tasks import PlannerOptions
from purpose_robot.description import REFERENCE_ROBOT


def test_bernstein_coefficients_bound_the_collocation_polynomial():
    """Random degree-5 polynomials through the Legendre points: every value on [0, 1] lies
    between the smallest and largest Bernstein coefficient, and the end coefficients are the
    end values."""
    d = 5
    tau = np.append(0.0, ca.collocation_points(d, "legendre"))
    to_bernstein = np.linalg.inv(bernstein_matrix(tau, d))
    rng = np.random.default_rng(3)
    s = np.linspace(0.0, 1.0, 2001)
    dense_basis = bernstein_matrix(s, d)
    for _ in range(200):
        values = rng.normal(size=d + 1) * rng.uniform(0.1, 5.0)
        b = to_bernstein @ values
        p = dense_basis @ b
        np.testing.assert_allclose(bernstein_matrix(tau, d) @ b, values, atol=1e-9)
        assert p.min() >= b.min() - 1e-9 and p.max() <= b.max() + 1e-9
        np.testing.assert_allclose([p[0], p[-1]], [b[0], b[-1]], atol=1e-12)


def test_stagewise_layout_round_trips_and_has_the_stage_structure():
    tr = build_transcription("strong", 6, 5, False, REFERENCE_ROBOT, PlannerOptions())
    w = np.arange(tr.n_w, dtype=float)
    z = tr.to_nlp(w)
    assert z.size == tr.nlp["x"].numel()
    np.testing.assert_array_equal(tr.from_nlp(z), w)
    st = tr.structure
    assert st["N"] == 6 and sum(st["nx"]) + sum(st["nu"]) == z.size
    assert sum(st["nx"][1:]) + sum(st["ng"]) == len(tr.lbg) == len(st["equality"])
    # every stage carries the duration T as its 7th state, a copy of w[0]
    assert np.all(z[[k * (7 + 33) + 6 for k in range(6)]] == 0.0)
