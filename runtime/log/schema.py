"""JSON schemas for the run log, in the subset every Foxglove-family viewer parses.

Foxglove Studio and Lichtblick turn a topic's ``jsonschema`` schema into message datatypes
(their ``parseJsonSchema``) before they show or plot it: every property must have exactly one
``type`` -- ``boolean``, ``string``, ``number``, ``integer``, ``object`` (with ``properties``) or
``array`` (with typed ``items``). A type union (``["number", "null"]``), ``"null"``, a property
without a type or an object without properties is refused, and the whole topic with it.

So every field here has one type, and a value that does not exist (no model output on a stale
step, no failed stage) is an **absent field**: writers pass their bodies through
:func:`compact`, which drops ``None``; JSON has no NaN either, so :func:`finite_or_none` turns
non-finite numbers into ``None`` first. Each schema lists its always-present fields in
``required`` and sets ``additionalProperties: false``, so a standard validator (the tests use
``jsonschema``) catches a field the writer forgot to declare. Units are in the descriptions.

Numbers as the viewers type them: Foxglove's parser gives ``number`` and ``integer`` fields the
type float64, an enum (:func:`enum_integer`: ``oneOf`` of ``const``/``title``) uint32 with its
names as constants, and Lichtblick may read an ``integer`` as a 32-bit one. So an ``integer``
field here holds only values in 0..2**32-1 (counters, ids, bit sets, bytes), and a count of
nanoseconds that can be larger (``*_ns``: monotonic times, stage durations) is a ``number``:
float64 holds it exactly below 2**53 ns (104 days of uptime), and the JSON text stays the exact
integer for Python readers.

Times: ``*_ns`` values name their clock (``*_mono_ns``: ``time.monotonic_ns()``); a wall-clock
time is a Foxglove time object ``{sec, nsec}`` (:data:`TIME`, :func:`time_value`, ``nsec``
bounded 0..999999999): a UNIX-epoch nanosecond count does not fit a float64 exactly.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from typing import Any

Schema = dict[str, Any]
DRAFT = "https://json-schema.org/draft/2020-12/schema"
VIEWER_TYPES = ("boolean", "string", "number", "integer", "object", "array")


def _typed(kind: str, description: str) -> Schema:
    return {"type": kind, "description": description} if description else {"type": kind}


def number(description: str = "") -> Schema:
    return _typed("number", description)


def integer(description: str = "") -> Schema:
    return _typed("integer", description)


def nanoseconds(description: str) -> Schema:
    """A nanosecond count that may pass 2**32 (a ``number``: see the module doc)."""
    return number(f"{description} [ns; exact as float64 below 2**53]")


def enum_integer(names: Mapping[int, str], description: str = "") -> Schema:
    """An integer with named values, in the form the viewers turn into named constants."""
    return {
        **_typed("integer", description),
        "oneOf": [{"const": int(v), "title": str(n)} for v, n in sorted(names.items())],
    }


def boolean(description: str = "") -> Schema:
    return _typed("boolean", description)


def string(description: str = "") -> Schema:
    return _typed("string", description)


def array(items: Schema, description: str = "") -> Schema:
    return {**_typed("array", description), "items": items}


def obj(
    properties: Mapping[str, Schema], description: str = "", required: Iterable[str] | None = None
) -> Schema:
    """A nested object; ``required`` defaults to every property."""
    return {
        **_typed("object", description),
        "properties": dict(properties),
        "required": list(properties if required is None else required),
        "additionalProperties": False,
    }


TIME = obj(
    {
        "sec": {**integer("seconds since the UNIX epoch"), "minimum": 0, "maximum": 2**32 - 1},
        "nsec": {**integer("nanoseconds, 0..999999999"), "minimum": 0, "maximum": 999_999_999},
    },
    "wall-clock time (UNIX epoch), Foxglove's time type",
)


def message_schema(
    title: str, description: str, properties: Mapping[str, Schema], optional: Iterable[str] = ()
) -> Schema:
    """A topic's schema: every property required except ``optional`` (absent when unknown)."""
    optional = set(optional)
    unknown = optional - set(properties)
    if unknown:
        raise ValueError(f"{title}: optional fields {sorted(unknown)} are not properties")
    return {
        "$schema": DRAFT,
        "title": title,
        "description": description,
        "type": "object",
        "properties": dict(properties),
        "required": [k for k in properties if k not in optional],
        "additionalProperties": False,
    }


def encode_schema(schema: Schema) -> bytes:
    """The schema as the bytes of an MCAP ``jsonschema`` schema record."""
    return json.dumps(schema, separators=(",", ":")).encode()


def finite_or_none(x: float | None) -> float | None:
    """``x`` as a float, None when it is None, NaN or infinite (JSON has no NaN)."""
    return None if x is None or not math.isfinite(x) else float(x)


def compact(body: dict[str, Any]) -> dict[str, Any]:
    """``body`` without its None values (an unknown value is an absent field)."""
    return {k: v for k, v in body.items() if v is not None}


def time_value(t_ns: int) -> dict[str, int]:
    """A wall-clock time in ns as Foxglove's ``{sec, nsec}``."""
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}
