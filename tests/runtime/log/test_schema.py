"""The run log's JSON schemas: valid JSON Schema, in the subset Foxglove-family viewers parse,
and every message of a real run valid against its topic's schema (jsonschema's validator)."""

from __future__ import annotations

import json
from collections import Counter

import jsonschema
import pytest
from mcap.reader import make_reader

from stlstm.runtime.can_tx import SteeringDbc
from stlstm.runtime.core.config import DEFAULT_DBC_PATH
from stlstm.runtime.envelope import State
from stlstm.runtime.log.can_topics import CanTopics
from stlstm.runtime.log.schema import compact, finite_or_none, message_schema, number, time_value
from stlstm.runtime.log.writer import json_schemas
from tests.log_fixtures import lichtblick_schema_problems, write_run_log

ALL_SCHEMAS = {**json_schemas(), **CanTopics(SteeringDbc(DEFAULT_DBC_PATH).db).schemas()}


@pytest.fixture(scope="module")
def run_log(tmp_path_factory):
    return write_run_log(tmp_path_factory.mktemp("log"), frames=24)


@pytest.mark.parametrize("topic", sorted(ALL_SCHEMAS))
def test_each_schema_is_json_schema_that_lichtblick_parses(topic):
    name, schema = ALL_SCHEMAS[topic]
    jsonschema.Draft202012Validator.check_schema(schema)
    assert schema["title"] == name
    assert lichtblick_schema_problems(schema) == []
    text = json.dumps(schema)
    assert '"null"' not in text
    for prop in _fields(schema):  # an enum: numeric constants with names (Foxglove's form)
        if "oneOf" in prop:
            assert prop["type"] == "integer"
            assert all(isinstance(a["const"], int) and a["title"] for a in prop["oneOf"])


def _fields(schema: dict):
    for prop in schema.get("properties", {}).values():
        yield prop
        if prop.get("type") == "object":
            yield from _fields(prop)


def test_the_state_is_a_named_enum_everywhere():
    for topic, field in (
        ("/control/command", "state"),
        ("/status", "state"),
        ("/can/STEERING_STATUS", "STATE"),
    ):
        prop = ALL_SCHEMAS[topic][1]["properties"][field]
        assert {a["title"]: a["const"] for a in prop["oneOf"]} == {
            s.name: s.value for s in State
        }, topic
    before = ALL_SCHEMAS["/control/command"][1]["properties"]["before"]["properties"]
    assert [a["title"] for a in before["state"]["oneOf"]][:2] == ["INIT", "ACTIVE"]


def test_every_integer_value_of_a_run_fits_uint32_and_sentinels_are_gone(run_log):
    """What the viewers may type as a 32-bit integer holds one; larger counts are numbers."""
    with open(run_log, "rb") as f:
        reader = make_reader(f)
        checked = 0
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding != "json" or schema is None:
                continue
            props = json.loads(schema.data)["properties"]
            body = json.loads(message.data)
            for name, value in _flat(props, body):
                checked += 1
                assert 0 <= value < 2**32, (channel.topic, name, value)
            if channel.topic == "/control/command" and body["kind"] != "frame":
                assert "frame_index" not in body and "frame_t_ns" not in body
    assert checked > 100


def _flat(props: dict, body: dict, where: str = ""):
    for name, prop in props.items():
        if name not in body:
            continue
        if prop.get("type") == "object":
            yield from _flat(prop["properties"], body[name], f"{where}{name}.")
        elif prop.get("type") == "integer":
            yield f"{where}{name}", body[name]
        elif prop.get("type") == "array" and prop["items"].get("type") == "integer":
            for v in body[name]:
                yield f"{where}{name}[]", v


def test_the_rules_refuse_what_lichtblick_refuses():
    """The check above can fail: a union, null, a typeless field, an empty object."""
    bad = {
        "type": "object",
        "properties": {
            "a": {"type": ["number", "null"]},
            "b": {"type": "null"},
            "c": {},
            "d": {"type": "object"},
            "e": {"type": "array", "items": {"type": ["string", "null"]}},
        },
    }
    problems = lichtblick_schema_problems(bad)
    assert [p.split(":")[0] for p in problems] == ["a", "b", "c", "d", "e"]


def test_every_message_of_a_run_is_valid_against_its_own_schema(run_log):
    """The schemas as stored in the file, the messages as stored (absent fields and all)."""
    seen: Counter[str] = Counter()
    with open(run_log, "rb") as f:
        reader = make_reader(f)
        validators = {}
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding != "json":
                continue
            if channel.id not in validators:
                assert schema is not None and schema.encoding == "jsonschema"
                parsed = json.loads(schema.data)
                assert lichtblick_schema_problems(parsed) == [], channel.topic
                validators[channel.id] = jsonschema.Draft202012Validator(parsed)
            body = json.loads(message.data)
            errors = [e.message for e in validators[channel.id].iter_errors(body)]
            assert errors == [], (channel.topic, body)
            assert None not in body.values(), (channel.topic, body)
            seen[channel.topic] += 1
    assert set(seen) == set(ALL_SCHEMAS)  # every JSON topic was written, and checked
    # every command (frame, deadline, end) went out: its two frames, decoded
    assert seen["/can/STEERING_CMD"] == seen["/can/STEERING_STATUS"] >= seen["/control/command"]
    assert seen["/model/output"] == 24 and seen["/control/command"] >= 24


def test_a_message_that_breaks_its_schema_is_caught():
    _, schema = ALL_SCHEMAS["/can/STEERING_CMD"]
    validator = jsonschema.Draft202012Validator(schema)
    good = {
        "timestamp": {"sec": 1, "nsec": 2},
        "channel": "vcan0",
        "id": 740,
        "STEER_ANGLE_CMD": 1.5,
        "STEER_ACTIVE": 1,
        "COUNTER": 3,
        "CHECKSUM": 17,
    }
    assert list(validator.iter_errors(good)) == []
    assert list(validator.iter_errors({**good, "STEER_ANGLE_CMD": None}))  # no null
    assert list(validator.iter_errors({**good, "extra": 1}))  # undeclared field
    assert list(validator.iter_errors({k: v for k, v in good.items() if k != "COUNTER"}))


def test_helpers():
    assert compact({"a": 1, "b": None, "c": 0}) == {"a": 1, "c": 0}
    assert finite_or_none(float("nan")) is None and finite_or_none(2) == 2.0
    assert time_value(1_700_000_000_123_456_789) == {"sec": 1_700_000_000, "nsec": 123_456_789}
    schema = message_schema("t", "d", {"x": number(), "y": number()}, optional=["y"])
    assert schema["required"] == ["x"] and schema["additionalProperties"] is False
    with pytest.raises(ValueError, match="z"):
        message_schema("t", "d", {"x": number()}, optional=["z"])
