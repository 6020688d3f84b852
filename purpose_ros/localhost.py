"""Keep every ROS 2 process of the project on this machine (shared/docs/ros2-from-pip.md §3).

Fast DDS *fails open*: a missing or malformed profile silently falls back to multicast on every
interface. So the profile is checked before any rclpy import, and the environment is set so
that rmw keeps the XML transports (``ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT``).

Call :func:`configure` at the top of every entry point *before* ``import rclpy``; child
processes get the same variables from :func:`child_env`.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path

PROFILE_PATH = Path(__file__).with_name("ros_loopback.xml")
# Project-chosen domain, away from the default 0 so a stray ROS graph on the host never mixes in.
DEFAULT_DOMAIN_ID = 42


class LoopbackProfileError(RuntimeError):
    """The loopback-only DDS profile is missing or does not restrict traffic to 127.0.0.1."""


def parse_profile(path: Path, error: type[Exception], what: str) -> ET.Element:
    """The root of the Fast DDS profile at ``path``, or ``error`` saying it is missing or does not
    parse (Fast DDS itself only logs that and falls back to all interfaces)."""
    if not path.is_file():
        raise error(f"{what} missing: {path}")
    try:
        return ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise error(f"{what} does not parse: {path}: {exc}") from exc


def check_profile(path: Path = PROFILE_PATH) -> None:
    """Raise :class:`LoopbackProfileError` unless ``path`` parses and whitelists only 127.0.0.1."""
    root = parse_profile(path, LoopbackProfileError, "DDS loopback profile")
    addresses = [el.text for el in root.iter() if el.tag.endswith("address")]
    if not addresses or any(a != "127.0.0.1" for a in addresses):
        raise LoopbackProfileError(f"DDS profile {path} names addresses other than 127.0.0.1: {addresses}")
    builtin = [el.text for el in root.iter() if el.tag.endswith("useBuiltinTransports")]
    if builtin != ["false"]:
        raise LoopbackProfileError(f"DDS profile {path} must disable the builtin transports")


def loopback_env(domain_id: int | None = None) -> dict[str, str]:
    """The variables that confine DDS to loopback (profile checked first)."""
    check_profile()
    if domain_id is None:
        domain_id = int(os.environ.get("ROS_DOMAIN_ID", DEFAULT_DOMAIN_ID))
    return {
        "ROS_DOMAIN_ID": str(domain_id),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "SYSTEM_DEFAULT",
        "FASTRTPS_DEFAULT_PROFILES_FILE": str(PROFILE_PATH.resolve()),
        "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
    }


def configure(domain_id: int | None = None) -> dict[str, str]:
    """Set the loopback variables in this process (call before importing rclpy)."""
    env = loopback_env(domain_id)
    os.environ.update(env)
    os.environ.pop("ROS_LOCALHOST_ONLY", None)  # deprecated; would override the range
    return env


def child_env(domain_id: int | None = None, base: dict[str, str] | None = None) -> dict[str, str]:
    """A copy of ``base`` (default: this process's environment) with the loopback variables."""
    env = dict(os.environ if base is None else base)
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.update(loopback_env(domain_id))
    # numpy's OpenBLAS otherwise starts a spinning thread per core: on two cores shared with the
    # 1 kHz loop a re-plan's numpy step took 0.5-0.8 s instead of 30 ms (2026-12-23).
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    return env
