"""Calibration health in the robot API: in /status, as a ``health`` event's state, and
``POST /reregister`` (409 where the service cannot pause Live; the owner's run otherwise)."""

import json
import sys
import urllib.request
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "api"))
from api_fakes import make_service  # noqa: E402


def _post(url, path):
    req = urllib.request.Request(url + "/api/v1" + path, data=b"", method="POST")
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


class FakeMonitor:
    def __init__(self):
        self.state = {"state": "ok", "bumped": False, "shift_mm": 0.1}

    def status(self):
        return dict(self.state)


def test_health_in_status_and_reregister_over_http():
    svc, url, pipe = make_service()
    try:
        assert svc.status()["health"]["state"] == "off"           # no monitor attached
        code, body = _post(url, "/reregister")
        assert code == 409 and "not offered" in body["error"]
        mon = FakeMonitor()
        pipe.health = mon
        mon.state = {"state": "bumped", "bumped": True, "shift_mm": 1.9}
        with urllib.request.urlopen(url + "/api/v1/status", timeout=10) as r:
            st = json.loads(r.read())
        assert st["health"] == {"state": "bumped", "bumped": True, "shift_mm": 1.9}
        calls = []

        def run(on_progress):
            calls.append(on_progress)
            mon.state = {"state": "learning", "bumped": False, "shift_mm": None}
            return {"rms_px": 0.5, "moved_mm": 1.2}

        svc.target.reregister = run
        code, body = _post(url, "/reregister")
        assert code == 200 and body["report"] == {"rms_px": 0.5, "moved_mm": 1.2}
        assert body["health"]["state"] == "learning" and len(calls) == 1

        def broken(on_progress):
            raise RuntimeError("only 3 surface points have a decoded projector pixel")

        svc.target.reregister = broken
        code, body = _post(url, "/reregister")
        assert code == 409 and "only 3 surface points" in body["error"]
    finally:
        svc.stop()


def test_health_state_change_is_an_event():
    import asyncio

    import aiohttp

    svc, url, pipe = make_service()
    mon = FakeMonitor()
    pipe.health = mon

    async def watch():
        got = []
        async with aiohttp.ClientSession() as s:
            async with s.ws_connect(url + "/api/v1/events") as ws:
                assert json.loads((await ws.receive(timeout=5)).data)["type"] == "hello"
                mon.state = {"state": "bumped", "bumped": True, "shift_mm": 2.1}
                while not got:
                    ev = json.loads((await ws.receive(timeout=10)).data)
                    if ev["type"] == "health" and ev["health"]["state"] == "bumped":
                        got.append(ev)
        return got

    try:
        ev = asyncio.run(watch())
        assert ev[0]["health"]["shift_mm"] == 2.1
    finally:
        svc.stop()
