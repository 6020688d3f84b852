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
        self.field = _clip(field)
        self.reason = _clip(reason)  # a bad value is quoted in the reason: never a megabyte of it
        super().__init__(f"{schema}: field {self.field}: {self.reason}")


# Longest JSON text decode() parses (characters, or bytes): every message of the project is a few
# kB; a longer one is refused before json.loads, so no peer can make a node hold and parse
# megabytes (a planning request is under 2 kB).
MAX_TEXT_CHARS = 1 << 20
MAX_REASON_CHARS = 300  # field paths and reasons are clipped to this in MessageError


def _clip(text: str, limit: int = MAX_REASON_CHARS) -> str:
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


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
    try:
        errors = sorted(_validator(name).iter_errors(obj), key=lambda e: (len(list(e.absolute_path)), e.path))
    except RecursionError as exc:  # nested deeper than the validator (or a repr in its message) can go
        raise MessageError(name, "$", "nested too deeply to validate") from exc
    if errors:
        err = errors[0]
        raise MessageError(name, _path(err), err.message)
    return obj


def _reject_constant(token: str) -> float:
    # json accepts NaN / Infinity by default; they are never valid numbers in our messages.
    raise ValueError(f"non-finite number {token}")


def decode(name: str, text: str | bytes, max_chars: int = MAX_TEXT_CHARS) -> Any:
    """Parse JSON text (NaN/Infinity rejected) and validate it against schema ``name``.

    Text longer than ``max_chars`` is refused unparsed; nesting deeper than Python's recursion
    limit (``json`` raises RecursionError, not ValueError) is refused as invalid JSON.
    """
    if len(text) > max_chars:
        raise MessageError(name, "$", f"message of {len(text)} characters is longer than the {max_chars} allowed")
    try:
        obj = json.loads(text, parse_constant=_reject_constant)
    except (ValueError, TypeError) as exc:
        raise MessageError(name, "$", f"not valid JSON: {exc}") from exc
    except RecursionError as exc:
        raise MessageError(name, "$", "not valid JSON: nested too deeply") from exc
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
