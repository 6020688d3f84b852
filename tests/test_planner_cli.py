"""``python -m purpose_planner plan``: exit codes, one-line errors, the plan file, weight overrides."""

import io
import json
import re
import sys

import pytest

from msgs_json import validate
from purpose_planner import progress as progress_module
from purpose_planner.__main__ import EXIT_BAD_INPUT, EXIT_OK, main
from purpose_planner.progress import Iterate, SolverProgress, parse_row


@pytest.mark.parametrize("argv, needle", [
    (["--task", "juggle"], "task"),
    (["--task", "strong", "--payload", "nan"], "finite"),
    (["--task", "strong", "--payload", "-1"], "payload_kg"),
    (["--task", "strong", "--target", "0", "0.9"], "reach"),
    (["--task", "strong", "--grid", "2"], "grid"),
    (["--task", "strong", "--grid", "many"], "invalid int"),
    (["--task", "strong", "--target", "0", "x"], "not a number"),
    (["--task", "blend", "--weight", "R_t"], "NAME=VALUE"),
    (["--task", "blend", "--weight", "R_t=1,2"], "one value"),
    (["--task", "blend", "--weight", "R_x=3"], "R_x"),
    (["--task", "blend", "--weight", "R_pv=-1"], "R_pv"),
    (["--task", "blend", "--weight", "R_u=1,2"], "R_u"),
])
def test_bad_input_is_one_line_and_exit_2(argv, needle, capsys):
    assert main(["plan", *argv]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    assert needle in err.splitlines()[-1]  # one line says what is wrong (argparse: after its usage)


def test_plan_with_a_weight_override_writes_a_valid_plan(tmp_path, capsys):
    out = tmp_path / "plan.json"
    argv = ["plan", "--task", "strong", "--grid", "8", "--target", "0.3", "0.5", "--payload", "2",
            "--weight", "R_t=50", "--weight", "R_u=1,2,3", "--out", str(out)]
    assert main(argv) == EXIT_OK
    assert "status ok" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    validate("plan", doc)
    assert doc["request"]["weights"]["R_t"] == 50.0 and doc["request"]["weights"]["R_u"] == [1.0, 2.0, 3.0]
    assert doc["request"]["weights"]["R_pf"] == 50.0  # the rest stays the task's Table I


# --- the solver's progress on stderr (purpose_planner.progress) -------------------------------

FATROP_ROW = "  12  1.22489784e+01 1.12e-01 9.53e+00   -1.7 1.71e+00      -  1.00e+00   1.00e+00f  1"
IPOPT_ROW = "  13r 1.1186887e+01 2.25e-02 7.52e-01  -1.7 1.50e-01    -  1.00e+00 1.00e+00f  1"
SQP_ROW = "   3   7.089531e+00  1.65e-03  1.05e-01  4.06e-02       -  1  - "
NOT_ROWS = ["iter    objective   inf_pr   inf_du lg(mu)    ||d||   lg(rg)   alpha_du   alpha_pr ls",
            "  iref iter 0  residual = 4.44e-16", "Number of Iterations....: 53", "", "EXIT: Optimal Solution Found."]
PROGRESS_LINE = re.compile(r"^  solving +([\d.]+) s: (\w+) iteration (\d+), objective (\S+), "
                           r"constraint violation (\S+)$")


def test_log_rows_of_the_three_solvers_are_parsed():
    row = parse_row("fatrop", FATROP_ROW)
    assert row == Iterate("fatrop", 12, 12.2489784, 0.112, 9.53)
    assert parse_row("ipopt", IPOPT_ROW) == Iterate("ipopt", 13, 11.186887, 0.0225, 0.752)
    assert parse_row("sqp", SQP_ROW) == Iterate("sqp", 3, 7.089531, 1.65e-3, 0.105)
    assert parse_row("fatrop", "   0 -3.1e+02 2.50e-01 5.00e-01   -1.0").objective == -310.0
    for line in NOT_ROWS:
        assert parse_row("fatrop", line) is None, line


def test_progress_prints_every_half_second_after_half_a_second():
    now = [0.0]
    out = io.StringIO()
    saved = sys.stdout
    progress = SolverProgress(stream=out, objective_scale=1e-3, clock=lambda: now[0])
    with progress.solving("fatrop"):
        for k in range(33):            # an iteration every 1/16 s for 2 s, written in pieces
            now[0] = k / 16
            sys.stdout.write(f"{k:4d}  {1e-3 * (100 - k):.8e} {10.0 ** -k:.2e} 1.0e-01   -1.0")
            sys.stdout.write(" 0.0e+00\n")
    lines = out.getvalue().splitlines()
    assert [PROGRESS_LINE.match(line).group(3) for line in lines] == ["8", "16", "24", "32"], lines
    assert PROGRESS_LINE.match(lines[0]).group(4) == "92" and progress.rows == 33
    assert sys.stdout is saved   # put back


def _solve(monkeypatch, tmp_path, capsys, argv, every_row=False):
    """Run ``plan`` (its --out read back) with the real solver; progress lines on stderr."""
    made = []

    class EveryRow(SolverProgress):
        def __init__(self, **kw):
            super().__init__(**{**kw, "after_s": 0.0, "interval_s": 0.0} if every_row else kw)
            made.append(self)

    monkeypatch.setattr(progress_module, "SolverProgress", EveryRow)
    out = tmp_path / "plan.json"
    code = main(["plan", *argv, "--out", str(out)])
    captured = capsys.readouterr()
    matches = [PROGRESS_LINE.match(line) for line in captured.err.splitlines()]
    return code, json.loads(out.read_text()), captured.out, [m for m in matches if m], made


SMALL = ["--task", "strong", "--grid", "8", "--target", "0.3", "0.5", "--payload", "2"]


def test_progress_rows_are_the_solvers_iterations(monkeypatch, tmp_path, capsys):
    """With the throttle off every log row is printed: fatrop's rows are its iterations 0..n,
    n its own iteration count, the last objective the pass's (the plan file, an independent
    path through the solver's stats and solution)."""
    code, doc, stdout, lines, made = _solve(monkeypatch, tmp_path, capsys, SMALL, every_row=True)
    assert code == EXIT_OK and len(made) == 1
    fatrop = next(p for p in doc["passes"] if p["solver"] == "fatrop")
    rows = [m for m in lines if m.group(2) == "fatrop"]
    assert [int(m.group(3)) for m in rows] == list(range(fatrop["iterations"] + 1))
    assert float(rows[-1].group(4)) == pytest.approx(fatrop["objective"], rel=1e-5)
    assert float(rows[-1].group(5)) < 1e-5
    assert "status ok" in stdout and "iter " not in stdout and "Fatrop" not in stdout  # the log stays off stdout


def test_quiet_prints_no_progress(monkeypatch, tmp_path, capsys):
    code, _, stdout, lines, made = _solve(monkeypatch, tmp_path, capsys, [*SMALL, "--quiet"], every_row=True)
    assert code == EXIT_OK and "status ok" in stdout
    assert lines == [] and made == []


def test_progress_on_a_slow_solve(monkeypatch, tmp_path, capsys):
    """A fine grid (2-5 s here): a line every 0.5 s from 0.5 s on, not one per iteration."""
    code, doc, _, lines, _ = _solve(monkeypatch, tmp_path, capsys, ["--task", "strong", "--grid", "40"])
    assert code == EXIT_OK
    fatrop = next(p for p in doc["passes"] if p["solver"] == "fatrop")
    per_iteration = fatrop["time_s"] / fatrop["iterations"]
    elapsed = [float(m.group(1)) for m in lines]
    iterations = [int(m.group(3)) for m in lines]
    # from 0.5 s on, at most one line per 0.5 s, at the first iteration after each 0.5 s
    expected_min = int((doc["solve_time_s"] - 0.5 - per_iteration) // (0.5 + per_iteration)) + 1
    assert max(expected_min, 0) <= len(lines) <= doc["solve_time_s"] / 0.5 + 1, (lines, doc["solve_time_s"])
    assert all(t >= 0.45 for t in elapsed[:1])
    assert all(b - a >= 0.45 for a, b in zip(elapsed[:-1], elapsed[1:], strict=True))
    assert iterations == sorted(iterations) and len(lines) < fatrop["iterations"] / 4


def test_ipopt_and_sqp_rows_are_read_too(capsys):
    """The IPOPT first pass (the fallback's solver) and the SQP pass log through the same path."""
    from purpose_planner.collocation import OBJECTIVE_SCALE
    from purpose_planner.planner import Planner
    from purpose_planner.tasks import PlannerOptions, PlanRequest

    out = io.StringIO()
    progress = SolverProgress(stream=out, after_s=0.0, interval_s=0.0, objective_scale=OBJECTIVE_SCALE)
    planner = Planner(options=PlannerOptions(passes=("ipopt", "sqp"), solver_log=True), progress=progress)
    plan = planner.plan(PlanRequest(task="strong", grid=8, target_m=(0.3, 0.5), payload_kg=2.0))
    assert plan.ok
    lines = [PROGRESS_LINE.match(line) for line in out.getvalue().splitlines()]
    ipopt = next(p for p in plan.passes if p["solver"] == "ipopt")
    assert [int(m.group(3)) for m in lines if m.group(2) == "ipopt"] == list(range(ipopt["iterations"] + 1))
    assert [m for m in lines if m.group(2) == "sqp"], "the SQP pass's row 0 at least"
    assert "inf_pr" not in capsys.readouterr().out   # the raw log went to the reader, not to stdout
