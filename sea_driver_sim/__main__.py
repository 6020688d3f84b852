"""``python -m sea_driver_sim [--ros-args -p name:=value ...]``: run the simulated SEA driver.

Exits 0 on SIGINT/SIGTERM, also while still starting up (before rclpy installs its handlers).
"""

import signal
import sys
from types import FrameType


def _interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


signal.signal(signal.SIGTERM, _interrupt)
try:
    from purpose_ros import localhost

    localhost.configure()  # before anything imports rclpy

    from sea_driver_sim.node import main

    code = main(sys.argv)
except KeyboardInterrupt:
    code = 0
sys.exit(code)
