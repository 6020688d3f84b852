"""Process helpers shared by the orchestrator (``run_stack.py``) and the graph tests.

ROS-free: starting children with loopback DDS in their own process group, stopping them with
SIGINT then SIGTERM then SIGKILL, checking that their UDP sockets are bound to 127.0.0.1 only,
cleaning Fast DDS shared-memory leftovers, and the end-effector kinematics the summary needs.
"""

from __future__ import annotations

import ctypes
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from purpose_robot.description import REFERENCE_ROBOT

REPO = Path(__file__).resolve().parent.parent
PYTHON = sys.executable

# Shutdown escalation (s): SIGINT, wait; SIGTERM, wait; SIGKILL.
SIGINT_GRACE_S = 6.0
SIGTERM_GRACE_S = 3.0
RECORDER_SIGINT_GRACE_S = 15.0  # the recorder finalises the bag on SIGINT: give it longer
# ... the planner frees its solvers on SIGINT: the Panda's strong passes (1.4 GB) took 4.1 s at load
# 5, and at load 7-9 the node outlived the 6 s (SIGTERM, once SIGKILL; 2026-12-24)
PLANNER_SIGINT_GRACE_S = 20.0


class GraphError(RuntimeError):
    """A step of running the graph failed (a node died, a wait timed out, a check failed)."""


@dataclass
class Child:
    """One started process.

    Attributes:
        name: short name used in messages (driver, tracker, planner, recorder).
        cmd: argv.
        proc: the process (leader of its own process group).
        log_path: file holding its stdout and stderr.
    """

    name: str
    cmd: list[str]
    proc: subprocess.Popen[bytes]
    log_path: Path
    escalated: list[str] = field(default_factory=list)
    _log: IO[bytes] | None = None

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def tail(self, n_lines: int = 15) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(f"    [{self.name}] {line}" for line in lines[-n_lines:])


PR_SET_PDEATHSIG = 1  # linux/prctl.h
PARENT_DEATH_SIGNAL = signal.SIGTERM  # rclpy: a clean context shutdown, and a second one is harmless
# ... except for children with nothing to finish whose Python may not run for seconds: the planner
# holds the GIL through a solve (0.2-2.9 s measured before it saw the SIGTERM), so it gets SIGKILL
KILL_ON_PARENT_DEATH = frozenset({"planner"})
PARENT_PID_ENV = "PURPOSE_PARENT_PID"  # read by purpose_ros.parent_watch in every node main
_prctl: Any = None


def _die_with_parent(parent_pid: int, sig: int = int(PARENT_DEATH_SIGNAL)) -> Callable[[], None]:
    """A ``preexec_fn``: the child gets SIGTERM when the parent dies (``PR_SET_PDEATHSIG``).

    The kernel sends it when the *thread* that forked the child exits: start children from the
    main thread (run_stack does) or from a thread that lives as long as they should. ``prctl`` is
    looked up here, in the parent, so the forked child only makes the call.
    """
    global _prctl
    if _prctl is None:
        _prctl = ctypes.CDLL(None, use_errno=True).prctl

    def preexec() -> None:
        _prctl(PR_SET_PDEATHSIG, sig, 0, 0, 0)
        if os.getppid() != parent_pid:  # the parent died before the prctl: no signal will come
            os._exit(1)

    return preexec


def start_child(name: str, cmd: Sequence[str], env: dict[str, str], log_dir: Path) -> Child:
    """Start ``cmd`` in its own session (Ctrl-C on the terminal reaches only the orchestrator,
    which then stops the children in order); output goes to ``log_dir/<name>.log``.

    The child does not outlive this process: it gets SIGTERM (the planner SIGKILL: it has nothing
    to save and may not run Python for seconds) when this process dies, SIGKILL included
    (``PR_SET_PDEATHSIG``), and ``PURPOSE_PARENT_PID`` tells its node main to watch
    the parent as well (``purpose_ros.parent_watch``)."""
    log_dir.mkdir(parents=True, exist_ok=True)
    log_path = log_dir / f"{name}.log"
    log = open(log_path, "wb")  # noqa: SIM115 - closed in stop_children
    env = {**env, "PYTHONUNBUFFERED": "1", PARENT_PID_ENV: str(os.getpid())}
    proc = subprocess.Popen(
        list(cmd),
        cwd=REPO,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
        preexec_fn=_die_with_parent(  # noqa: PLW1509 - one prctl call, no locks
            os.getpid(), int(signal.SIGKILL if name in KILL_ON_PARENT_DEATH else PARENT_DEATH_SIGNAL)),
    )
    return Child(name, list(cmd), proc, log_path, _log=log)


def _signal_group(child: Child, sig: signal.Signals) -> None:
    try:
        os.killpg(child.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _wait_all(children: Sequence[Child], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    for c in children:
        try:
            c.proc.wait(max(deadline - time.monotonic(), 0.01))
        except subprocess.TimeoutExpired:
            pass


def stop_group(
    children: Sequence[Child],
    sigint_grace_s: float = SIGINT_GRACE_S,
    sigterm_grace_s: float = SIGTERM_GRACE_S,
) -> None:
    """SIGINT every live child's process group, then SIGTERM, then SIGKILL after the graces."""
    for sig, grace in (
        (signal.SIGINT, sigint_grace_s),
        (signal.SIGTERM, sigterm_grace_s),
        (signal.SIGKILL, 2.0),
    ):
        live = [c for c in children if c.alive()]
        if not live:
            break
        for c in live:
            if sig != signal.SIGINT:
                c.escalated.append(sig.name)
            _signal_group(c, sig)
        _wait_all(live, grace)
    for c in children:
        _signal_group(c, signal.SIGKILL)  # leftovers of the group (none expected)
        if c._log is not None:
            c._log.close()
            c._log = None


def stop_children(children: Sequence[Child]) -> dict[str, int | None]:
    """Stop the nodes first, the recorder (name "recorder") last so the bag holds everything."""
    nodes = [c for c in children if c.name != "recorder"]
    recorders = [c for c in children if c.name == "recorder"]
    # (the wait ends when the last node has exited: the longer grace only costs with a hung node)
    stop_group(nodes, sigint_grace_s=PLANNER_SIGINT_GRACE_S if any(c.name == "planner" for c in nodes)
               else SIGINT_GRACE_S)
    stop_group(recorders, sigint_grace_s=RECORDER_SIGINT_GRACE_S)
    if any(c.escalated or (c.proc.returncode or 0) != 0 for c in children):
        clean_shm()
    return {c.name: c.proc.returncode for c in children}


def clean_shm() -> None:
    """Remove Fast DDS shared-memory files whose owners died (``fastdds shm clean`` keeps live ones)."""
    tool = Path(PYTHON).with_name("fastdds")
    if tool.exists():
        subprocess.run([str(tool), "shm", "clean"], capture_output=True, timeout=30, check=False)


_SS_PID = re.compile(r"pid=(\d+)")


def nonlocal_udp_sockets(pids: Sequence[int]) -> list[str]:
    """Lines of ``ss -uanp`` for sockets of ``pids`` bound to anything but 127.0.0.1.

    Raises:
        GraphError: ``ss`` is not available.
    """
    try:
        out = subprocess.run(["ss", "-uanp"], capture_output=True, text=True, timeout=10, check=True).stdout
    except (OSError, subprocess.SubprocessError) as exc:
        raise GraphError(f"cannot run ss -uanp: {exc}") from exc
    wanted = {str(p) for p in pids}
    bad = []
    for line in out.splitlines()[1:]:
        owners = set(_SS_PID.findall(line))
        if not owners & wanted:
            continue
        cols = line.split()
        local = cols[3] if len(cols) > 3 else ""
        if not local.startswith("127.0.0.1:"):
            bad.append(line.strip())
    return bad


def group_pids(leaders: Sequence[int]) -> list[int]:
    """Every live process in the process groups led by ``leaders`` (children and their children)."""
    out: list[int] = []
    for pgid in leaders:
        ps = subprocess.run(["ps", "-o", "pid=", "-g", str(pgid)], capture_output=True, text=True,
                            timeout=10, check=False).stdout
        out.extend(int(x) for x in ps.split())
    return out


def udp_socket_count(pids: Sequence[int]) -> int:
    """Number of UDP sockets owned by ``pids`` (to tell "checked" from "nothing to check")."""
    out = subprocess.run(["ss", "-uanp"], capture_output=True, text=True, timeout=10, check=False).stdout
    wanted = {str(p) for p in pids}
    return sum(1 for line in out.splitlines()[1:] if set(_SS_PID.findall(line)) & wanted)


def ee_position_m(q_rad: np.ndarray, robot: Any = None) -> np.ndarray:
    """EE position p(q) for q (..., n) rad -> (..., k) m: seed eq. (1) of the reference arm
    (``robot`` None: (x, y), the closed form), or the forward kinematics of a
    ``purpose_robot.robot_files.RobotModel`` (its URDF dynamics: (x, y) of a planar arm, (x, y, z)
    of a spatial one, base frame)."""
    q = np.asarray(q_rad, dtype=float)
    if robot is not None:
        return _urdf_rows(robot, "fk", q)
    return planar_ee_position_m(q, REFERENCE_ROBOT.lengths_m)


def planar_ee_position_m(q_rad: np.ndarray, lengths_m: np.ndarray) -> np.ndarray:
    """The planar chain's p(q) (seed eq. (1)) for q (..., n) -> (..., 2) m: the planner's own
    vectorised kinematics (``manipulability.fk_np``), one formula for every tool."""
    from purpose_planner.manipulability import fk_np

    q = np.asarray(q_rad, dtype=float)
    return fk_np(q.reshape(-1, q.shape[-1]), np.asarray(lengths_m, dtype=float)).reshape(*q.shape[:-1], 2)


def ee_velocity_mps(q_rad: np.ndarray, qd_rad_s: np.ndarray, robot: Any = None) -> np.ndarray:
    """EE velocity J(q) qd for (..., n) -> (..., k) m/s (``robot``: as :func:`ee_position_m`)."""
    q = np.asarray(q_rad, dtype=float)
    if robot is not None:
        return _urdf_rows(robot, "ee_velocity", q, np.asarray(qd_rad_s, dtype=float))
    phid = np.cumsum(np.asarray(qd_rad_s, dtype=float), axis=-1)
    phi = np.cumsum(q, axis=-1)
    lengths = REFERENCE_ROBOT.lengths_m
    vx = np.sum(lengths * np.cos(phi) * phid, axis=-1)
    vy = np.sum(lengths * np.sin(phi) * phid, axis=-1)
    return np.stack([vx, vy], axis=-1)


def _urdf_rows(robot: Any, name: str, *arrays: np.ndarray) -> np.ndarray:
    """One of the URDF dynamics' functions (``fk``, ``ee_velocity``) of ``robot`` over rows
    (..., n) -> (..., k), evaluated once for all rows (``Function.map``)."""
    dyn = _dynamics(robot)
    fn = getattr(dyn, name)
    n = dyn.n_joints
    k = len(dyn.position_axes)
    lead = arrays[0].shape[:-1]
    flat = [a.reshape(-1, n) for a in arrays]
    if flat[0].shape[0] == 0:
        return np.zeros((*lead, k))
    out = np.asarray(fn.map(flat[0].shape[0])(*(f.T for f in flat)))
    return out.T.reshape(*lead, k)


_DYNAMICS: dict[Any, Any] = {}


def _dynamics(robot: Any) -> Any:
    """``robot.dynamics()`` built once per robot files (building it takes 1-2 s)."""
    key = (robot.urdf_path, robot.actuators_path)
    if key not in _DYNAMICS:
        _DYNAMICS[key] = robot.dynamics()
    return _DYNAMICS[key]
