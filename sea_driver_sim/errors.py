"""Named exceptions of the simulated SEA driver (never a bare ``Exception``)."""

from __future__ import annotations


class SeaDriverError(Exception):
    """Base class of every error of ``sea_driver_sim``."""


class InvalidCommand(SeaDriverError, ValueError):
    """A torque command is malformed (NaN/inf, wrong length, unknown or missing joint names).

    It is never applied; the message says why.
    """


class InvalidReset(SeaDriverError, ValueError):
    """A reset request is malformed (pose not 3 finite angles, payload not a finite mass >= 0)."""


class InvalidConfig(SeaDriverError, ValueError):
    """A simulator or node parameter is out of range; the message names it."""


class InvalidSimInput(SeaDriverError, ValueError):
    """A simulated-world input (external force, push, payload change) is malformed or out of range.

    It is never applied; the message says why.
    """
