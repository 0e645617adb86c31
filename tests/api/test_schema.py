"""The API schema: the checked-in OpenAPI document is the served one, strict JSON, precise refusals."""

import json
from pathlib import Path

import pytest

from app.api.schema import LIMITS, RequestError, openapi, parse_json, validate

REPO = Path(__file__).resolve().parents[2]


def test_checked_in_openapi_is_what_the_service_serves():
    doc = json.loads((REPO / "docs" / "openapi.json").read_text())
    assert doc == json.loads(json.dumps(openapi())), "regenerate: omnisurface api-schema --out docs/openapi.json"


def test_openapi_is_a_valid_openapi_31_document():
    from jsonschema import Draft202012Validator

    doc = openapi()
    assert doc["openapi"] == "3.1.0"
    for name, schema in doc["components"]["schemas"].items():
        Draft202012Validator.check_schema(schema)
    # every $ref resolves
    text = json.dumps(doc)
    for ref in {p.split('"')[0] for p in text.split('"$ref": "#/components/schemas/')[1:]}:
        assert ref in doc["components"]["schemas"], ref


@pytest.mark.parametrize("raw, why", [
    (b'{"kind": "arrow", "position_mm": [NaN, 1]}', "NaN is not allowed"),
    (b'{"kind": "arrow", "position_mm": [Infinity, 1]}', "Infinity is not allowed"),
    (b'{"kind": "arrow", "position_mm": [1e999, 1]}', "finite"),
    (b'{"kind": "arrow", "kind": "stop"}', "duplicate key 'kind'"),
    (b'{"kind": ', "malformed JSON"),
    (b'\xff\xfe', "not UTF-8"),
])
def test_strict_json_refuses_with_the_reason(raw, why):
    with pytest.raises(RequestError, match=why) as e:
        parse_json(raw)
    assert e.value.status == 400


@pytest.mark.parametrize("body, where, why", [
    ({"kind": "arrow"}, "body", "'position_mm' is a required property"),
    ({"kind": "arrow", "position_mm": [0, 0], "size_mm": -1}, "size_mm", "less than or equal to the minimum of 0"),
    ({"kind": "arrow", "position_mm": [0, 0], "colour": "#fff"}, "body", "'colour' was unexpected"),
    ({"kind": "arrow", "position_mm": [0, 1e6]}, "position_mm[1]", "greater than the maximum"),
    ({"kind": "arrow", "position_mm": [0, 0], "color": "red"}, "color", "does not match"),
    ({"kind": "text", "position_mm": [0, 0], "text": "x" * (LIMITS["text_chars"] + 1)}, "text", "is too long"),
    ({"kind": "text", "position_mm": [0, 0]}, "body", "'text' is a required property"),
    ({"kind": "polygon", "points_mm": [[0, 0], [1, 1]]}, "points_mm", "too short"),
    ({"kind": "laser", "position_mm": [0, 0]}, "kind", "is not one of"),
    ({"kind": "arrow", "position_mm": [0, 0], "ttl_s": 0}, "ttl_s", "less than or equal to the minimum of 0"),
])
def test_symbol_refusals_name_the_field(body, where, why):
    with pytest.raises(RequestError, match=why) as e:
        validate("Symbol", body)
    assert e.value.where == ("" if where == "body" else where)


def test_scene_limits_symbol_count_and_ids():
    ok = {"symbols": {f"s{i}": {"kind": "target", "position_mm": [i, 0]} for i in range(LIMITS["symbols"])}}
    validate("Scene", ok)
    ok["symbols"]["one-too-many"] = {"kind": "target", "position_mm": [0, 0]}
    with pytest.raises(RequestError, match="too many properties|more properties"):
        validate("Scene", ok)
    with pytest.raises(RequestError, match="does not match"):
        validate("Scene", {"symbols": {"bad id!": {"kind": "target", "position_mm": [0, 0]}}})
    with pytest.raises(RequestError, match=r"symbols\.a\.size_mm"):
        validate("Scene", {"symbols": {"a": {"kind": "target", "position_mm": [0, 0], "size_mm": 1e9}}})
