"""Two emulated hosts for ``run_stack.py --split-hosts``: network namespaces, placement, checks.

The workstation (namespace ``purpose_ws``, 10.213.7.1/30 on ``veth-ws``) runs the planner and
the orchestrator; the real-time computer (``purpose_rt``, 10.213.7.2/30 on ``veth-rt``) runs the
driver and the tracker (and the recorder). The two namespaces are joined by one veth pair and
have nothing else but their own loopback: the addresses exist only inside them, no other
interface of the machine is touched, and the DDS profiles (``purpose_ros.split_hosts``) address
only these two addresses.

Flow: ``run_stack.py --split-hosts`` (outside) -> :func:`run_outside`: create the namespaces,
write the profiles, run ``run_stack.py`` again inside ``purpose_ws`` and wait for it; remove the
namespaces in a ``finally`` (also on SIGINT / SIGTERM, forwarded to it) and kill whatever was
left in them. Inside, :func:`workstation` returns the :class:`Placement` that starts each child
in its host's namespace (``PLACEMENT``: child name -> host label) with its host's profile, checks
the UDP sockets per namespace and tells a lost link from other failures.

Needs root and iproute2's ``ip`` (and ``ss``); otherwise :func:`unavailable_reason` says why.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from purpose_ros import split_hosts
from purpose_ros.split_hosts import HOSTS, REALTIME, WORKSTATION
from purpose_tools.graph import _SS_PID, PYTHON, GraphError

# Which host each child of run_stack runs on (host labels of purpose_ros.split_hosts.HOSTS). A
# child missing here is refused rather than guessed: add new processes with their host.
# "rt" is the combined driver + tracker process (purpose_control.rt_host).
PLACEMENT: dict[str, str] = {"planner": "ws", "driver": "rt", "tracker": "rt", "rt": "rt", "rt_host": "rt",
                             "recorder": "rt", "viz": "ws"}  # markers: for the user, on the workstation
ORCHESTRATOR_HOST = "ws"
# run_stack waits in which a cut link is expected and tolerated: the tracker executes the
# trajectory it has on its own host. Every other wait (graph start-up, planning, handing the
# trajectory over) needs the link and fails after LINK_GRACE_S of it being down.
LINK_TOLERANT_WAITS = ("the end of the execution", "s of settling")
LINK_GRACE_S = 0.5
CHILD_STOP_GRACE_S = 90.0  # the inner run_stack's own orderly shutdown after a forwarded signal
IP_TIMEOUT_S = 10.0


class NetnsError(GraphError):
    """The namespaces cannot be created or used."""


class LinkDown(GraphError):
    """The link between the two hosts is down while the run needs it."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=IP_TIMEOUT_S, check=False)
    if check and proc.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)} failed ({proc.returncode}): {proc.stderr.strip()}")
    return proc


def exists(netns: str) -> bool:
    return Path("/run/netns", netns).exists()


def unavailable_reason() -> str | None:
    """Why the namespaces cannot be created here (None if they can)."""
    if os.geteuid() != 0:
        return "not root (creating network namespaces and veth links needs CAP_SYS_ADMIN and CAP_NET_ADMIN)"
    if shutil.which("ip") is None:
        return "no ip command (install iproute2: apt-get install iproute2)"
    if shutil.which("ss") is None:
        return "no ss command (install iproute2: apt-get install iproute2)"
    taken = [h.netns for h in HOSTS.values() if exists(h.netns)]
    if taken:
        return (f"network namespace(s) {', '.join(taken)} exist already (another --split-hosts run, or a "
                f"leftover: ip netns del {' '.join(taken)})")
    return None


def setup() -> None:
    """Create both namespaces, the veth pair between them and the two addresses; bring all up.

    Raises:
        NetnsError: not possible here (the reason), or a step failed (then nothing is left).
    """
    reason = unavailable_reason()
    if reason is not None:
        raise NetnsError(f"--split-hosts: cannot create the network namespaces: {reason}")
    ws, rt = WORKSTATION, REALTIME
    try:
        for h in (ws, rt):
            _ip("netns", "add", h.netns)
        # Both ends are created directly inside their namespaces: nothing appears in this one.
        _ip("link", "add", ws.veth, "netns", ws.netns, "type", "veth", "peer", "name", rt.veth, "netns", rt.netns)
        for h in (ws, rt):
            _ip("-n", h.netns, "addr", "add", f"{h.address}/{split_hosts.PREFIX_LEN}", "dev", h.veth)
            _ip("-n", h.netns, "link", "set", "lo", "up")
            _ip("-n", h.netns, "link", "set", h.veth, "up")
        _wait_for_carrier()
    except (NetnsError, OSError, subprocess.SubprocessError) as exc:
        teardown()
        raise NetnsError(f"--split-hosts: cannot create the network namespaces: {exc}") from exc


CARRIER_TIMEOUT_S = 5.0  # a new veth pair takes about 1 s to report carrier here


def _wait_for_carrier() -> None:
    """Until both veth ends are operationally up: Fast DDS started before that filters its one
    whitelisted interface out ("All whitelist interfaces were filtered out") and never talks."""
    deadline = time.monotonic() + CARRIER_TIMEOUT_S
    while True:
        states = [_ip("-n", h.netns, "-br", "link", "show", "dev", h.veth).stdout.split()[1:2]
                  for h in (WORKSTATION, REALTIME)]
        if all(st == ["UP"] for st in states):
            return
        if time.monotonic() > deadline:
            raise NetnsError(f"the veth pair has no carrier after {CARRIER_TIMEOUT_S} s: {states}")
        time.sleep(0.05)


def teardown() -> list[str]:
    """Kill every process left in the two namespaces (only ours run there), delete them.

    Returns what could not be removed (empty when all is gone).
    """
    problems = []
    for h in HOSTS.values():
        if not exists(h.netns):
            continue
        for _ in range(3):
            pids = [int(p) for p in _ip("netns", "pids", h.netns, check=False).stdout.split()]
            if not pids:
                break
            for pid in pids:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            time.sleep(0.2)
        res = _ip("netns", "del", h.netns, check=False)
        if res.returncode != 0 or exists(h.netns):
            problems.append(f"{h.netns}: {res.stderr.strip() or 'still there'}")
    return problems


def set_link(up: bool) -> None:
    """Bring the real-time end of the link up or down (a cut cable, as seen by both hosts)."""
    _ip("-n", REALTIME.netns, "link", "set", REALTIME.veth, "up" if up else "down")


def link_state() -> str:
    """``veth-ws <operstate>, veth-rt <operstate>`` (``ip -br link``), for messages."""
    parts = []
    for h in (WORKSTATION, REALTIME):
        out = _ip("-n", h.netns, "-br", "link", "show", h.veth, check=False).stdout.split()
        parts.append(f"{h.veth} {out[1] if len(out) > 1 else 'missing'}")
    return ", ".join(parts)


def _netns_inode(path: str) -> int | None:
    try:
        return os.stat(path).st_ino
    except OSError:
        return None


def host_of_pid(pid: int) -> str | None:
    """Label of the namespace process ``pid`` is in (None: neither of ours, or gone)."""
    ino = _netns_inode(f"/proc/{pid}/ns/net")
    for label, h in HOSTS.items():
        if ino is not None and ino == _netns_inode(f"/run/netns/{h.netns}"):
            return label
    return None


def inside_workstation() -> bool:
    """This process was started by :func:`run_outside` and is inside ``purpose_ws``."""
    return os.environ.get(split_hosts.HOST_ENV) == ORCHESTRATOR_HOST and host_of_pid(os.getpid()) == "ws"


# ------------------------------------------------------------------------------------------------
# Outside: create, run run_stack inside the workstation, remove
# ------------------------------------------------------------------------------------------------


def run_outside(argv: Sequence[str], module: str) -> int:
    """Create the namespaces, run ``python -m module argv`` inside ``purpose_ws``, always remove them.

    Returns the inner run's exit code; 3 if the namespaces cannot be created (message printed).
    """
    try:
        setup()
    except NetnsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 3
    profile_dir = Path(tempfile.mkdtemp(prefix="purpose_split_hosts_"))
    proc: subprocess.Popen[bytes] | None = None
    signalled: list[int] = []

    def forward(signum: int, frame: Any) -> None:
        signalled.append(signum)
        # SIGINT from a terminal already reached the inner run (same process group).
        if proc is not None and proc.poll() is None and signum != signal.SIGINT:
            proc.send_signal(signum)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        split_hosts.write_profiles(profile_dir)
        env = {**os.environ, split_hosts.HOST_ENV: ORCHESTRATOR_HOST, split_hosts.PROFILE_DIR_ENV: str(profile_dir)}
        print(f"split hosts: {WORKSTATION.netns} ({WORKSTATION.address}, planner + this orchestrator) <-> "
              f"{REALTIME.netns} ({REALTIME.address}, driver + tracker), profiles in {profile_dir}",
              file=sys.stderr, flush=True)
        proc = subprocess.Popen(["ip", "netns", "exec", WORKSTATION.netns, PYTHON, "-m", module, *argv], env=env)
        deadline = None
        while True:
            try:
                return proc.wait(timeout=0.2)
            except subprocess.TimeoutExpired:
                pass
            if signalled and deadline is None:
                deadline = time.monotonic() + CHILD_STOP_GRACE_S
            if deadline is not None and time.monotonic() > deadline:
                proc.kill()
                proc.wait()
                return 130
    except (OSError, split_hosts.SplitHostsProfileError) as exc:
        print(f"error: --split-hosts: {exc}", file=sys.stderr)
        return 3
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
        problems = teardown()
        if problems:
            print(f"warning: --split-hosts: could not remove {'; '.join(problems)}", file=sys.stderr)
        shutil.rmtree(profile_dir, ignore_errors=True)
        for s, h in old.items():
            signal.signal(s, h)


# ------------------------------------------------------------------------------------------------
# Inside the workstation: where the children run, what they may bind, the link
# ------------------------------------------------------------------------------------------------


class Placement:
    """Starts run_stack's children on their hosts and checks them (the ``--split-hosts`` hook)."""

    def __init__(self, domain_id: int, profile_dir: Path, hosts: dict[str, str] | None = None) -> None:
        self.domain_id = domain_id
        self.profile_dir = profile_dir
        self.hosts = dict(PLACEMENT if hosts is None else hosts)
        self._down_since: float | None = None
        for label in {*self.hosts.values(), ORCHESTRATOR_HOST}:
            split_hosts.check_profile(profile_dir / HOSTS[label].profile_name, HOSTS[label])

    def configure(self) -> dict[str, str]:
        """This process's DDS variables: the workstation's profile (before importing rclpy)."""
        return split_hosts.configure(ORCHESTRATOR_HOST, self.domain_id, self.profile_dir)

    def place(self, name: str, cmd: Sequence[str]) -> tuple[list[str], dict[str, str]]:
        """argv and environment that run child ``name`` (``cmd`` = [python, args...]) on its host.

        The command goes through ``python -m purpose_ros.split_hosts`` (which makes the node's
        ``localhost.configure()`` use the host's profile) inside ``ip netns exec <netns>``.
        """
        label = self.hosts.get(name)
        if label is None:
            raise NetnsError(f"--split-hosts: no host for child {name!r}: add it to _netns.PLACEMENT")
        if not cmd or cmd[0] != PYTHON:
            raise NetnsError(f"--split-hosts: child {name!r} is not a Python command: {list(cmd)}")
        env = split_hosts.host_env(label, self.domain_id, self.profile_dir)
        return ["ip", "netns", "exec", HOSTS[label].netns, PYTHON, "-m", "purpose_ros.split_hosts", *cmd[1:]], env

    def check_sockets(self, pids: Sequence[int], error: type[GraphError] = GraphError) -> str:
        """Raise ``error`` unless every process is in one of the two namespaces and every UDP socket
        of it is bound to 127.0.0.1 or its host's veth address (``ip netns exec NS ss -uanp``).

        Returns the one-line report.
        """
        by_host: dict[str, set[str]] = {label: set() for label in HOSTS}
        bad = []
        for pid in pids:
            label = host_of_pid(pid)
            if label is None:
                if Path(f"/proc/{pid}").exists():
                    bad.append(f"process {pid} is outside {' and '.join(h.netns for h in HOSTS.values())}")
                continue
            by_host[label].add(str(pid))
        n_sockets = 0
        for label, wanted in by_host.items():
            if not wanted:
                continue
            h = HOSTS[label]
            res = _ip("netns", "exec", h.netns, "ss", "-uanp", check=False)
            if res.returncode != 0:
                raise error(f"cannot run ss -uanp in {h.netns}: {res.stderr.strip()}")
            allowed = split_hosts.allowed_bind_addresses(label)
            for line in res.stdout.splitlines()[1:]:
                if not set(_SS_PID.findall(line)) & wanted:
                    continue
                n_sockets += 1
                cols = line.split()
                local = cols[3] if len(cols) > 3 else ""
                if local.rsplit(":", 1)[0] not in allowed:
                    bad.append(f"{h.netns}: {line.strip()}")
        if bad:
            raise error("--split-hosts: DDS sockets or processes outside the two hosts' addresses:\n  "
                        + "\n  ".join(bad))
        return (f"split-hosts check: {n_sockets} UDP sockets of {len(pids)} processes, each on 127.0.0.1 or its "
                f"host's address ({WORKSTATION.netns} {WORKSTATION.address}, {REALTIME.netns} {REALTIME.address})")

    def check_link(self, waiting_for: str) -> None:
        """Raise :class:`LinkDown` if the workstation's veth has had no carrier for LINK_GRACE_S while
        the run needs the link (every wait but the execution's and the settling's)."""
        try:
            state = Path(f"/sys/class/net/{WORKSTATION.veth}/operstate").read_text().strip()
        except OSError:
            state = "unknown"  # /sys of another namespace: do not guess
        if state not in ("down", "lowerlayerdown"):
            self._down_since = None
            return
        now = time.monotonic()
        if self._down_since is None:
            self._down_since = now
        if any(w in waiting_for for w in LINK_TOLERANT_WAITS) or now - self._down_since < LINK_GRACE_S:
            return
        raise LinkDown(
            f"the link between the hosts is down ({link_state()}) while waiting for {waiting_for}: the "
            f"real-time host {REALTIME.netns} ({REALTIME.address}: tracker, driver) cannot be reached from "
            f"the planner's workstation {WORKSTATION.netns} ({WORKSTATION.address}), so the planner's "
            "trajectory cannot reach the tracker")


def workstation(domain_id: int) -> Placement:
    """The placement for a run inside ``purpose_ws`` (started by :func:`run_outside`).

    Raises:
        NetnsError: not inside the workstation namespace, or its profiles are missing or wrong.
    """
    if not inside_workstation():
        raise NetnsError("--split-hosts: this process is not inside the workstation namespace "
                         f"{WORKSTATION.netns} (run_stack.py --split-hosts creates it and runs itself there)")
    folder = os.environ.get(split_hosts.PROFILE_DIR_ENV)
    if not folder:
        raise NetnsError(f"--split-hosts: {split_hosts.PROFILE_DIR_ENV} is not set")
    try:
        return Placement(domain_id, Path(folder))
    except split_hosts.SplitHostsProfileError as exc:
        raise NetnsError(f"--split-hosts: {exc}") from exc
