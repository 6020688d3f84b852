"""The split compile route (purpose_planner.compiled): the solver's functions compiled in pieces
are the uncompiled ones, numerically; the solve is the same; the cache is used; the flags reach gcc.

A small stage-structured NLP (a chain of 8 pendulum-like stages) cut into 18 pieces, compiled
at -O0: a few seconds of gcc.
"""

from __future__ import annotations

import shutil
from typing import Any

import casadi as ca
import numpy as np
import pytest

from purpose_planner import compiled

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")

N = 8


def _nlp() -> tuple[dict, dict, np.ndarray, np.ndarray]:  # (nlp, solver options, lbx, ubx)
    """x_{k+1} = x_k + 0.1 (v_k, -sin(q_k) p + u_k), stage by stage (fatrop's layout)."""
    p = ca.MX.sym("p")
    xs = [ca.MX.sym(f"x{k}", 2) for k in range(N + 1)]
    us = [ca.MX.sym(f"u{k}") for k in range(N)]
    g: list = []
    parts: list = []
    f: ca.MX = ca.MX(0)
    for k in range(N):
        q, v = xs[k][0], xs[k][1]
        g.append(xs[k + 1] - (xs[k] + 0.1 * ca.vertcat(v, -ca.sin(q) * p + us[k])))
        g.append(us[k] * ca.cos(q))                         # a path row per stage
        f = f + us[k] ** 2 + ca.exp(0.1 * q) * v ** 2
        parts += [xs[k], us[k]]
    parts.append(xs[N])
    nlp = {"x": ca.vertcat(*parts), "p": p, "f": f, "g": ca.vertcat(*g)}
    equality = ([True, True, False] * N)
    opts = {"expand": True, "print_time": False, "structure_detection": "auto", "equality": equality,
            "fatrop": {"print_level": 0}}
    lbx = -np.inf * np.ones(3 * N + 2)
    ubx = np.inf * np.ones(3 * N + 2)
    lbx[:2] = ubx[:2] = [1.0, 0.0]                          # the start
    lbx[-2:] = ubx[-2:] = [0.0, 0.0]                        # the end, at rest
    return nlp, opts, lbx, ubx


def test_split_solver_equals_the_uncompiled_one(tmp_path):
    nlp, opts, lbx, ubx = _nlp()
    plain = ca.nlpsol("s", "fatrop", nlp, opts)
    report = compiled.BuildReport()
    fast = compiled.split_compiled_solver("s", "fatrop", nlp, opts, str(tmp_path), ("-O0",), 150, 2, report)
    assert not report.cached and report.pieces > len(report.functions) and report.compile_s > 0
    assert report.functions["nlp_hess_l"] > 3          # the Hessian really is in pieces ...
    assert report.piece_instructions < 1.1 * report.instructions   # ... cut between stages: little recomputed
    rng = np.random.default_rng(0)
    assert "nlp_grad" not in report.functions          # never evaluated by fatrop: CasADi's own
    for fn in ("nlp_hess_l", "nlp_jac_g", "nlp_grad_f", "nlp_f", "nlp_g"):
        a, b = plain.get_function(fn), fast.get_function(fn)
        assert b.class_name() != "SXFunction"          # the compiled pieces, not CasADi's
        args = [rng.normal(size=a.size_in(i)) for i in range(a.n_in())]
        for ra, rb, i in zip(a.call(args), b.call(args), range(a.n_out()), strict=True):
            assert b.sparsity_out(i) == a.sparsity_out(i)
            np.testing.assert_allclose(np.asarray(rb.nonzeros()), np.asarray(ra.nonzeros()), rtol=1e-13, atol=1e-13)
    kw: dict[str, Any] = {"x0": np.zeros(3 * N + 2), "p": 9.81, "lbx": lbx, "ubx": ubx, "lbg": 0,
                          "ubg": [0, 0, np.inf] * N}
    sol_a, sol_b = plain(**kw), fast(**kw)
    assert plain.stats()["success"] and fast.stats()["success"]
    assert fast.stats()["iter_count"] == plain.stats()["iter_count"]
    np.testing.assert_allclose(np.asarray(sol_b["x"]), np.asarray(sol_a["x"]), atol=1e-9)
    # a second build loads the libraries from the cache
    again = compiled.BuildReport()
    cached = compiled.split_compiled_solver("s", "fatrop", nlp, opts, str(tmp_path), ("-O0",), 150, 2, again)
    assert again.cached and again.compile_s == 0.0
    np.testing.assert_allclose(np.asarray(cached(**kw)["x"]), np.asarray(sol_a["x"]), atol=1e-9)


def test_the_flags_reach_gcc(tmp_path):
    nlp, opts, _, _ = _nlp()
    with pytest.raises(RuntimeError, match="gcc failed"):
        compiled.split_compiled_solver("s", "fatrop", nlp, opts, str(tmp_path), ("-O0", "-fno-such-flag"), 10_000)
    assert not any(tmp_path.iterdir())                 # nothing half-built left in the cache
