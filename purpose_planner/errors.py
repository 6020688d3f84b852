"""Named exceptions of the planner (never a bare ``Exception``)."""

from __future__ import annotations


class PlanningError(Exception):
    """Base class of every planner error."""

    status = "error"


class InvalidRequest(PlanningError, ValueError):
    """A request field is malformed or out of range; the message names the field."""

    status = "invalid_request"


class InfeasibleTarget(PlanningError):
    """The target cannot be reached by the arm (outside its workspace)."""

    status = "infeasible_target"
