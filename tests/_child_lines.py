"""Helpers shared by the process-level tests (not a test module)."""

from __future__ import annotations

import queue
import signal
import subprocess
import threading
import time


class ChildLines:
    """A child's stdout, line by line, readable with a timeout."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.proc = proc
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line)

    def wait_for(self, text: str, timeout_s: float) -> str:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                if self.proc.poll() is not None and self.lines.empty():
                    break
                continue
            self.seen.append(line)
            if text in line:
                return line
        raise AssertionError(f"no {text!r} within {timeout_s} s; got {self.seen!r}")

    def rest(self, timeout_s: float = 0.5) -> str:
        while True:
            try:
                self.seen.append(self.lines.get(timeout=timeout_s))
            except queue.Empty:
                return "".join(self.seen)


def stop_child(proc: subprocess.Popen[str], sig: int = signal.SIGINT, timeout_s: float = 10.0) -> int:
    """Signal ``proc`` (if it still runs) and wait for its exit code; SIGKILL after ``timeout_s``."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise
