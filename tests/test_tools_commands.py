"""The installed commands and the thin scripts (issue 17 item 3): every ``purpose-*`` command of
pyproject's [project.scripts] is in the venv's bin after ``pip install -e`` and answers ``--help``
with exit 0, as does every ``scripts/*.py`` entry point; the scripts hold no library code and no
test or bench reaches into scripts/ through sys.path."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
# The commands the README and docs/tools.md name, and what each runs (typed in, not read back).
COMMANDS = {
    "purpose-stack": "purpose_tools.stack:main",
    "purpose-plan": "purpose_planner.__main__:main",
    "purpose-request": "purpose_tools.request:main",
    "purpose-topic": "purpose_tools.topic:main",
    "purpose-node": "purpose_tools.node:main",
    "purpose-record": "purpose_tools.record:main",
    "purpose-bag": "purpose_tools.analyze_bag:main",
    "purpose-bag-info": "purpose_tools.bag_info:main",
    "purpose-bag-recover": "purpose_tools.bag_recover:main",
}
SCRIPTS = ["run_stack", "plan_request", "ros2_topic", "ros2_node", "record", "bag_recover", "bag_info",
           "analyze_bag", "parameter_docs", "plot_robots"]
NOT_ENTRY_POINTS = {"mutation_check.py"}  # a developer's script of its own (README "Tests")
HELP_TIMEOUT_S = 180.0  # every --help at once on a loaded 2-core machine


def _run_all(cmds: dict[str, list[str]]) -> dict[str, subprocess.CompletedProcess[str]]:
    """Run the commands side by side (each imports numpy, some rclpy: ~1 s each alone)."""
    procs = {name: subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for name, cmd in cmds.items()}
    done = {}
    for name, proc in procs.items():
        out, err = proc.communicate(timeout=HELP_TIMEOUT_S)
        done[name] = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    return done


def test_pyproject_installs_exactly_the_documented_commands() -> None:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert project["project"]["scripts"] == COMMANDS
    assert "purpose_tools" in project["tool"]["setuptools"]["packages"]
    assert "purpose_tools" in project["tool"]["mypy"]["files"]


def test_every_installed_command_and_script_answers_help() -> None:
    missing = [name for name in COMMANDS if not (BIN / name).is_file()]
    assert not missing, f"not in {BIN}: {missing} (run .venv/bin/pip install -e . --no-deps)"
    cmds = {name: [str(BIN / name), "--help"] for name in COMMANDS}
    # The scripts run the same mains (test_scripts_are_thin_entry_points): the main command and
    # the one with no installed command are run here too.
    cmds |= {f"scripts/{s}.py": [sys.executable, str(REPO / "scripts" / f"{s}.py"), "--help"]
             for s in ("run_stack", "parameter_docs")}
    for name, res in _run_all(cmds).items():
        assert res.returncode == 0, f"{name} --help: exit {res.returncode}\n{res.stderr[-2000:]}"
        assert res.stdout.lstrip().startswith("usage:"), f"{name} --help printed:\n{res.stdout[:500]}"
        assert "Traceback" not in res.stderr, f"{name}:\n{res.stderr[-2000:]}"


def test_scripts_are_thin_entry_points() -> None:
    found = sorted(p.name for p in (REPO / "scripts").glob("*.py") if p.name not in NOT_ENTRY_POINTS)
    assert found == sorted(f"{s}.py" for s in SCRIPTS)
    for name in found:
        text = (REPO / "scripts" / name).read_text()
        imports = re.findall(r"^from (purpose_tools\.\w+) import main$", text, flags=re.M)
        assert len(imports) == 1, f"scripts/{name}: not one 'from purpose_tools.X import main'"
        spec = importlib.util.find_spec(imports[0])
        assert spec is not None and spec.origin is not None, f"scripts/{name}: no module {imports[0]}"
        assert re.search(r"^def main\(", Path(spec.origin).read_text(), flags=re.M), f"{imports[0]} has no main"
        assert len(text.splitlines()) <= 15 and "def " not in text, f"scripts/{name} holds code"


def test_no_test_or_bench_puts_scripts_on_sys_path() -> None:
    pattern = re.compile(r"sys\.path\.insert\([^)]*scripts")
    offenders = [str(p.relative_to(REPO)) for folder in ("tests", "bench") for p in (REPO / folder).glob("*.py")
                 if pattern.search(p.read_text())]
    assert not offenders, offenders
