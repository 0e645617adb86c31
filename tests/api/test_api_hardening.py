"""The robot API under hostile input (#16): bounded validation before the schema,
large bodies checked out of process with a per-client concurrency limit, the Origin
check, idle and half-open connections closed, one JSON error for every malformed
body, CLI and token-file refusals, text the font cannot draw."""

import json
import socket
import time
import urllib.request

import pytest

from api_fakes import make_service
from app.api.auth import load_or_create_token
from app.api.schema import LIMITS, RequestError, parse_json, validate
from app.api.service import MAX_HEAVY_PER_CLIENT, MAX_HEAVY_PER_PEER
from app.bench.hostile import polygon_body


def http(url, method, path, body=None, headers=None):
    req = urllib.request.Request(url + "/api/v1" + path, data=body, method=method,
                                 headers={"Content-Type": "application/json", **(headers or {})})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read() or b"null"), dict(r.headers)
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"null"), dict(e.headers)


@pytest.fixture(scope="module")
def svc():
    s, url, pipe = make_service(rate=1000.0, burst=2000.0, idle_timeout_s=1.0,
                                allow_origins=["http://robot-panel.example:8080"])
    yield s, url
    s.stop()


def test_an_oversized_polygon_is_refused_by_its_bound_without_the_schema_walk(monkeypatch):
    import app.api.schema as schema

    body = polygon_body(1_400_000)
    assert len(body) > 1_390_000

    class Walked:
        def iter_errors(self, value):
            raise AssertionError("the schema walk ran on an oversized body (1700 ms here)")

    # the bound refuses it before the schema's validator looks at it (a timed bound here
    # failed under the suite's load: 297 ms against 250; it measured 25-125 ms, printed below)
    monkeypatch.setitem(schema._VALIDATORS, "Symbol", Walked())
    t0 = time.perf_counter()
    with pytest.raises(RequestError) as e:
        validate("Symbol", parse_json(body, "Symbol"))
    print(f"refused in {1000 * (time.perf_counter() - t0):.0f} ms")
    assert str(e.value) == f"points_mm: more than {LIMITS['polygon_points']} items" and e.value.where == "points_mm"


def test_values_hidden_under_an_unknown_key_are_still_counted():
    body = json.dumps({"kind": "arrow", "position_mm": [0, 0], "x": [[0, 0]] * 110_000}).encode()
    with pytest.raises(RequestError, match="more than 300000 values") as e:
        parse_json(body, "Symbol")
    assert e.value.status == 413


@pytest.mark.parametrize("raw, why", [
    (b'{"kind": "arrow", "position_mm": [' + b"9" * 5000 + b', 0]}', "number in the body is too long"),
    (b'{"kind": "arrow", "position_mm": [' + b"9" * 4000 + b', 0]}', "position_mm[0]: 9999"),
    (b'{"kind": "arrow", "position_mm": [NaN, 0]}', "NaN is not allowed"),
    (b'{"kind": "arrow", "position_mm": [-Infinity, 0]}', "-Infinity is not allowed"),
    (b'{"kind": "arrow", "position_mm": [0, 0], "text": ' + b"[" * 40 + b"]" * 40 + b"}", "deeper than 16"),
    (b"[" * 100_000 + b"]" * 100_000, "deeper than 16"),
])
def test_malformed_bodies_get_one_json_400(svc, raw, why):
    s, url = svc
    st, resp, _ = http(url, "PUT", "/symbols/a", raw)
    assert st == 400 and why in resp["error"], resp


def test_a_large_valid_body_is_checked_out_of_process_and_applied(svc):
    s, url = svc
    pts = [[10.0 + i % 50, 20.0 + i // 50] for i in range(LIMITS["polygon_points"])]
    body = json.dumps({"kind": "polygon", "points_mm": pts}).encode()
    assert len(body) > 2048                       # over INLINE_BODY_BYTES: goes to the worker
    st, resp, _ = http(url, "PUT", "/symbols/zone", body)
    assert st == 200 and resp["ok"]
    assert s.scene.get("zone")["points_mm"] == pts
    bad = json.dumps({"kind": "polygon", "points_mm": pts + [[0, 1e6]]}).encode()
    st, resp, _ = http(url, "PUT", "/symbols/zone", bad)
    assert st == 400 and resp == {"error": f"points_mm: more than {LIMITS['polygon_points']} items",
                                  "where": "points_mm"}
    assert s.checker.worker_starts == 1


def _stalled_body(port, client_id, n=100_000):
    """A PUT whose headers say n bytes, with only a few sent: in flight until closed."""
    s = socket.create_connection(("127.0.0.1", port))
    s.sendall((f"PUT /api/v1/symbols/s HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nX-Client-Id: {client_id}\r\n"
               f"Content-Type: application/json\r\nContent-Length: {n}\r\n\r\n{{").encode())
    return s


def test_a_client_over_its_concurrent_large_bodies_gets_429_at_once(svc):
    s, url = svc
    held = [_stalled_body(s.port, "greedy") for _ in range(MAX_HEAVY_PER_CLIENT)]
    try:
        time.sleep(0.2)
        t0 = time.perf_counter()
        st, resp, h = http(url, "PUT", "/symbols/b", polygon_body(100_000), {"X-Client-Id": "greedy"})
        assert st == 429 and h["Retry-After"] == "1" and "in flight per client" in resp["error"]
        assert time.perf_counter() - t0 < 0.5
        # another client on the same address is not affected (the address's limit is larger)
        st, resp, _ = http(url, "PUT", "/symbols/b", polygon_body(100_000), {"X-Client-Id": "other"})
        assert st == 400 and "more than" in resp["error"]
        # the address: MAX_HEAVY_PER_PEER in flight, whatever the ids; the next one 429
        held += [_stalled_body(s.port, f"rot{i}") for i in range(MAX_HEAVY_PER_PEER - len(held))]
        time.sleep(0.2)
        st, resp, _ = http(url, "PUT", "/symbols/b", polygon_body(100_000), {"X-Client-Id": "fresh"})
        assert st == 429 and "per address" in resp["error"]
        # a small body (an arrow) is never held up by them
        st, _, _ = http(url, "PUT", "/symbols/a", json.dumps({"kind": "arrow", "position_mm": [50, 50]}).encode(),
                        {"X-Client-Id": "fresh"})
        assert st == 200
    finally:
        for c in held:
            c.close()
    time.sleep(0.2)
    st, _, _ = http(url, "PUT", "/symbols/b", polygon_body(100_000), {"X-Client-Id": "greedy"})
    assert st == 400                              # the slots were given back


def _ws_status(port, origin=None):
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    hdr = f"Origin: {origin}\r\n" if origin else ""
    s.sendall((f"GET /api/v1/events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
               "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
               f"{hdr}\r\n").encode())
    data = s.recv(4096)
    s.close()
    return int(data.split(b" ")[1]), data


def test_origin_not_allowed_is_refused_on_http_and_websocket(svc):
    s, url = svc
    st, resp, _ = http(url, "GET", "/status", headers={"Origin": "http://evil.example"})
    assert st == 403 and "Origin 'http://evil.example' is not allowed" in resp["error"]
    st, _, _ = http(url, "PUT", "/symbols/o", json.dumps({"kind": "arrow", "position_mm": [5, 5]}).encode(),
                    {"Origin": "http://evil.example"})
    assert st == 403 and "o" not in s.scene.specs()
    code, data = _ws_status(s.port, "http://evil.example")
    assert code == 403 and b"serial" not in data and b'"error"' in data
    for ok in (f"http://127.0.0.1:{s.port}", f"http://localhost:{s.port}", "http://robot-panel.example:8080"):
        assert http(url, "GET", "/status", headers={"Origin": ok})[0] == 200, ok
    assert http(url, "GET", "/status", headers={"Origin": f"http://127.0.0.1:{s.port + 1}"})[0] == 403
    assert http(url, "GET", "/status", headers={"Origin": "null"})[0] == 403
    assert http(url, "GET", "/status")[0] == 200            # no Origin: a robot, curl
    assert _ws_status(s.port)[0] == 101
    assert _ws_status(s.port, f"http://localhost:{s.port}")[0] == 101


def test_half_open_connections_are_closed_and_others_answered_meanwhile(svc):
    s, url = svc                                   # idle_timeout_s=1.0 in the fixture
    socks = []
    for i in range(50):
        c = socket.create_connection(("127.0.0.1", s.port))
        if i % 2:
            c.sendall(b"GET /api/v1/status HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Cl")   # part of the headers
        c.settimeout(4.0)
        socks.append(c)
    t0 = time.perf_counter()
    assert http(url, "GET", "/status")[0] == 200
    assert time.perf_counter() - t0 < 0.5
    closed_at = []
    for c in socks:
        assert c.recv(1024) == b""                  # closed by the server, not by our timeout
        closed_at.append(time.perf_counter() - t0)
        c.close()
    assert max(closed_at) < 2.0, max(closed_at)


def test_text_the_font_cannot_draw_is_refused_naming_the_character(svc):
    s, url = svc
    st, resp, _ = http(url, "PUT", "/symbols/t", json.dumps(
        {"kind": "text", "position_mm": [50, 50], "text": "STOP 停止"}).encode("utf-8"))
    assert st == 400 and "'停' (U+505C) at 5 cannot be drawn" in resp["error"] and resp["where"] == "text"
    assert "t" not in s.scene.specs()
    st, _, _ = http(url, "PUT", "/symbols/t", json.dumps(
        {"kind": "text", "position_mm": [50, 50], "text": "STOP ~ {ok}"}).encode())
    assert st == 200


@pytest.mark.parametrize("args, why", [
    (["--rate", "0"], "--rate must be a positive number"),
    (["--rate", "-5"], "--rate must be a positive number"),
    (["--rate", "nan"], "--rate must be a positive number"),
    (["--burst", "0"], "--burst must be a positive number"),
    (["--allow-origin", "evil.example/x"], "--allow-origin 'evil.example/x'"),
])
def test_serve_refuses_bad_limits_with_one_line(tmp_path, capsys, args, why):
    from app.cli.main import main
    rc = main(["serve", "--calib", str(tmp_path / "none.json"), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("omnisurface: error: ") and why in err[0], err


def test_token_file_that_is_a_folder_or_empty_is_one_line(tmp_path):
    with pytest.raises(ValueError, match="is not a file"):
        load_or_create_token(tmp_path)
    empty = tmp_path / "empty"
    empty.write_text("")
    empty.chmod(0o600)
    with pytest.raises(ValueError, match="is empty"):
        load_or_create_token(empty)
    (tmp_path / "f").write_text("x")
    with pytest.raises(ValueError, match="cannot be created"):
        load_or_create_token(tmp_path / "f" / "token")            # its folder is a file


def test_the_service_refuses_a_rate_limit_that_would_not_limit():
    from app.api.service import ApiService, ProjectionTarget
    for rate, burst in ((0, 10), (-5, 10), (10, 0), (float("inf"), 10)):
        with pytest.raises(ValueError, match="rate limit must be positive"):
            ApiService(ProjectionTarget(), rate_per_s=rate, burst=burst)
