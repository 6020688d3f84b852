"""ROS parameters declared once: name, default and a description that states the unit.

Kept free of rclpy imports so the tables can be read (docs, tests) without a ROS context.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Param:
    """One node parameter: ``name``, ``default`` (its type is the parameter's) and ``description``."""

    name: str
    default: Any
    description: str


def declare_all(node: Any, params: Iterable[Param]) -> None:
    """Declare every parameter of ``params`` on an rclpy ``node`` with its description."""
    from rcl_interfaces.msg import ParameterDescriptor

    for p in params:
        node.declare_parameter(p.name, p.default, ParameterDescriptor(description=p.description))
