"""Clean stops of rclpy processes on SIGINT/SIGTERM."""

from __future__ import annotations

import time

SIGNAL_RACE_WAIT_S = 0.5  # how long a signal's context shutdown may lag the error it caused (s)


def stopping_by_signal(wait_s: float = SIGNAL_RACE_WAIT_S) -> bool:
    """True if rclpy's default context shuts down within ``wait_s``.

    A SIGINT/SIGTERM landing inside rclpy's ``take_message`` (or during a node's construction)
    surfaces as an exception ("Unable to convert call argument", an invalid context) just before
    rclpy's signal handler shuts the context down. Call this from the ``except`` clause: True
    means the error was the signal's and the process is stopping cleanly; False means a real
    error, to be re-raised.
    """
    import rclpy

    deadline = time.monotonic() + wait_s
    while rclpy.ok() and time.monotonic() < deadline:
        time.sleep(0.01)
    return not rclpy.ok()
