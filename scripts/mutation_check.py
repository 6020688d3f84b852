#!/usr/bin/env python3
"""Mutation check of the critical cores: does the test suite catch a flipped sign or constant?

    .venv/bin/python scripts/mutation_check.py            # every mutant, a table (a few minutes)
    .venv/bin/python scripts/mutation_check.py --list     # the mutants only

Each mutant changes one expression in one core (the model, manipulability, the TV-LQR, the SEA
torque loop, the planner's interval-error check) in a temporary git worktree of HEAD, runs the
test files that cover that core there, and counts the mutant caught if they fail. A survivor is
a test gap: the README's test section lists what was found and fixed. The compiled TV-LQR
functions come from the disk cache of the unmutated code, so the mutants target the reference
(numpy) path that the tests compare them against.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutant:
    name: str
    path: str
    original: str
    mutated: str
    tests: tuple[str, ...]


MODEL_TESTS = ("tests/test_model.py",)
MANIP_TESTS = ("tests/test_manipulability.py",)
LQR_TESTS = ("tests/test_control_tvlqr.py", "tests/test_control_tvlqr_fast.py")
LOOP_TESTS = ("tests/test_sea_torque_loop.py",)
PLAN_TESTS = ("tests/test_planner.py",)

MUTANTS: tuple[Mutant, ...] = (
    Mutant("model: relative joint angle subtracted", "purpose_robot/model.py",
           "phi.append(phi[-1] + q[i])", "phi.append(phi[-1] - q[i])", MODEL_TESTS),
    Mutant("model: link direction's y flipped", "purpose_robot/model.py",
           "direction = ca.vertcat(ca.sin(phi[i]), -ca.cos(phi[i]))",
           "direction = ca.vertcat(ca.sin(phi[i]), ca.cos(phi[i]))", MODEL_TESTS),
    Mutant("model: RNEA centripetal sign", "purpose_robot/model.py",
           "return alpha[i] * length * e_perp - omega[i] ** 2 * r",
           "return alpha[i] * length * e_perp + omega[i] ** 2 * r", MODEL_TESTS),
    Mutant("model: RNEA payload gravity sign", "purpose_robot/model.py",
           "f_next = payload_kg * (a_ee - gravity)", "f_next = payload_kg * (a_ee + gravity)", MODEL_TESTS),
    Mutant("model: link inertia halved in M", "purpose_robot/model.py",
           "link.inertia_kgm2 * (Jw.T @ Jw)", "0.5 * link.inertia_kgm2 * (Jw.T @ Jw)", MODEL_TESTS),
    Mutant("manipulability: 1/beta cross term sign", "purpose_planner/manipulability.py",
           "quad = a11 * v[0] ** 2 + 2 * a12 * v[0] * v[1] + a22 * v[1] ** 2",
           "quad = a11 * v[0] ** 2 - 2 * a12 * v[0] * v[1] + a22 * v[1] ** 2", MANIP_TESTS),
    Mutant("manipulability: 1/alpha adjugate sign", "purpose_planner/manipulability.py",
           "quad_adj = a22 * v[0] ** 2 - 2 * a12 * v[0] * v[1] + a11 * v[1] ** 2",
           "quad_adj = a22 * v[0] ** 2 + 2 * a12 * v[0] * v[1] + a11 * v[1] ** 2", MANIP_TESTS),
    Mutant("manipulability: det(J J') sign", "purpose_planner/manipulability.py",
           "det = a11 * a22 - a12**2", "det = a11 * a22 + a12**2", MANIP_TESTS),
    Mutant("TV-LQR: Riccati closed-loop sign", "purpose_control/tvlqr.py",
           "Pk = Q + AT[k] @ Pk @ (A[k] - B[k] @ Kk)", "Pk = Q + AT[k] @ Pk @ (A[k] + B[k] @ Kk)", LQR_TESTS),
    Mutant("TV-LQR: a cofactor's sign in the 3x3 solve", "purpose_control/tvlqr.py",
           "c00, c10, c20 = e * i - f * h, f * g - d * i, d * h - e * g\n    det = a * c00",
           "c00, c10, c20 = e * i - f * h, d * i - f * g, d * h - e * g\n    det = a * c00", LQR_TESTS),
    Mutant("TV-LQR: gains 1 % too large", "purpose_control/tvlqr.py",
           "Kk = solve(R + BtP @ B[k], BtP @ A[k])", "Kk = 1.01 * solve(R + BtP @ B[k], BtP @ A[k])", LQR_TESTS),
    Mutant("torque loop: proportional sign", "sea_driver_sim/torque_loop.py",
           "u = ref + self._kp[i] * e + self._kd[i] * de", "u = ref - self._kp[i] * e + self._kd[i] * de",
           LOOP_TESTS),
    Mutant("torque loop: DOB added instead of subtracted", "sea_driver_sim/torque_loop.py",
           "u -= d_hat", "u += d_hat", LOOP_TESTS),
    Mutant("torque loop: derivative sign", "sea_driver_sim/torque_loop.py",
           "(e_prev[i] - ts) / self.period_s", "(ts - e_prev[i]) / self.period_s", LOOP_TESTS),
    Mutant("interval error: RK4 drops k4", "purpose_planner/planner.py",
           "x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)", "x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k3)", PLAN_TESTS),
    Mutant("interval error: linear torque held constant", "purpose_planner/planner.py",
           "        us = us + rate * step[None, :]\n", "        us = us + 0.0 * rate * step[None, :]\n", PLAN_TESTS),
)


def run_mutant(tree: Path, m: Mutant, python: str) -> tuple[bool, float, str]:
    """(caught, seconds, the last line pytest printed) for one mutant, applied and restored."""
    f = tree / m.path
    text = f.read_text()
    if text.count(m.original) != 1:
        raise SystemExit(f"mutant {m.name!r}: its original text is not exactly once in {m.path}")
    f.write_text(text.replace(m.original, m.mutated))
    t0 = time.monotonic()
    try:
        env = dict(os.environ, PYTHONPATH=str(tree), PYTHONDONTWRITEBYTECODE="1")
        proc = subprocess.run([python, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *m.tests],
                              cwd=tree, env=env, capture_output=True, text=True, timeout=900)
    finally:
        f.write_text(text)
    lines = [ln for ln in proc.stdout.strip().splitlines() if ln.strip()]
    return proc.returncode != 0, time.monotonic() - t0, lines[-1] if lines else ""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--list", action="store_true", help="print the mutants and exit")
    ap.add_argument("--python", default=sys.executable)
    a = ap.parse_args(argv)
    if a.list:
        for m in MUTANTS:
            print(f"{m.name}: {m.path}: {m.original!r} -> {m.mutated!r} ({', '.join(m.tests)})")
        return 0
    with tempfile.TemporaryDirectory(prefix="mutation_") as tmp:
        tree = Path(tmp) / "tree"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(tree), "HEAD"],
                       check=True, capture_output=True)
        try:
            clean_caught, _, clean_last = run_mutant(tree, Mutant("none", MUTANTS[0].path, MUTANTS[0].original,
                                                                  MUTANTS[0].original,
                                                                  tuple(sorted({t for m in MUTANTS for t in m.tests}))),
                                                     a.python)
            if clean_caught:  # the unmutated tree must pass, or every "catch" means nothing
                print(f"the unmutated tests fail: {clean_last}", file=sys.stderr)
                return 1
            rows, survived = [], 0
            for m in MUTANTS:
                caught, secs, last = run_mutant(tree, m, a.python)
                survived += not caught
                verdict = "caught" if caught else "**survived**"
                rows.append(f"| {m.name} | `{m.path}` | {verdict} | {secs:.0f} s | {last} |")
                print(rows[-1], flush=True)
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)], capture_output=True)
    print(f"\n{time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC: {len(MUTANTS) - survived} of {len(MUTANTS)} "
          f"mutants caught\n")
    print("| mutant | file | result | time | pytest's last line |\n|---|---|---|---|---|")
    print("\n".join(rows))
    return 1 if survived else 0


if __name__ == "__main__":
    raise SystemExit(main())
