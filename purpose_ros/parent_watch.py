"""Stop a node cleanly when the orchestrator that started it dies (even by SIGKILL).

Two lines of defence keep ``scripts/run_stack.py``'s children from outliving it:

1. ``purpose_tools.graph.start_child`` sets ``PR_SET_PDEATHSIG`` = SIGTERM in every child: the kernel
   sends SIGTERM the moment the parent dies. rclpy turns SIGTERM into a context shutdown (spin
   raises ``ExternalShutdownException``, never ``KeyboardInterrupt``, and a second SIGTERM is
   harmless), so each node runs its ordinary shutdown: the driver stops stepping and writes its
   records, the recorder finalises its bag, the tracker shuts its worker pool down.
2. :func:`start_from_env`, one line in every node main: a daemon thread that checks every
   ``period_s`` whether ``os.getppid()`` still is the pid the orchestrator put into
   ``PURPOSE_PARENT_PID``. When it changes (the child was re-parented: its parent died) it
   requests the same clean shutdown, SIGTERM to itself, unless rclpy is already shutting down;
   if the process is still alive ``force_exit_s`` later it ends it with ``os._exit``.

Without ``PURPOSE_PARENT_PID`` in the environment (a node started by hand) nothing happens. The
variable is removed from the environment once read, so the node's own children (the tracker's
gain worker, which watches its parent itself) do not inherit it.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import MutableMapping

ENV_VAR = "PURPOSE_PARENT_PID"
CHECK_PERIOD_S = 0.2
FORCE_EXIT_S = 10.0
EXIT_ORPHANED = 3  # exit code of a forced exit
ORPHAN_GRACE_S = 0.2  # what an orphaned process still waits for its own threads (orphan_grace_s)
_parent_pid: int | None = None  # the watched parent (set by start_from_env)


def orphaned() -> bool:
    """True if this process is watched (``start_from_env``) and its parent has died."""
    return _parent_pid is not None and os.getppid() != _parent_pid


def orphan_grace_s(default_s: float) -> float:
    """How long a shutdown should wait for a worker thread: ``default_s``, or ORPHAN_GRACE_S if the
    orchestrator is dead (nobody waits for the result: stop within the second it allows)."""
    return min(default_s, ORPHAN_GRACE_S) if orphaned() else default_s


def _rclpy_state() -> str:
    """'absent' (rclpy not imported or not initialised), 'running' or 'stopping'."""
    rclpy = sys.modules.get("rclpy")
    if rclpy is None:
        return "absent"
    try:
        ctx = rclpy.utilities.get_default_context()
        if ctx.handle is None:
            return "absent"
        return "running" if ctx.ok() else "stopping"
    except Exception:  # noqa: BLE001 - a half-imported or torn-down rclpy: treat as not running
        return "absent"


def request_shutdown() -> bool:
    """SIGTERM to this process unless rclpy is already shutting down; True if it was sent.

    Before ``rclpy.init`` there is nothing to clean up and SIGTERM's default action ends the
    process; after it, rclpy's handler shuts the context down like the orchestrator's stop does.
    """
    if _rclpy_state() == "stopping":
        return False
    os.kill(os.getpid(), signal.SIGTERM)
    return True


def _watch(parent_pid: int, period_s: float, force_exit_s: float, name: str) -> None:
    while os.getppid() == parent_pid:
        time.sleep(period_s)
    print(f"{name}: parent process {parent_pid} is gone: shutting down", file=sys.stderr, flush=True)
    request_shutdown()
    time.sleep(force_exit_s)
    print(f"{name}: still running {force_exit_s:.0f} s after the parent died: exiting", file=sys.stderr,
          flush=True)
    os._exit(EXIT_ORPHANED)


def start_from_env(name: str = "", environ: MutableMapping[str, str] | None = None,
                   period_s: float = CHECK_PERIOD_S, force_exit_s: float = FORCE_EXIT_S) -> threading.Thread | None:
    """Start the parent watch if ``PURPOSE_PARENT_PID`` is set (and remove it from the environment).

    Args:
        name: for the messages (default: the program name).
        environ: the environment to read (default ``os.environ``).
        period_s: how often the parent is checked (s).
        force_exit_s: how long the clean shutdown may take before ``os._exit`` (s).

    Returns:
        the watching thread, or None (variable absent or malformed: no watch).
    """
    global _parent_pid
    env = os.environ if environ is None else environ
    value = env.pop(ENV_VAR, None)
    if not value:
        return None
    try:
        parent_pid = int(value)
    except ValueError:
        print(f"warning: {ENV_VAR}={value!r} is not a pid: no parent watch", file=sys.stderr)
        return None
    _parent_pid = parent_pid
    label = name or os.path.basename(sys.argv[0] or "python")
    thread = threading.Thread(target=_watch, args=(parent_pid, period_s, force_exit_s, label),
                              name="parent-watch", daemon=True)
    thread.start()
    return thread
