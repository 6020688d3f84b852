"""Every test process on its own DDS domain (issue 18): a scan of tests/*.py, no ROS.

Two test files on one domain id cross-talk when they run at the same time (two engineers'
suites on this machine, or a parallel run): a tracker of one answers the other's driver. A
domain id computed at run time (``150 + os.getpid() % 80``) collides with another file's
now and then, which is worse than always. So every domain id a test file uses is written as
an integer literal and belongs to that file only.

What counts as a domain id here (read from the syntax tree, not by running anything):

- a constant whose name contains ``DOMAIN`` (``DOMAIN_ID = 120``, ``KILL_DOMAIN = 97``,
  ``DOMAIN_A, DOMAIN_B = 1, 2``): its value must be an integer literal;
- an integer literal passed as ``domain_id=`` / ``domain=``, to ``child_env(...)``, or to a
  parameter named ``domain``/``domain_id`` of a function of the same file (``_run(..., 86)``),
  or the value after ``"--domain-id"`` in a command line (``"55"`` or ``str(DOMAIN_ID)``);
- an expression passed as ``domain_id=`` that is neither a name, an attribute nor a literal is
  "computed at run time" and refused, except ``int(os.environ.get(NAME, "<literal>"))`` (the
  shared default domain of tests/conftest.py, which a developer may move): its literal counts.
"""

from __future__ import annotations

import ast
import re
from collections import defaultdict
from pathlib import Path

TESTS = Path(__file__).resolve().parent
ID_CONSTANT = re.compile(r"DOMAIN")  # constant names (upper case by convention)
ID_ARGUMENT = re.compile(r"^domain(_id)?$")
DDS_MAX_ID = 232  # Fast DDS: port 7400 + 250 * domain must stay below 65536


def _env_default(node: ast.expr) -> int | None:
    """The literal default of ``int(os.environ.get(NAME, "43"))`` (or ``os.getenv``), else None."""
    if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "int"
            and len(node.args) == 1 and isinstance(node.args[0], ast.Call)):
        return None
    inner = node.args[0]
    name = ast.unparse(inner.func)
    if not (name.endswith("environ.get") or name.endswith("getenv")) or len(inner.args) != 2:
        return None
    default = inner.args[1]
    if isinstance(default, ast.Constant) and isinstance(default.value, (str, int)):
        try:
            return int(default.value)
        except ValueError:
            return None
    return None


def _literal_int(node: ast.expr) -> int | None:
    if isinstance(node, ast.Constant) and type(node.value) is int:
        return node.value
    return None


def _is_reference(node: ast.expr) -> bool:
    """A name or attribute (a constant checked where it is defined), or None."""
    return (isinstance(node, (ast.Name, ast.Attribute))
            or isinstance(node, ast.Constant) and node.value is None)


def scan(source: str, filename: str) -> tuple[list[tuple[int, int]], list[str]]:
    """([(domain id, line)], [problems]) of one test file's source."""
    tree = ast.parse(source, filename)
    ids: list[tuple[int, int]] = []
    problems: list[str] = []
    # functions of this file with a domain parameter: name -> positional index
    domain_params: dict[str, int] = {}
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            positional = node.args.posonlyargs + node.args.args
            for i, a in enumerate(positional):
                if ID_ARGUMENT.match(a.arg):
                    domain_params[node.name] = i
            # literal defaults of domain parameters (def f(domain=66)) are ids too
            pairs = list(zip(positional[len(positional) - len(node.args.defaults):], node.args.defaults, strict=True))
            pairs += [(a, d) for a, d in zip(node.args.kwonlyargs, node.args.kw_defaults, strict=True) if d is not None]
            for a, d in pairs:
                if ID_ARGUMENT.match(a.arg) and _literal_int(d) is not None:
                    ids.append((d.value, node.lineno))  # type: ignore[union-attr]

    def take(value: ast.expr, what: str, line: int) -> None:
        if isinstance(value, ast.IfExp):  # a choice between ids: each branch counts
            take(value.body, what, line)
            take(value.orelse, what, line)
            return
        n = _literal_int(value)
        if n is not None:
            ids.append((n, line))
            return
        env = _env_default(value)
        if env is not None:
            ids.append((env, line))
            return
        if not _is_reference(value):
            problems.append(f"{filename}:{line}: {what} = {ast.unparse(value)} is computed at run time; "
                            "write the domain id as an integer literal")

    for node in ast.walk(tree):
        if isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            if node.value is None:
                continue
            for target in targets:
                if isinstance(target, ast.Name) and ID_CONSTANT.search(target.id):
                    take(node.value, target.id, node.lineno)
                elif isinstance(target, ast.Tuple):
                    names = [t.id if isinstance(t, ast.Name) else "" for t in target.elts]
                    if not any(ID_CONSTANT.search(n) for n in names):
                        continue
                    if isinstance(node.value, ast.Tuple) and len(node.value.elts) == len(names):
                        for n, v in zip(names, node.value.elts, strict=True):
                            if ID_CONSTANT.search(n):
                                take(v, n, node.lineno)
                    else:
                        problems.append(f"{filename}:{node.lineno}: {', '.join(names)} = "
                                        f"{ast.unparse(node.value)}: write each domain id as an integer literal")
        if isinstance(node, (ast.List, ast.Tuple, ast.Call)):
            # a command line: ["--domain-id", "55"] (or str(DOMAIN_ID), a reference)
            elts = node.args if isinstance(node, ast.Call) else node.elts
            for flag, value in zip(elts, elts[1:], strict=False):
                if not (isinstance(flag, ast.Constant) and flag.value == "--domain-id"):
                    continue
                if isinstance(value, ast.Constant) and isinstance(value.value, str) and value.value.isdigit():
                    ids.append((int(value.value), node.lineno))
                elif (isinstance(value, ast.Call) and isinstance(value.func, ast.Name) and value.func.id == "str"
                      and len(value.args) == 1):
                    take(value.args[0], "--domain-id", node.lineno)
                else:
                    take(value, "--domain-id", node.lineno)
        if isinstance(node, ast.Call):
            for kw in node.keywords:
                if kw.arg is not None and ID_ARGUMENT.match(kw.arg):
                    take(kw.value, kw.arg, node.lineno)
            func = node.func.id if isinstance(node.func, ast.Name) else (
                node.func.attr if isinstance(node.func, ast.Attribute) else "")
            if func == "child_env" and node.args:
                take(node.args[0], "child_env(domain_id)", node.lineno)
            elif func in domain_params and len(node.args) > domain_params[func]:
                take(node.args[domain_params[func]], f"{func}(domain)", node.lineno)
    return ids, problems


def scan_tests(files: list[Path]) -> tuple[dict[int, set[str]], list[str]]:
    """(domain id -> files using it, problems) over test files."""
    users: dict[int, set[str]] = defaultdict(set)
    problems: list[str] = []
    for f in files:
        ids, found = scan(f.read_text(), f.name)
        problems += found
        for n, line in ids:
            users[n].add(f.name)
            if not 0 <= n <= DDS_MAX_ID:
                problems.append(f"{f.name}:{line}: domain id {n} is outside 0-{DDS_MAX_ID}")
    return users, problems


def test_every_test_file_has_domain_ids_of_its_own_written_as_literals():
    files = sorted(TESTS.glob("*.py"))
    users, problems = scan_tests(files)
    shared = {n: sorted(fs) for n, fs in users.items() if len(fs) > 1}
    problems += [f"domain id {n} is used by {', '.join(fs)}" for n, fs in sorted(shared.items())]
    assert not problems, "\n".join(problems)
    # the scan sees the files it is meant to: the three that computed theirs from the pid and
    # test_param_live's (the other forms are checked on made-up sources below)
    assert {n: users.get(n) for n in (120, 121, 122, 123)} == {
        120: {"test_control_node.py"}, 121: {"test_sea_node.py"}, 122: {"test_sea_node_fast_io.py"},
        123: {"test_param_live.py"}}
    assert len(users) >= 30, sorted(users)  # every process test file has one or more


def test_the_scan_finds_shared_computed_and_positional_ids():
    a = "DOMAIN_ID = 150 + os.getpid() % 80\nrclpy.init(domain_id=DOMAIN_ID)\n"
    ids, problems = scan(a, "a.py")
    assert ids == [] and len(problems) == 1 and "computed at run time" in problems[0]
    b = ("KILL_DOMAIN = 97\nX_DOMAIN, Y_DOMAIN = 5, 6\n"
         "def _run(tmp, process, domain_id):\n    pass\n"
         "def tool(*args, domain=9):\n    pass\n"
         "_run(1, 'p', 86)\nenv = child_env(7)\nrclpy.init(domain_id=8)\n"
         "configure(domain_id=int(os.environ.get('X', '43')))\nf(domain=d + 1)\n")
    ids, problems = scan(b, "b.py")
    assert sorted(n for n, _ in ids) == [5, 6, 7, 8, 9, 43, 86, 97]
    cli_ids, cli_problems = scan("cmd = ['run', '--domain-id', '55']\nf('--domain-id', str(D))\n"
                                 "g(['--domain-id', str(100 + pid)])\n", "d.py")
    assert cli_ids == [(55, 1)] and len(cli_problems) == 1 and "pid" in cli_problems[0]
    assert len(problems) == 1 and "d + 1" in problems[0]
    ids, problems = scan("f(domain_id=D if x else 12)\nf(domain_id=D if x else 150 + pid % 80)\n", "c.py")
    assert ids == [(12, 1)] and len(problems) == 1 and "pid" in problems[0]


def test_two_files_on_one_domain_are_reported(tmp_path):
    (tmp_path / "test_a.py").write_text("DOMAIN_ID = 140\n")
    (tmp_path / "test_b.py").write_text("import x\nx.child_env(140)\n")
    (tmp_path / "test_c.py").write_text("DOMAIN_ID = 300\n")
    users, problems = scan_tests(sorted(tmp_path.glob("*.py")))
    assert users[140] == {"test_a.py", "test_b.py"}
    assert any("outside 0-232" in p for p in problems)
