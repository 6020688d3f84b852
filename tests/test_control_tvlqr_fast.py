"""The compiled gain computation (issue 14, item 3) equals the reference numpy computation."""

from __future__ import annotations

import numpy as np
import pytest

from purpose_control import tvlqr
from purpose_control.evaluation import quintic_reference


@pytest.mark.parametrize("duration_s", [0.005, 0.0317, 1.0, 4.0])
def test_fast_gains_equal_the_reference_computation(duration_s: float) -> None:
    # 5, 31, 1000 and 4000 steps: shorter than a chunk, a remainder, whole chunks
    ref = quintic_reference(np.array([2.0, -1.0, 0.7]), duration_s, 6.0)
    fast = tvlqr.compute_gains(ref, 6.0, method="fast")
    slow = tvlqr.compute_gains(ref, 6.0, method="reference")
    assert fast.n_steps == slow.n_steps == round(duration_s / tvlqr.CONTROL_PERIOD_S)
    scale = np.abs(slow.k_lqr).max()
    np.testing.assert_allclose(fast.k_lqr, slow.k_lqr, rtol=0.0, atol=1e-10 * scale)
    np.testing.assert_allclose(fast.k_hold_lqr, slow.k_hold_lqr, rtol=1e-12)
    assert fast.a_d is not None and slow.a_d is not None and fast.b_d is not None and slow.b_d is not None
    np.testing.assert_allclose(fast.a_d, slow.a_d, rtol=0.0, atol=1e-13)
    np.testing.assert_allclose(fast.b_d, slow.b_d, rtol=0.0, atol=1e-13)
    np.testing.assert_array_equal(fast.x_hold, slow.x_hold)


def test_fast_riccati_pass_equals_the_numpy_pass_on_a_random_system() -> None:
    rng = np.random.default_rng(4)
    N = 3 * tvlqr.RICCATI_CHUNK + 5
    A = np.eye(6) + 0.01 * rng.standard_normal((N, 6, 6))
    B = 0.01 * rng.standard_normal((N, 6, 3))
    o = tvlqr.LqrOptions()
    Qf = np.diag(rng.uniform(1.0, 1e4, 6))
    K, P = tvlqr.riccati_backward(A, B, o.Q, o.R, Qf)
    Kf, P0 = tvlqr.riccati_backward_fast(A, B, o.Q, o.R, Qf)
    np.testing.assert_allclose(Kf, K, rtol=0.0, atol=1e-10 * np.abs(K).max())
    np.testing.assert_allclose(P0[0], P[0], rtol=1e-10)


def test_fast_riccati_needs_diagonal_weights() -> None:
    A = np.tile(np.eye(6), (2, 1, 1))
    B = np.zeros((2, 6, 3))
    Q = np.eye(6)
    Q[0, 1] = Q[1, 0] = 0.1
    with pytest.raises(ValueError):
        tvlqr.riccati_backward_fast(A, B, Q, np.eye(3), np.eye(6))


def test_fast_gains_are_faster_on_a_4_s_plan() -> None:
    ref = quintic_reference(np.array([2.0, -1.0, 0.7]), 4.0, 6.0)
    tvlqr.compute_gains(ref, 6.0, method="fast")  # compiled / loaded once
    fast = min(tvlqr.compute_gains(ref, 6.0, method="fast").compute_time_s for _ in range(3))
    slow = min(tvlqr.compute_gains(ref, 6.0, method="reference").compute_time_s for _ in range(2))
    assert fast < 0.6 * slow, (fast, slow)
