"""A bounded hostile client mix against a running robot API, and a plain PUT's
latency meanwhile (``omnisurface soak`` and the API hardening bench use it).

:func:`run_hostile` starts the mix in a child process (so that its own Python work
does not share the caller's GIL with the service it measures) and, in the calling
thread, PUTs a small arrow every ``probe_every_s`` on a fresh connection, timing
each answer. The mix, all of it bounded (a fixed number of connections, each
waiting for its answer or for the server to close it):

* ``clients`` oversized-body clients, each with its own ``X-Client-Id`` and
  ``inflight`` requests in flight: a ``body_bytes`` polygon with far more points
  than the schema allows (valid JSON, invalid body: the expensive kind to refuse).
  The default 2 is the service's limit per client (and 16 the double of its limit
  per address): the extra ones get 429 at once and are sent again after
  ``retry_429_s`` (default 1, what ``Retry-After`` says). With a small
  ``retry_429_s`` (a 429 storm) they soon empty the rate bucket of their address,
  shared on loopback with the probe, whose PUTs then get 429 too (``put_failed``,
  ``put_statuses``);
* ``half_open`` connections that send part of a request's headers and then nothing
  (reopened when the server closes them: the count says how many it closed);
* ``bad_origin_ws`` WebSocket upgrades from ``Origin: http://evil.example``, again
  and again (each answer's status is counted: 101 would be a leak);
* a connect flood: ``flood_per_s`` connections a second opened and closed at once.

The result: ``put_latency_ms_p50``/``_p99``/``_max``, ``put_ok``, ``put_failed``
(any answer but 200, or none within ``probe_timeout_s``), and the mix's counts
(``hostile``: answers by status, half-open connections closed by the server, ...).
"""

from __future__ import annotations

import http.client
import json
import subprocess
import sys
import time
import urllib.parse

EVIL_ORIGIN = "http://evil.example"


def polygon_body(body_bytes: int = 1_400_000) -> bytes:
    """A schema-invalid polygon symbol of about ``body_bytes`` (too many points)."""
    point = [123.456789, 98.7654321]
    n = max(300, int(body_bytes / (len(json.dumps(point)) + 2)))
    return json.dumps({"kind": "polygon", "points_mm": [point] * n}).encode()


def _percentile(values, q: float) -> float | None:
    if not values:
        return None
    v = sorted(values)
    k = min(len(v) - 1, max(0, int(round(q / 100.0 * (len(v) - 1)))))
    return round(v[k], 2)


def _mix(host: str, port: int, seconds: float, cfg: dict) -> dict:
    """The child process: the hostile mix for ``seconds``; its counts."""
    import asyncio

    counts: dict = {"answers": {}, "half_open_closed_by_server": 0, "ws_answers": {}, "flood_connects": 0,
                    "errors": 0}
    body = polygon_body(cfg["body_bytes"])
    head = cfg.get("headers") or {}

    def tally(key, status):
        d = counts[key]
        d[status] = d.get(status, 0) + 1

    async def request(raw: bytes) -> str:
        r, w = await asyncio.open_connection(host, port)
        try:
            w.write(raw)
            await w.drain()
            line = await asyncio.wait_for(r.readline(), 30.0)
            return line.split(b" ")[1].decode() if line.count(b" ") >= 1 else "closed"
        finally:
            w.close()

    async def big_client(i: int, end: float) -> None:
        extra = "".join(f"{k}: {v}\r\n" for k, v in head.items())
        raw = (f"PUT /api/v1/symbols/hostile{i} HTTP/1.1\r\nHost: {host}:{port}\r\nX-Client-Id: hostile-{i}\r\n"
               f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n{extra}Connection: close\r\n\r\n"
               ).encode() + body
        while time.monotonic() < end:
            try:
                status = await request(raw)
                tally("answers", status)
                if status == "429":
                    await asyncio.sleep(cfg["retry_429_s"])
            except (OSError, asyncio.TimeoutError, IndexError):
                counts["errors"] += 1
                await asyncio.sleep(0.05)

    async def half_open(end: float) -> None:
        while time.monotonic() < end:
            try:
                r, w = await asyncio.open_connection(host, port)
                w.write(f"PUT /api/v1/symbols/x HTTP/1.1\r\nHost: {host}:{port}\r\nContent-Ty".encode())
                await w.drain()
                left = end - time.monotonic()
                try:
                    if await asyncio.wait_for(r.read(1), max(0.01, left)) == b"":
                        counts["half_open_closed_by_server"] += 1
                except asyncio.TimeoutError:
                    pass
                w.close()
            except OSError:
                counts["errors"] += 1
                await asyncio.sleep(0.05)

    async def bad_ws(end: float) -> None:
        raw = (f"GET /api/v1/events HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\nOrigin: {EVIL_ORIGIN}\r\n"
               "\r\n").encode()
        while time.monotonic() < end:
            try:
                tally("ws_answers", await request(raw))
            except (OSError, asyncio.TimeoutError, IndexError):
                counts["errors"] += 1
            await asyncio.sleep(0.05)

    async def flood(end: float) -> None:
        per_s = cfg["flood_per_s"]
        while time.monotonic() < end:
            t0 = time.monotonic()
            for _ in range(per_s):
                try:
                    _, w = await asyncio.open_connection(host, port)
                    w.close()
                    counts["flood_connects"] += 1
                except OSError:
                    counts["errors"] += 1
            await asyncio.sleep(max(0.0, 1.0 - (time.monotonic() - t0)))

    async def main():
        end = time.monotonic() + seconds
        tasks = [big_client(i, end) for i in range(cfg["clients"]) for _ in range(cfg["inflight"])]
        tasks += [half_open(end) for _ in range(cfg["half_open"])]
        tasks += [bad_ws(end) for _ in range(cfg["bad_origin_ws"])]
        if cfg["flood_per_s"] > 0:
            tasks.append(flood(end))
        print("ready", flush=True)
        await asyncio.gather(*tasks)

    asyncio.run(main())
    return counts


def run_hostile(base_url: str, seconds: float = 10.0, clients: int = 8, inflight: int = 2,
                body_bytes: int = 1_400_000, half_open: int = 50, bad_origin_ws: int = 2, flood_per_s: int = 20,
                probe_every_s: float = 0.05, probe_timeout_s: float = 10.0, headers: dict | None = None,
                probe_path: str = "/api/v1/symbols/probe", retry_429_s: float = 1.0) -> dict:
    """Run the mix against ``base_url`` (``http://HOST:PORT``) for ``seconds`` and time
    a plain arrow PUT meanwhile; see the module docstring. ``headers`` go on every
    request (e.g. ``{"Authorization": "Bearer ..."}``)."""
    u = urllib.parse.urlsplit(base_url)
    host, port = u.hostname, u.port or 80
    cfg = {"clients": clients, "inflight": inflight, "body_bytes": body_bytes, "half_open": half_open,
           "bad_origin_ws": bad_origin_ws, "flood_per_s": flood_per_s, "headers": dict(headers or {}),
           "retry_429_s": max(0.001, float(retry_429_s))}
    # a fresh interpreter (not fork: the caller has threads; not spawn: it re-imports __main__)
    proc = subprocess.Popen([sys.executable, "-m", "app.bench.hostile", json.dumps([host, port, seconds, cfg])],
                            stdout=subprocess.PIPE, text=True)
    proc.stdout.readline()                      # "ready" (or "" if it died)
    time.sleep(min(1.0, 0.1 * seconds))         # let the mix build up
    lat, failed, statuses = [], 0, {}
    end = time.monotonic() + seconds * 0.85
    i = 0
    while time.monotonic() < end:
        body = json.dumps({"kind": "arrow", "position_mm": [50.0 + (i % 2) * 20.0, 50.0], "size_mm": 40.0})
        t0 = time.perf_counter()
        try:
            c = http.client.HTTPConnection(host, port, timeout=probe_timeout_s)
            c.request("PUT", probe_path, body, {"Content-Type": "application/json", "X-Client-Id": "probe",
                                                **(headers or {})})
            r = c.getresponse()
            r.read()
            c.close()
            statuses[r.status] = statuses.get(r.status, 0) + 1
            if r.status == 200:
                lat.append(1000.0 * (time.perf_counter() - t0))
            else:
                failed += 1
        except OSError:
            failed += 1
        i += 1
        time.sleep(max(0.0, probe_every_s - (time.perf_counter() - t0)))
    try:
        text, _ = proc.communicate(timeout=seconds + 60.0)
        counts = json.loads(text)
    except (subprocess.TimeoutExpired, ValueError):
        proc.kill()
        proc.wait()
        counts = {"error": f"the hostile mix did not report (exit code {proc.returncode})"}
    return {"seconds": seconds, "put_ok": len(lat), "put_failed": failed, "put_statuses": statuses,
            "put_latency_ms_p50": _percentile(lat, 50), "put_latency_ms_p99": _percentile(lat, 99),
            "put_latency_ms_max": round(max(lat), 2) if lat else None, "hostile": counts}


if __name__ == "__main__":
    _host, _port, _seconds, _cfg = json.loads(sys.argv[1])
    _counts = _mix(_host, _port, _seconds, _cfg)
    print(json.dumps(_counts), flush=True)
