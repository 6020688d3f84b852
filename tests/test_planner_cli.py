"""``python -m purpose_planner plan``: exit codes, one-line errors, the plan file, weight overrides."""

import json

import pytest

from msgs_json import validate
from purpose_planner.__main__ import EXIT_BAD_INPUT, EXIT_OK, main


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
