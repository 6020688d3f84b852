"""JSON Schemas of the project's own messages, carried as ``std_msgs/String`` JSON text.

Custom ROS interfaces cannot be generated in this deployment, so requests, results and status
messages are JSON validated on both ends against the ``*.schema.json`` files of this folder.

    from msgs_json import decode, encode
    request = decode("planning_request", msg.data)   # raises MessageError naming the field
    text = encode("planning_result", result_dict)     # validated before it is sent
"""

from __future__ import annotations

import json
import math
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema

SCHEMA_DIR = Path(__file__).parent


class MessageError(ValueError):
    """A message is not valid JSON or does not match its schema.

    Attributes:
        field: JSON path of the offending field ("$" for the whole message).
    """

    def __init__(self, schema: str, field: str, reason: str):
        self.schema = schema
        self.field = field
        self.reason = reason
        super().__init__(f"{schema}: field {field}: {reason}")


def schema_names() -> list[str]:
    return sorted(p.name.removesuffix(".schema.json") for p in SCHEMA_DIR.glob("*.schema.json"))


@cache
def _validator(name: str) -> jsonschema.protocols.Validator:
    path = SCHEMA_DIR / f"{name}.schema.json"
    if not path.is_file():
        raise KeyError(f"no schema named {name!r}; known: {schema_names()}")
    schema = json.loads(path.read_text())
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


def _path(error: jsonschema.ValidationError) -> str:
    return "$" + "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in error.absolute_path)


def validate(name: str, obj: Any) -> Any:
    """Check ``obj`` against schema ``name``; return it, or raise :class:`MessageError`."""
    errors = sorted(_validator(name).iter_errors(obj), key=lambda e: (len(list(e.absolute_path)), e.path))
    if errors:
        err = errors[0]
        raise MessageError(name, _path(err), err.message)
    return obj


def _reject_constant(token: str) -> float:
    # json accepts NaN / Infinity by default; they are never valid numbers in our messages.
    raise ValueError(f"non-finite number {token}")


def decode(name: str, text: str | bytes) -> Any:
    """Parse JSON text (NaN/Infinity rejected) and validate it against schema ``name``."""
    try:
        obj = json.loads(text, parse_constant=_reject_constant)
    except (ValueError, TypeError) as exc:
        raise MessageError(name, "$", f"not valid JSON: {exc}") from exc
    return validate(name, obj)


def encode(name: str, obj: Any) -> str:
    """Validate ``obj`` against schema ``name`` and serialise it (non-finite floats refused)."""
    validate(name, obj)
    try:
        return json.dumps(obj, allow_nan=False, separators=(",", ":"))
    except ValueError as exc:
        raise MessageError(name, _non_finite_path(obj) or "$", "non-finite number (NaN or infinity)") from exc


def _non_finite_path(obj: Any, path: str = "$") -> str | None:
    """JSON path of the first non-finite float in ``obj`` (None if there is none)."""
    if isinstance(obj, float):
        return None if math.isfinite(obj) else path
    if isinstance(obj, dict):
        items: Any = ((f"{path}.{k}", v) for k, v in obj.items())
    elif isinstance(obj, (list, tuple)):
        items = ((f"{path}[{i}]", v) for i, v in enumerate(obj))
    else:
        return None
    for sub_path, value in items:
        found = _non_finite_path(value, sub_path)
        if found is not None:
            return found
    return None


def is_finite_tree(obj: Any) -> bool:
    """True if every number in a nested structure is finite."""
    return _non_finite_path(obj) is None
