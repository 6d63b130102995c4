"""The JSON schemas generated from the field specs (interfaces/json_schema.py), which recordings carry: valid
draft 2020-12 schemas that accept every valid payload (unpacked) and refuse what the codec refuses."""

from __future__ import annotations

import base64
import json
from typing import Any

import jsonschema
import msgpack
import pytest

from interfaces.codec import Message, encode
from interfaces.json_schema import main, message_schema, schema_bytes
from interfaces.messages import MESSAGES, ArmState, BallObservation, CameraFrame, JointTrajectory, PlannerStatus
from tests.unit.test_interfaces_messages import EXAMPLES


def as_json(payload: bytes) -> Any:
    """A payload unpacked as a JSON tool sees it: bin as base64 text."""
    def default(value: Any) -> Any:
        if isinstance(value, bytes):
            return base64.b64encode(value).decode()
        raise TypeError(type(value))

    return json.loads(json.dumps(msgpack.unpackb(payload, raw=False), default=default))


def validator(cls: type[Message]) -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(message_schema(cls))


@pytest.mark.parametrize("cls", MESSAGES, ids=lambda c: c.__name__)
def test_every_schema_is_a_valid_schema_and_accepts_the_examples(cls: type[Message]) -> None:
    schema = json.loads(schema_bytes(cls))
    jsonschema.Draft202012Validator.check_schema(schema)
    assert schema["title"] == cls.TYPE
    assert schema["required"] == ["v", "type", *(f.name for f in cls.FIELDS)]
    assert schema["properties"]["type"] == {"description": "the message type", "const": cls.TYPE}
    validator(cls).validate(as_json(encode(EXAMPLES[cls])))


def test_units_frames_and_limits_are_in_the_schema() -> None:
    props = message_schema(BallObservation)["properties"]
    assert props["p_WB"]["description"].startswith("[m] (W) triangulated ball centre")
    assert props["p_WB"]["anyOf"][1] == {"type": "null"}
    assert props["p_WB"]["anyOf"][0]["minItems"] == props["p_WB"]["anyOf"][0]["maxItems"] == 3
    assert props["n_cameras"]["minimum"] == 0 and props["n_cameras"]["maximum"] == 16
    assert props["stamp_ns"]["description"].startswith("[ns]")
    coeffs = message_schema(JointTrajectory)["properties"]["segments"]["items"]["properties"]["coeffs"]
    assert coeffs["minItems"] == 6 and coeffs["items"]["minItems"] == 7
    assert message_schema(PlannerStatus)["properties"]["stage"]["enum"] == ["awaiting", "preparation", "hitting",
                                                                            "finishing"]
    assert message_schema(CameraFrame)["properties"]["data"]["contentEncoding"] == "base64"


@pytest.mark.parametrize(("case", "change"), [
    ("unknown field", {"extra": 1}),
    ("wrong type", {"seq": "1"}),
    ("negative int", {"seq": -1}),
    ("short array", {"q": [0.0] * 6}),
    ("wrong version", {"v": 2}),
    ("wrong type name", {"type": "WamState"}),
])
def test_what_the_codec_refuses_the_schema_refuses(case: str, change: dict[str, Any]) -> None:
    wire = {**as_json(encode(EXAMPLES[ArmState])), **change}
    assert not validator(ArmState).is_valid(wire), case
    missing = as_json(encode(EXAMPLES[ArmState]))
    del missing["qd"]
    assert not validator(ArmState).is_valid(missing)


def test_the_same_specs_give_the_same_bytes_and_the_module_prints_one(capsys) -> None:
    assert schema_bytes(ArmState) == schema_bytes(ArmState)
    assert main(["ArmState"]) == 0
    assert json.loads(capsys.readouterr().out) == message_schema(ArmState)
    assert main(["Nope"]) == 2
