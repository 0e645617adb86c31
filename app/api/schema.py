"""The robot API's schema: request and response bodies as JSON Schema (2020-12), the
OpenAPI 3.1 document built from them, strict JSON parsing and validation.

One source of truth: the service validates every request body against the same
schemas it publishes at ``/api/v1/openapi.json`` (checked into
``docs/openapi.json``; ``tests/api/test_schema.py`` keeps the two equal), so a robot
developer's generated client and the server cannot disagree.

Limits are part of the schema (``LIMITS``): symbol count, string and image sizes,
coordinate ranges. Non-finite numbers never get in: the JSON parser refuses ``NaN``
and ``Infinity`` (Python's ``json`` accepts them by default) and duplicate keys.
"""

from __future__ import annotations

import copy
import itertools
import json
import math

from jsonschema import Draft202012Validator

API_VERSION = "1.0.0"
PREFIX = "/api/v1"

LIMITS = {
    "symbols": 256,                 # per scene
    "text_chars": 200,
    "id_chars": 64,
    "polygon_points": 256,
    "coord_mm": 10000.0,            # |x|, |y|, |z| in the plane or robot frame
    "size_mm": 5000.0,
    "image_bytes": 4 * 1024 * 1024,  # decoded file bytes of one image (base64 adds a third)
    "image_pixels": 16_000_000,
    "symbol_image_bytes": 512 * 1024,
    "symbol_image_pixels": 4_000_000,
    "image_symbols": 16,
    "heartbeat_clients": 256,
    "body_bytes": 6 * 1024 * 1024,
    "ttl_s": 86400.0,
    "blink_hz": 10.0,
    "heartbeat_s": 60.0,
}
SYMBOL_KINDS = ("arrow", "stop", "target", "outline", "polygon", "text", "image")

_b64 = lambda n: 4 * ((n + 2) // 3)  # noqa: E731 - base64 length of n bytes

_num = {"type": "number"}
_coord = {"type": "number", "minimum": -LIMITS["coord_mm"], "maximum": LIMITS["coord_mm"]}
_point2 = {"type": "array", "items": _coord, "minItems": 2, "maxItems": 2}
_size = {"type": "number", "exclusiveMinimum": 0, "maximum": LIMITS["size_mm"]}
_color = {"type": "string", "pattern": "^#[0-9a-fA-F]{6}$",
          "description": "RGB colour as #rrggbb (what the projector adds to the surface; black adds nothing)"}
_frame = {"type": "string", "enum": ["plane", "robot"], "default": "plane",
          "description": "coordinates in the plane frame (default) or the registered robot frame"}
ID_PATTERN = "^[A-Za-z0-9_.:-]{1,%d}$" % LIMITS["id_chars"]
# what the projector's font (OpenCV's Hershey simplex) can draw: printable ASCII
TEXT_PATTERN = "^[ -~]*$"
# base64 of a file starting with the PNG signature or a JPEG SOI marker
IMAGE_B64_PATTERN = "^(iVBORw0KGgo|/9j/)[A-Za-z0-9+/]*={0,2}$"

SYMBOL = {
    "type": "object",
    "title": "Symbol",
    "description": (
        "One symbol on the surface. Positions and sizes in mm; rotation counter-clockwise seen from the devices "
        "(plane x towards plane y). arrow/stop/target/outline are drawn from assets/symbols scaled to size_mm and "
        "centred on position_mm; polygon is a closed outline (or filled zone) through points_mm; text has a cap "
        "height of size_mm; image is a PNG or JPEG scaled to size_mm (width, or [width, height])."),
    "additionalProperties": False,
    "required": ["kind"],
    "properties": {
        "kind": {"type": "string", "enum": list(SYMBOL_KINDS)},
        "position_mm": {"type": "array", "items": _coord, "minItems": 2, "maxItems": 3,
                        "description": "centre (x, y) in the plane frame, or (x, y, z) in the robot frame"},
        "size_mm": {"oneOf": [_size, {"type": "array", "items": _size, "minItems": 2, "maxItems": 2}],
                    "description": "width, or [width, height]; for text the cap height"},
        "rotation_deg": {"type": "number", "minimum": -3600, "maximum": 3600},
        "color": _color,
        "text": {"type": "string", "minLength": 1, "maxLength": LIMITS["text_chars"], "pattern": TEXT_PATTERN,
                 "description": "printable ASCII (space to ~): the font has no other characters"},
        "points_mm": {"type": "array", "items": {"type": "array", "items": _coord, "minItems": 2, "maxItems": 3},
                      "minItems": 3, "maxItems": LIMITS["polygon_points"],
                      "description": "polygon vertices, (x, y) in the plane frame or (x, y, z) in the robot frame"},
        "line_mm": {"type": "number", "exclusiveMinimum": 0, "maximum": 200,
                    "description": "outline width of a polygon (default 3 mm)"},
        "filled": {"type": "boolean", "description": "fill the polygon (a stop zone) instead of outlining it"},
        "image_base64": {"type": "string", "minLength": 8, "maxLength": _b64(LIMITS["symbol_image_bytes"]),
                         "pattern": IMAGE_B64_PATTERN, "description": "PNG or JPEG file, base64"},
        "blink_hz": {"type": "number", "minimum": 0, "maximum": LIMITS["blink_hz"],
                     "description": "0: steady; otherwise on half of each period"},
        "ttl_s": {"type": "number", "exclusiveMinimum": 0, "maximum": LIMITS["ttl_s"],
                  "description": "seconds until the symbol is removed by itself (an event says so)"},
        "frame": _frame,
    },
    "allOf": [
        {"if": {"properties": {"kind": {"const": "polygon"}}, "required": ["kind"]},
         "then": {"required": ["points_mm"]}, "else": {"required": ["position_mm"]}},
        {"if": {"properties": {"kind": {"const": "text"}}, "required": ["kind"]},
         "then": {"required": ["text"], "properties": {"size_mm": {"anyOf": [
             {"type": "number", "maximum": 500}, {"type": "array", "items": {"maximum": 500}}]}}}},
        {"if": {"properties": {"kind": {"const": "image"}}, "required": ["kind"]},
         "then": {"required": ["image_base64"]}},
    ],
}

SCENE = {
    "type": "object", "title": "Scene", "additionalProperties": False, "required": ["symbols"],
    "description": "the whole scene, replaced atomically: every symbol is checked before any is shown",
    "properties": {
        "symbols": {"type": "object", "maxProperties": LIMITS["symbols"],
                    "propertyNames": {"pattern": ID_PATTERN}, "additionalProperties": {"$ref": "#/components/schemas/Symbol"}},
    },
}

PROJECTOR = {
    "type": "object", "title": "Projector", "additionalProperties": False, "required": ["blank"],
    "properties": {"blank": {"type": "boolean", "description": "true: the projector shows black"}},
}

SAFETY = {
    "type": "object", "title": "Safety", "additionalProperties": False, "required": ["policy"],
    "description": "the safety masking's policy (docs/safety.md); 'off' is refused here: only an operator "
                   "turns masking off, in the app or on the command line",
    "properties": {"policy": {"type": "string", "enum": ["mask", "dim", "blank"],
                              "description": "mask: cut people out (default); dim: cut them and dim the rest; "
                                             "blank: all black while anyone is in the light"}},
}

SAFETY_STATE = {
    "type": "object", "title": "SafetyState",
    "required": ["state", "masked_pct", "blank_ms", "policy"],
    "properties": {
        "state": {"type": "string", "enum": ["ok", "masked", "blanked", "off"],
                  "description": "masked: someone is cut out; blanked: black (no fresh depth for blank_ms); "
                                 "off: no live projection"},
        "masked_pct": {"type": "number", "description": "share of the projector masked (%)"},
        "blank_ms": {"type": "number", "description": "ms without a fresh depth frame, while blanked"},
        "policy": {"type": ["string", "null"], "enum": ["mask", "dim", "blank", "off", None]},
    },
}

IMAGE = {
    "type": "object", "title": "Image", "additionalProperties": False, "required": ["image_base64"],
    "description": "an image shown over the whole correction area, under the symbols",
    "properties": {
        "image_base64": {"type": "string", "minLength": 8, "maxLength": _b64(LIMITS["image_bytes"]),
                         "pattern": IMAGE_B64_PATTERN, "description": "PNG or JPEG file, base64"},
        "fit": {"type": "string", "enum": ["contain", "cover"], "default": "contain"},
    },
}

HEARTBEAT = {
    "type": "object", "title": "Heartbeat", "additionalProperties": False,
    "description": ("keeps this client's symbols alive: once enabled, if no heartbeat arrives within timeout_s "
                    "the client's symbols are removed; timeout_s 0 turns it off"),
    "properties": {"timeout_s": {"type": "number", "minimum": 0, "maximum": LIMITS["heartbeat_s"]}},
}

_matrix4 = {"type": "array", "minItems": 4, "maxItems": 4,
            "items": {"type": "array", "minItems": 4, "maxItems": 4,
                      "items": {"type": "number", "minimum": -1e5, "maximum": 1e5}}}

ROBOT_FRAME = {
    "type": "object", "title": "RobotFrame", "additionalProperties": False, "required": ["T_plane_robot"],
    "properties": {"T_plane_robot": {**_matrix4, "description": "4x4 rigid transform, robot frame -> plane frame, mm"}},
}

MARKS = {
    "type": "object", "title": "Marks", "additionalProperties": False,
    "description": "show n numbered marks spread over the correction area for the robot to touch",
    "properties": {"n": {"type": "integer", "minimum": 3, "maximum": 9, "default": 4}},
}

REGISTRATION = {
    "type": "object", "title": "Registration", "additionalProperties": False, "required": ["touches"],
    "properties": {
        "touches": {"type": "array", "minItems": 3, "maxItems": 9,
                    "items": {"type": "object", "additionalProperties": False, "required": ["mark", "robot_mm"],
                              "properties": {"mark": {"type": "integer", "minimum": 0, "maximum": 8},
                                             "robot_mm": {"type": "array", "items": _coord, "minItems": 3,
                                                          "maxItems": 3}}}},
    },
}

ERROR = {"type": "object", "title": "Error", "required": ["error"],
         "properties": {"error": {"type": "string"}, "where": {"type": "string"}}}

ACK = {"type": "object", "title": "Ack", "required": ["ok", "version"],
       "properties": {"ok": {"type": "boolean"}, "version": {"type": "integer"},
                      "frame": {"type": ["integer", "null"],
                                "description": "live frames processed when the change was handed to the pipeline"},
                      "id": {"type": "string"}, "removed": {"type": "integer"}}}

STATUS = {
    "type": "object", "title": "Status",
    "required": ["calibrated", "blank", "symbols", "faults", "correction_area_mm"],
    "properties": {
        "calibrated": {"type": "boolean"},
        "device": {"type": "object"},
        "correction_area_mm": {"type": ["array", "null"], "items": _num},
        "fps": {"type": ["number", "null"]},
        "latency_ms": {"type": ["number", "null"]},
        "end_to_end": {"$ref": "#/components/schemas/EndToEndLatency"},
        "frames": {"type": "integer"},
        "blank": {"type": "boolean"},
        "symbols": {"type": "integer"},
        "content_version": {"type": "integer"},
        "shown_version": {"type": ["integer", "null"]},
        "shown_since_frame": {"type": ["integer", "null"]},
        "robot_frame": {"type": "boolean"},
        "faults": {"type": "array", "items": {"type": "string"}},
        "safety": {"$ref": "#/components/schemas/SafetyState"},
        "api_version": {"type": "string"},
        "health": {"$ref": "#/components/schemas/HealthState"},
    },
}

END_TO_END = {
    "type": ["object", "null"], "title": "EndToEndLatency",
    "description": "from the camera frame's capture (its timestamp where the camera gives one in this host's clock, "
                   "else its read) to the projector: the projector window's paint in the GUI (at: paint), the "
                   "projector output's show headless (at: show); over the last frames; null: no live projection. "
                   "The display's scan-out and the projector's own input lag come on top",
    "required": ["at", "median_ms", "p95_ms", "shown_fps", "frames"],
    "properties": {
        "at": {"enum": ["show", "paint"]},
        "median_ms": {"type": ["number", "null"]}, "p95_ms": {"type": ["number", "null"]},
        "shown_fps": {"type": ["number", "null"]}, "frames": {"type": "integer"},
    },
}

HEALTH_STATE = {
    "type": "object", "title": "HealthState",
    "description": "the calibration health while live (docs/health.md): how far the content now lands from where "
                   "the calibration puts it, from what the camera sees",
    "required": ["state"],
    "properties": {
        "state": {"enum": ["off", "learning", "ok", "bumped", "reregistering"]},
        "bumped": {"type": "boolean"},
        "shift_mm": {"type": ["number", "null"], "description": "shift since Live started (or the last "
                                                                  "re-registration), mm on the surface"},
        "offset_mm": {"type": ["number", "null"]},
        "shift_xy_mm": {"type": ["array", "null"], "items": _num},
        "threshold_mm": {"type": "number"},
        "checks": {"type": "integer"}, "skipped": {"type": "integer"}, "alarms": {"type": "integer"},
        "flagged_at_s": {"type": ["number", "null"]}, "check_ms": {"type": ["number", "null"]},
        "skip_reason": {"type": ["string", "null"]}, "rate_hz": {"type": "number"},
    },
}

UNCERTAINTY = {
    "type": "object", "title": "Uncertainty",
    "description": "the predicted 1-sigma landing error (mm, per axis of the 2-D error) over the correction area "
                   "(docs/uncertainty.md): sigma_mm[i][j] at (x_mm[j], y_mm[i]), rows from the top (y decreasing), "
                   "null where the depth has no surface; 95 % of landings within bound_95_factor x sigma",
    "required": ["spacing_mm", "size_mm", "x_mm", "y_mm", "sigma_mm", "predicted_rmse_mm"],
    "properties": {
        "spacing_mm": {"type": "number"}, "size_mm": {"type": "array", "items": _num},
        "x_mm": {"type": "array", "items": _num}, "y_mm": {"type": "array", "items": _num},
        "sigma_mm": {"type": "array", "items": {"type": "array", "items": {"type": ["number", "null"]}}},
        "sigma_calibration_mm": {"type": "array", "items": {"type": "array", "items": {"type": ["number", "null"]}}},
        "sigma_depth_mm": {"type": "array", "items": {"type": "array", "items": {"type": ["number", "null"]}}},
        "predicted_rmse_mm": {"type": ["number", "null"]}, "max_sigma_mm": {"type": ["number", "null"]},
        "bound_95_factor": {"type": "number"}, "notes": {"type": "array", "items": {"type": "string"}},
    },
}

SCHEMAS = {"Symbol": SYMBOL, "Scene": SCENE, "Projector": PROJECTOR, "Image": IMAGE, "Heartbeat": HEARTBEAT,
           "RobotFrame": ROBOT_FRAME, "Marks": MARKS, "Registration": REGISTRATION, "Error": ERROR, "Ack": ACK,
           "Status": STATUS, "Safety": SAFETY, "SafetyState": SAFETY_STATE, "HealthState": HEALTH_STATE,
           "Uncertainty": UNCERTAINTY, "EndToEndLatency": END_TO_END}


def _ref(name):
    return {"$ref": f"#/components/schemas/{name}"}


def _json(schema):
    return {"content": {"application/json": {"schema": schema}}}


def _errors(*codes):
    why = {"400": "malformed JSON, NaN or infinity, duplicate keys, nesting deeper than 16 levels, a number too "
                  "long, a value the schema refuses, or text the projector's font cannot draw (says which)",
           "401": "missing or wrong bearer token",
           "403": "a request for another host name than 127.0.0.1, localhost or [::1] on a loopback service "
                  "(a DNS-rebinding guard), or an Origin header that is neither the service's own nor allowed "
                  "(serve --allow-origin)",
           "404": "no such symbol", "408": "the body did not arrive in time",
           "409": "not possible now (says why)",
           "413": "body or image too large", "415": "not JSON",
           "422": "well-formed but not usable: an image that does not decode, a matrix that is not rigid, "
                  "touches that name a mark twice or do not fit",
           "429": "too many requests from this client, or too many large bodies in flight (Retry-After)",
           "503": "a large body could not be checked in time (Retry-After)"}
    return {c: {"description": why[c], **_json(_ref("Error"))} for c in codes}


def openapi() -> dict:
    """The OpenAPI 3.1 document of the service."""
    sid = {"name": "symbol_id", "in": "path", "required": True,
           "schema": {"type": "string", "pattern": ID_PATTERN}}
    client = {"name": "X-Client-Id", "in": "header", "required": False,
              "description": "names the client for heartbeats, rate limits and symbol ownership (default: its address)",
              "schema": {"type": "string", "pattern": ID_PATTERN}}
    ack = {"200": {"description": "applied", **_json(_ref("Ack"))}}
    w = ("400", "401", "403", "408", "413", "415", "422", "429", "503")

    def op(summary, body=None, ok=None, errors=w, params=(client,)):
        o = {"summary": summary, "parameters": list(params), "responses": {**(ok or ack), **_errors(*errors)}}
        if body is not None:
            o["requestBody"] = {"required": True, **_json(_ref(body))}
        return o

    read_err = ("400", "401", "403", "429")
    paths = {
        f"{PREFIX}/status": {"get": op("status: calibration, device, correction area, fps, latency, faults",
                                       ok={"200": {"description": "status", **_json(_ref("Status"))}},
                                       errors=read_err)},
        f"{PREFIX}/uncertainty": {"get": op(
            "the predicted landing error over the correction area, a coarse grid (docs/uncertainty.md)",
            ok={"200": {"description": "the map", **_json(_ref("Uncertainty"))}}, errors=read_err + ("409",),
            params=(client, {"name": "spacing_mm", "in": "query", "required": False,
                             "description": "grid spacing, mm (5 to 100, default 20)",
                             "schema": {"type": "number", "minimum": 5, "maximum": 100}}))},
        f"{PREFIX}/symbols": {"get": op("all symbols by id", errors=read_err, ok={"200": {
            "description": "the scene", **_json(_ref("Scene"))}})},
        f"{PREFIX}/symbols/{{symbol_id}}": {
            "get": op("one symbol", errors=("400", "401", "403", "404", "429"), params=(sid, client),
                      ok={"200": {"description": "the symbol", **_json(_ref("Symbol"))}}),
            "put": op("put or replace a symbol", "Symbol", params=(sid, client), errors=w + ("409",)),
            "delete": op("delete a symbol", params=(sid, client), errors=("400", "401", "403", "404", "429")),
        },
        f"{PREFIX}/scene": {
            "put": op("replace the whole scene atomically", "Scene", errors=w + ("409",)),
            "delete": op("clear: remove every symbol and the image", errors=read_err),
        },
        f"{PREFIX}/projector": {"put": op("blank or unblank the projector", "Projector")},
        f"{PREFIX}/safety": {"put": op("the safety masking's policy: mask, dim or blank (never off)", "Safety",
                                       errors=w + ("409",))},
        f"{PREFIX}/image": {"put": op("show an image in the correction area", "Image"),
                            "delete": op("remove the image", errors=read_err)},
        f"{PREFIX}/heartbeat": {"post": op("heartbeat (and its timeout) for this client", "Heartbeat")},
        f"{PREFIX}/reregister": {"post": op(
            "quick re-registration after a bump: Live pauses a few seconds, the projector's pose is re-estimated "
            "from a Gray code on the surface and saved with the calibration (docs/health.md)",
            ok={"200": {"description": "re-registered", **_json({"type": "object", "properties": {
                "ok": {"type": "boolean"}, "report": {"type": "object"},
                "health": _ref("HealthState")}})}}, errors=("400", "401", "403", "409", "429"))},
        f"{PREFIX}/robot-frame": {
            "get": op("the registered T_plane_robot (null when none)", errors=read_err,
                      ok={"200": {"description": "the robot frame",
                                  **_json({"type": "object", "properties": {"T_plane_robot": {
                                      "oneOf": [_matrix4, {"type": "null"}]}, "rms_mm": {"type": ["number", "null"]}}})}}),
            "put": op("set T_plane_robot directly (must be rigid)", "RobotFrame"),
        },
        f"{PREFIX}/robot-frame/marks": {"post": op(
            "show numbered marks to touch; returns their plane coordinates", "Marks",
            ok={"200": {"description": "the marks", **_json({"type": "object", "properties": {
                "marks": {"type": "array", "items": {"type": "array", "items": _num}}}})}}, errors=w + ("409",))},
        f"{PREFIX}/robot-frame/register": {"post": op(
            "register the robot frame from touched marks (saved with the calibration)", "Registration",
            errors=w + ("409",))},
    }
    return {
        "openapi": "3.1.0",
        "info": {"title": "Omnisurface robot API", "version": API_VERSION,
                 "description": "Robots place symbols in workspace coordinates (mm, plane frame by default); "
                                "see docs/robot-api.md. Events (status, fault, symbol_expired, client_lost, scene, "
                                "health) "
                                f"stream as JSON text messages on the WebSocket GET {PREFIX}/events (same auth), "
                                "which OpenAPI does not describe."},
        "paths": paths,
        "components": {"schemas": copy.deepcopy(SCHEMAS),
                       "securitySchemes": {"bearer": {"type": "http", "scheme": "bearer"}}},
        "security": [{}, {"bearer": []}],
    }


# --- parsing and validation -------------------------------------------------------------------

class RequestError(ValueError):
    """A request the API refuses: ``status`` (HTTP code) and a precise message."""

    def __init__(self, message: str, status: int = 400, where: str = "", headers: dict | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.where = where
        self.headers = headers          # extra response headers (Retry-After)


def _no_constant(name):
    raise RequestError(f"{name} is not allowed: numbers must be finite")


def _no_duplicates(pairs):
    d = {}
    for k, v in pairs:
        if k in d:
            raise RequestError(f"duplicate key {k!r}")
        d[k] = v
    return d


MAX_JSON_VALUES = 300_000      # a full scene of 256 polygons of 256 points fits
MAX_JSON_DEPTH = 16            # the deepest request (a scene's polygon's point's coordinate) is 5 deep
MAX_NUMBER = 1e15              # no request field takes more (the schema's own bounds are far lower)


def parse_json(raw: bytes, schema: str | None = None):
    """Strict JSON: UTF-8, no NaN/Infinity, no duplicate keys, every float finite,
    at most ``MAX_JSON_DEPTH`` levels and ``MAX_JSON_VALUES`` values; integers of any
    length (Python refuses more than 4300 digits) are one clear refusal too. With
    ``schema`` (a name in ``SCHEMAS``), its size bounds (:func:`precheck`) are checked
    right after parsing, before the walk over every value: an oversized body costs
    its parse and little more."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise RequestError("body is not UTF-8") from None
    try:
        value = json.loads(text, parse_constant=_no_constant, object_pairs_hook=_no_duplicates)
    except RequestError:
        raise
    except RecursionError:
        raise RequestError(f"malformed JSON: nested deeper than {MAX_JSON_DEPTH} levels") from None
    except json.JSONDecodeError as exc:
        raise RequestError(f"malformed JSON: {exc.msg}") from None
    except ValueError:                # int('9' * 5000): Python's int-string limit
        raise RequestError(f"a number in the body is too long (numbers are at most {MAX_NUMBER:g})") from None
    if schema is not None:
        precheck(schema, value)

    # every float finite (1e999 parses as inf without a constant), not too deep, not too many values
    stack, n = [(value, 0)], 0
    while stack:
        v, depth = stack.pop()
        n += 1
        if n > MAX_JSON_VALUES:
            raise RequestError(f"body has more than {MAX_JSON_VALUES} values", status=413)
        if isinstance(v, float) and not math.isfinite(v):
            raise RequestError("numbers must be finite")
        if isinstance(v, (dict, list)):
            if depth >= MAX_JSON_DEPTH:
                raise RequestError(f"body nested deeper than {MAX_JSON_DEPTH} levels")
            stack.extend((c, depth + 1) for c in (v.values() if isinstance(v, dict) else v))
    return value


def _path(parts) -> str:
    return "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in parts).lstrip(".")


_JSON_TYPES = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}


def _type_ok(schema: dict, value) -> bool:
    t = schema.get("type")
    if t is None:
        return True
    for name in (t if isinstance(t, list) else [t]):
        if name in ("number", "integer"):
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                return True
        elif isinstance(value, _JSON_TYPES[name]):
            return True
    return False


def _bounds(schema: dict, value, path: list) -> str | None:
    """The first size bound ``value`` breaks under ``schema`` (None: none): array
    lengths (maxItems), string lengths (maxLength), object sizes (maxProperties), number
    magnitudes (``MAX_NUMBER``); it looks only at what the schema can accept (an array
    longer than maxItems is not looked into), so it costs at most what a valid body
    does. Sound: a value it refuses, the schema refuses too."""
    if "$ref" in schema:
        schema = SCHEMAS[schema["$ref"].rsplit("/", 1)[1]]
    for sub in schema.get("allOf", ()):
        why = _bounds(sub, value, path)
        if why:
            return why
    alts = schema.get("oneOf") or schema.get("anyOf")
    if alts:
        fits = [a for a in alts if _type_ok(a.get("$ref") and SCHEMAS[a["$ref"].rsplit("/", 1)[1]] or a, value)]
        whys = [_bounds(a, value, path) for a in fits]
        if fits and all(whys):
            return whys[0]
    if isinstance(value, bool):
        return None
    if isinstance(value, (int, float)):
        return f"{_path(path) or 'body'}: {str(value)[:20]}... is too large" if abs(value) > MAX_NUMBER else None
    if isinstance(value, str):
        n = schema.get("maxLength")
        if n is not None and len(value) > n:
            return f"{_path(path) or 'body'}: longer than {n} characters (is too long)"
        return None
    if isinstance(value, list):
        n = schema.get("maxItems")
        if n is not None and len(value) > n:
            return f"{_path(path) or 'body'}: more than {n} items"
        items = schema.get("items")
        if isinstance(items, dict) and len(value) <= (n if n is not None else MAX_JSON_VALUES):
            for i, v in enumerate(value):
                why = _bounds(items, v, path + [i])
                if why:
                    return why
        return None
    if isinstance(value, dict):
        n = schema.get("maxProperties")
        if n is not None and len(value) > n:
            return f"{_path(path) or 'body'}: more than {n} entries (too many properties)"
        props, extra = schema.get("properties", {}), schema.get("additionalProperties")
        for k, v in value.items():
            sub = props.get(k, extra)
            if isinstance(sub, dict):          # unknown keys (additionalProperties false): the schema says so
                why = _bounds(sub, v, path + [k])
                if why:
                    return why
    return None


def precheck(name: str, value) -> None:
    """Refuse (:class:`RequestError`, 400, ``where`` the path) a value that breaks one
    of schema ``name``'s size bounds, stopping at the first: a walk of at most what a
    valid body holds, before the full (and slower) schema check of :func:`validate`."""
    why = _bounds(SCHEMAS[name], value, [])
    if why:
        where, _, _ = why.partition(": ")
        raise RequestError(why, where="" if where == "body" else where)


def _resolver_schema(name: str) -> dict:
    return {**SCHEMAS[name], "components": {"schemas": SCHEMAS}}


_VALIDATORS = {name: Draft202012Validator(_resolver_schema(name)) for name in SCHEMAS}


def validate(name: str, value) -> None:
    """Raise :class:`RequestError` with the most precise reason when ``value`` does not
    match schema ``name`` (where: the JSON path of the offending value). The size
    bounds are checked first (:func:`precheck`): an oversized body is refused at once."""
    precheck(name, value)
    v = _VALIDATORS[name]
    errors = sorted(itertools.islice(v.iter_errors(value), 50),
                    key=lambda e: (-len(e.absolute_path), str(e.message)))
    if not errors:
        return
    e = errors[0]
    while e.context:                 # oneOf / allOf: the deepest reason
        e = sorted(e.context, key=lambda c: -len(c.absolute_path))[0]
    where = _path(e.absolute_path)
    msg = e.message
    if e.validator == "pattern" and e.validator_value == TEXT_PATTERN and isinstance(e.instance, str):
        i, ch = next((i, c) for i, c in enumerate(e.instance) if not " " <= c <= "~")
        msg = (f"character {ch!r} (U+{ord(ch):04X}) at {i} cannot be drawn: the projector's font has printable "
               "ASCII only (space to ~)")
    if len(msg) > 160:                # the message starts with the (huge) value: say the rule instead
        vv = e.validator_value
        msg = {"maxProperties": f"more than {vv} entries (too many properties)",
               "maxItems": f"more than {vv} items", "maxLength": f"longer than {vv} characters (is too long)",
               "pattern": f"does not match {vv}", "minItems": f"fewer than {vv} items (too short)"}.get(
            e.validator, f"fails {e.validator}: {str(vv)[:80]}")
    raise RequestError(f"{where or 'body'}: {msg}", where=where)
