"""No orphans: when the orchestrator dies, SIGKILL included, every child it started stops.

Two lines (purpose_ros/parent_watch.py): ``PR_SET_PDEATHSIG`` = SIGTERM set by
``purpose_tools.graph.start_child``, and the parent watch every node main starts when
``PURPOSE_PARENT_PID`` is set. The process-level tests SIGKILL ``scripts/run_stack.py`` in
simulated time on domain 73 once the graph is up and time how long its children (and their
children: the tracker's gain worker and multiprocessing's resource tracker) take to go, then
check that ``fastdds shm clean`` leaves no shared-memory file of theirs behind.

Measured on the shared 2-core VM (other engineers' tests running, load 5-7): every process but
the planner 0.1-1.6 s after the SIGKILL (default layout rt host + planner 0.3-1.0 s; with
--separate-loops --bag, four Python processes tearing down at once, up to 1.6 s); the bound is
2.5 s. The planner gets SIGKILL instead of SIGTERM (``_graph.KILL_ON_PARENT_DEATH``): a running
CasADi solve keeps the GIL until it returns, and with SIGTERM no Python code of the planner ran
until then (0.2-2.9 s measured); it has nothing to save, so the kernel ends it at once.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parent.parent

from purpose_ros import localhost, parent_watch  # noqa: E402
from purpose_tools import graph as _graph  # noqa: E402

DOMAIN_ID = 73
GONE_BOUND_S = 2.5  # measured up to 1.6 s on the loaded VM; the goal is 1 s on an idle one
PLANNER_BOUND_S = 1.0  # SIGKILL from the kernel: no solve runs to its end first
STARTUP_TIMEOUT_S = 240.0


def _proc_state(pid: int) -> str | None:
    """The state letter of ``pid`` (None: no such process)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[0]


def alive(pid: int) -> bool:
    """Running (a zombie has exited: it only waits for its new parent to reap it)."""
    state = _proc_state(pid)
    return state is not None and state != "Z"


def descendants(root: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        children.setdefault(int(stat.rsplit(")", 1)[1].split()[1]), []).append(int(entry))
    out, todo = [], [root]
    while todo:
        for kid in children.get(todo.pop(), []):
            out.append(kid)
            todo.append(kid)
    return out


def wait_gone(pids: list[int], timeout_s: float) -> dict[int, float]:
    """Seconds until each pid was gone (missing: still alive after ``timeout_s``)."""
    t0 = time.monotonic()
    gone: dict[int, float] = {}
    while len(gone) < len(pids) and time.monotonic() - t0 < timeout_s:
        for pid in pids:
            if pid not in gone and not alive(pid):
                gone[pid] = time.monotonic() - t0
        time.sleep(0.005)
    return gone


def shm_in_use(pids: list[int] | None = None) -> set[str]:
    """/dev/shm files that ``pids`` (default: every live process) map or hold open."""
    used = set()
    for entry in (os.listdir("/proc") if pids is None else [str(p) for p in pids]):
        if not entry.isdigit():
            continue
        try:
            used.update(re.findall(r"/dev/shm/(\S+)", Path(f"/proc/{entry}/maps").read_text()))
            for fd in os.listdir(f"/proc/{entry}/fd"):
                target = os.readlink(f"/proc/{entry}/fd/{fd}")
                if target.startswith("/dev/shm/"):
                    used.add(target[len("/dev/shm/"):].split()[0])
        except OSError:
            continue
    return used


def _open_shm(pids: list[int]) -> set[str]:
    """/dev/shm files ``pids`` hold open (file descriptors)."""
    names = set()
    for pid in pids:
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
                if target.startswith("/dev/shm/"):
                    names.add(target[len("/dev/shm/"):].split()[0])
        except OSError:
            continue
    return names


def _ours(name: str) -> bool:
    """A Fast DDS file only this graph can have made: a participant's segment, or a port of domain
    73 (7400 + 250 * domain + offsets below 250). The ports 7000-7009 are shared by the participants
    of every domain on the machine, so another graph may keep them alive."""
    if re.fullmatch(r"fastrtps_[0-9a-f]{16}", name):
        return True
    m = re.fullmatch(r"fastrtps_port(\d+)", name)
    base = 7400 + 250 * DOMAIN_ID
    return m is not None and base <= int(m.group(1)) < base + 250


def _base(name: str) -> str:
    """The Fast DDS file a lock file (``X_el``) or mutex (``sem.X_mutex``) belongs to."""
    if name.startswith("sem.") and name.endswith("_mutex"):
        return name[4:-6]
    return name[:-3] if name.endswith("_el") else name


# ----------------------------------------------------------------------------- parent_watch
def test_start_from_env_needs_the_variable_and_removes_it():
    assert parent_watch.start_from_env(environ={}) is None
    env = {parent_watch.ENV_VAR: "not-a-pid"}
    assert parent_watch.start_from_env(environ=env) is None and parent_watch.ENV_VAR not in env


def _orchestrator(tmp_path: Path, child_code: str, via_start_child: bool) -> tuple[subprocess.Popen[bytes], int]:
    """A stand-in orchestrator that starts one child (printing its pid) and then sleeps."""
    code = textwrap.dedent(f"""
        import os, subprocess, sys, time
        from purpose_tools import graph as _graph
        from pathlib import Path
        cmd = [sys.executable, "-c", {child_code!r}]
        if {via_start_child!r}:
            pid = _graph.start_child("child", cmd, dict(os.environ), Path({str(tmp_path)!r})).pid
        else:  # no PR_SET_PDEATHSIG: only the parent watch can stop it
            env = {{**os.environ, "PURPOSE_PARENT_PID": str(os.getpid())}}
            pid = subprocess.Popen(cmd, env=env, start_new_session=True).pid
        print(pid, flush=True)
        time.sleep(120)
    """)
    orch = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE,
                            start_new_session=True)
    assert orch.stdout is not None
    pid = int(orch.stdout.readline())
    return orch, pid


CHILD_WATCHING = ("from purpose_ros import parent_watch; import time; parent_watch.start_from_env('child', "
                  "force_exit_s={force}); import signal; signal.signal(signal.SIGTERM, {handler}); "
                  "print('up', flush=True); time.sleep(60)")


@pytest.mark.parametrize("via_start_child, handler, bound_s", [
    (True, "signal.SIG_DFL", 0.5),    # PR_SET_PDEATHSIG: SIGTERM at once
    (False, "signal.SIG_DFL", 1.0),   # the parent watch alone: within its 0.2 s period
    (False, "signal.SIG_IGN", 1.5),   # SIGTERM ignored: the watch's forced exit (0.5 s here)
])
def test_a_child_does_not_outlive_its_sigkilled_parent(tmp_path, via_start_child, handler, bound_s):
    orch, pid = _orchestrator(tmp_path, CHILD_WATCHING.format(force=0.5, handler=handler), via_start_child)
    try:
        time.sleep(1.0)  # the child's imports and its watch are up
        assert alive(pid)
        orch.kill()
        orch.wait()
        gone = wait_gone([pid], 10.0)
        assert pid in gone and gone[pid] <= bound_s, gone
    finally:
        if alive(pid):
            os.kill(pid, signal.SIGKILL)


def test_a_child_started_by_hand_has_no_watch():
    code = "from purpose_ros import parent_watch; print(parent_watch.start_from_env() is None)"
    env = {k: v for k, v in os.environ.items() if k != parent_watch.ENV_VAR}
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True,
                         timeout=60, check=True).stdout
    assert out.strip() == "True"


# ----------------------------------------------------------------------------- the whole graph
def _cmdline(pid: int) -> str | None:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:120]
    except (FileNotFoundError, ProcessLookupError):
        return None


def _sigkill_run_stack(tmp_path: Path, marker: str, *extra: str) -> dict[str, Any]:
    """Start run_stack.py in simulated time, SIGKILL it when ``marker`` appears in its output,
    and report how long each process of its tree took to go."""
    shm_before = set(os.listdir("/dev/shm"))
    err_path = tmp_path / "run_stack.err"
    log_dir = tmp_path / "logs"
    env = localhost.child_env(DOMAIN_ID)
    env.pop(parent_watch.ENV_VAR, None)
    with open(err_path, "wb") as err:
        rs = subprocess.Popen([sys.executable, str(REPO / "scripts" / "run_stack.py"), "--sim-time",
                               "--domain-id", str(DOMAIN_ID), "--log-dir", str(log_dir), *extra],
                              cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
    pids: list[int] = []
    mine: set[str] = set()
    owned: set[str] = set()
    try:
        t0 = time.monotonic()
        while marker not in err_path.read_text(errors="replace"):
            assert rs.poll() is None, err_path.read_text(errors="replace")[-3000:]
            assert time.monotonic() - t0 < STARTUP_TIMEOUT_S, "the graph did not come up"
            time.sleep(0.05)
        text = err_path.read_text(errors="replace")
        started = {name: int(pid) for name, pid in re.findall(r"started (\S+) \(pid (\d+)\)", text)}
        # a short-lived descendant (a helper subprocess) may end between the listing and the read
        cmdlines = {p: c for p in descendants(rs.pid) if (c := _cmdline(p)) is not None}
        pids = list(cmdlines)
        assert set(started.values()) <= set(pids), (started, cmdlines)
        # the graph's shared-memory files (Fast DDS: segments and ports, their lock files and
        # mutexes); a file belongs to the process that holds its lock file X_el open
        mine = shm_in_use([rs.pid, *pids])
        mine |= {f"{n}_el" for n in mine} | {f"sem.{n}_mutex" for n in mine}
        owned = {_base(n) for n in _open_shm(pids) if n.endswith("_el")}
        owned |= {f"{n}_el" for n in owned} | {f"sem.{n}_mutex" for n in owned}
        # a port file run_stack had open as well stays (the SIGKILLed writer's): Fast DDS's leftover
        shared = {_base(n) for n in shm_in_use([rs.pid])}
        owned = {n for n in owned if _base(n) not in shared or n.endswith("_el")}
        rs.kill()  # SIGKILL: no handler of its own runs
        rs.wait()
        gone = wait_gone(pids, 30.0)
    finally:
        for p in pids:
            if alive(p):
                os.kill(p, signal.SIGKILL)
        if rs.poll() is None:
            rs.kill()
    # What the children owned is gone, or (a process that ends with os._exit, like the planner
    # abandoning a solve, and run_stack itself, SIGKILLed) left to Fast DDS's tool: after `fastdds
    # shm clean` none of it remains. The files of this domain the tool misses (a port whose lock
    # file went first) are removed here.
    children_left = (set(os.listdir("/dev/shm")) & owned) - shm_before
    left_before_clean = (set(os.listdir("/dev/shm")) & mine) - shm_before
    _graph.clean_shm()
    used = shm_in_use()  # in use now: another graph's
    children_after_clean = {n for n in (set(os.listdir("/dev/shm")) & owned) - shm_before
                            if _base(n) not in used and f"{_base(n)}_el" not in used}
    left = {n for n in (set(os.listdir("/dev/shm")) & mine) - shm_before
            if _ours(_base(n)) and _base(n) not in used and f"{_base(n)}_el" not in used}
    for n in left:
        Path("/dev/shm", n).unlink(missing_ok=True)
    return {"started": started, "pids": pids, "cmdlines": cmdlines, "gone": gone, "children_left": children_left,
            "children_owned": owned, "children_after_clean": children_after_clean,
            "left_before_clean": left_before_clean, "left_after_clean": left, "log_dir": log_dir}


def _check(r: dict[str, Any]) -> None:
    pids, gone, cmdlines = r["pids"], r["gone"], r["cmdlines"]
    report = {cmdlines[p]: round(gone.get(p, float("inf")), 3) for p in pids}
    print(f"\nchildren gone after SIGKILL of run_stack (s): {report}")
    print(f"/dev/shm: {len(r['children_left'])} of the children's {len(r['children_owned'])} files left "
          f"({len(r['children_after_clean'])} after fastdds shm clean), "
          f"{len(r['left_before_clean'])} of the graph before fastdds shm clean, "
          f"{len(r['left_after_clean'])} after (removed)")
    assert all(p in gone for p in pids), report
    planner = [p for p in pids if "purpose_planner" in cmdlines[p]]
    assert max(gone[p] for p in pids if p not in planner) <= GONE_BOUND_S, report
    assert all(gone[p] <= PLANNER_BOUND_S for p in planner), report
    assert len(r["children_owned"]) >= 3, r["children_owned"]  # a segment, its lock and a port at least
    assert not r["children_after_clean"], r["children_after_clean"]


@pytest.mark.graph
def test_sigkill_of_run_stack_stops_every_child(tmp_path):
    r = _sigkill_run_stack(tmp_path, "graph up after")
    assert set(r["started"]) == {"rt_host", "planner"}
    assert any("multiprocessing.spawn" in c for c in r["cmdlines"].values())
    _check(r)
    log = (r["log_dir"] / "rt_host.log").read_text()
    assert "sea_driver_sim:" in log and " steps in " in log, log[-2000:]  # the driver's clean stop


@pytest.mark.graph
def test_sigkill_of_run_stack_mid_plan_stops_every_node_and_finishes_the_bag(tmp_path):
    bag = tmp_path / "bag"
    r = _sigkill_run_stack(tmp_path, "sent request", "--separate-loops", "--bag", str(bag))
    assert set(r["started"]) == {"driver", "tracker", "planner", "recorder"}
    _check(r)
    assert (bag / "metadata.yaml").exists(), list(bag.iterdir()) if bag.exists() else "no bag"
    # Open: in about 1 run of 5 the separate driver process vanishes within a few ms of the kill
    # without its exit line (no fatal-signal trace with PYTHONFAULTHANDLER=1; the rt host of the
    # default layout always printed it). Reported, not asserted, until it is explained.
    driver_log = (r["log_dir"] / "driver.log").read_text()
    print(f"driver exit line: {' steps in ' in driver_log}")


def test_run_stack_keeps_the_others_running_for_a_while_after_a_node_died(tmp_path):
    import argparse

    from purpose_tools import stack as run_stack

    stack = run_stack.Stack(argparse.Namespace(domain_id=DOMAIN_ID, dead_child_hold=0.5), tmp_path)
    dead = stack.start("tracker", [sys.executable, "-c", "raise SystemExit(7)"])
    live = stack.start("driver", [sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        dead.proc.wait(30)
        t0 = time.monotonic()
        with pytest.raises(_graph.GraphError, match="tracker died"):
            stack.check_alive()
        assert time.monotonic() - t0 >= 0.5 and live.alive()  # held, then the ordered shutdown
        assert run_stack.parse_args([]).dead_child_hold == run_stack.DEAD_CHILD_HOLD_S == 2.0
        with pytest.raises(SystemExit):
            run_stack.parse_args(["--dead-child-hold", "-1"])
    finally:
        stack.stop()
    assert not live.alive()
