"""A small Python client for the robot API (standard library only, so robot code can
copy this one file; the WebSocket events need aiohttp).

    from app.api.client import OmnisurfaceClient
    omni = OmnisurfaceClient("http://127.0.0.1:8765", client_id="arm-1")
    omni.put_symbol("path", kind="arrow", position_mm=[120, 80], size_mm=100, rotation_deg=30,
                    color="#00ff00", ttl_s=5)
    omni.start_heartbeat(timeout_s=1.0)   # the arm's symbols vanish if this program dies
    omni.clear()

Errors come back as :class:`ApiError` with the HTTP status and the service's reason.
"""

from __future__ import annotations

import base64
import json
import threading
import urllib.error
import urllib.request
from pathlib import Path


class ApiError(RuntimeError):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(f"HTTP {status}: {message}")
        self.status = status
        self.message = message


class OmnisurfaceClient:
    """See the module docstring. ``token``: the bearer token (``~/.config/omnisurface/api-token``
    on the projection machine) when the service requires one."""

    def __init__(self, url: str = "http://127.0.0.1:8765", token: str | None = None, client_id: str | None = None,
                 timeout_s: float = 5.0) -> None:
        self.url = url.rstrip("/")
        self.token = token
        self.client_id = client_id
        self.timeout_s = timeout_s
        self._hb: threading.Thread | None = None
        self._hb_stop = threading.Event()

    # --- transport ---------------------------------------------------------------------------
    def request(self, method: str, path: str, body=None):
        data = json.dumps(body, allow_nan=False).encode() if body is not None else None
        req = urllib.request.Request(self.url + "/api/v1" + path, data=data, method=method)
        if data is not None:
            req.add_header("Content-Type", "application/json")
        if self.token:
            req.add_header("Authorization", f"Bearer {self.token}")
        if self.client_id:
            req.add_header("X-Client-Id", self.client_id)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as r:
                return json.loads(r.read() or b"null")
        except urllib.error.HTTPError as exc:
            try:
                msg = json.loads(exc.read()).get("error", exc.reason)
            except (ValueError, AttributeError):
                msg = str(exc.reason)
            raise ApiError(exc.code, msg) from None

    # --- commands ------------------------------------------------------------------------------
    def status(self) -> dict:
        return self.request("GET", "/status")

    def put_symbol(self, symbol_id: str, **symbol) -> dict:
        """Put or replace a symbol: ``kind`` (arrow, stop, target, outline, polygon, text,
        image), ``position_mm``, ``size_mm``, ``rotation_deg``, ``color`` (#rrggbb),
        ``text``, ``points_mm``, ``filled``, ``line_mm``, ``blink_hz``, ``ttl_s``,
        ``frame`` (plane | robot); ``image=PATH`` reads a PNG/JPEG file."""
        if "image" in symbol:
            symbol["image_base64"] = base64.b64encode(Path(symbol.pop("image")).read_bytes()).decode()
        return self.request("PUT", f"/symbols/{symbol_id}", symbol)

    def get_symbol(self, symbol_id: str) -> dict:
        return self.request("GET", f"/symbols/{symbol_id}")

    def delete_symbol(self, symbol_id: str) -> dict:
        return self.request("DELETE", f"/symbols/{symbol_id}")

    def symbols(self) -> dict:
        return self.request("GET", "/symbols")["symbols"]

    def replace_scene(self, symbols: dict) -> dict:
        """Replace every symbol at once ({id: symbol}); all or nothing."""
        return self.request("PUT", "/scene", {"symbols": symbols})

    def clear(self) -> dict:
        return self.request("DELETE", "/scene")

    def blank(self, on: bool = True) -> dict:
        return self.request("PUT", "/projector", {"blank": bool(on)})

    def unblank(self) -> dict:
        return self.blank(False)

    def show_image(self, path_or_bytes, fit: str = "contain") -> dict:
        raw = path_or_bytes if isinstance(path_or_bytes, (bytes, bytearray)) else Path(path_or_bytes).read_bytes()
        return self.request("PUT", "/image", {"image_base64": base64.b64encode(raw).decode(), "fit": fit})

    def remove_image(self) -> dict:
        return self.request("DELETE", "/image")

    def heartbeat(self, timeout_s: float | None = None) -> dict:
        return self.request("POST", "/heartbeat", {} if timeout_s is None else {"timeout_s": timeout_s})

    def start_heartbeat(self, timeout_s: float = 1.0) -> None:
        """Heartbeat every third of ``timeout_s`` on a thread; if it stops (the program
        dies, the network drops), the service removes this client's symbols."""
        if self.client_id is None:
            raise ValueError("a heartbeat needs a client_id (it names whose symbols to remove)")
        self.heartbeat(timeout_s)
        self._hb_stop.clear()

        def beat():
            while not self._hb_stop.wait(timeout_s / 3.0):
                try:
                    self.heartbeat()
                except (OSError, ApiError):
                    pass
        self._hb = threading.Thread(target=beat, name="omnisurface-heartbeat", daemon=True)
        self._hb.start()

    def stop_heartbeat(self, disable: bool = True) -> None:
        self._hb_stop.set()
        if self._hb is not None:
            self._hb.join(5.0)
            self._hb = None
        if disable:
            self.heartbeat(0)

    def robot_frame(self) -> dict:
        return self.request("GET", "/robot-frame")

    def set_robot_frame(self, T_plane_robot) -> dict:
        return self.request("PUT", "/robot-frame", {"T_plane_robot": [list(map(float, r)) for r in T_plane_robot]})

    def show_marks(self, n: int = 4) -> list:
        return self.request("POST", "/robot-frame/marks", {"n": n})["marks"]

    def register_robot_frame(self, touches: list[tuple[int, list[float]]]) -> dict:
        """``touches``: (mark number, tool tip position in the robot frame, mm)."""
        return self.request("POST", "/robot-frame/register",
                            {"touches": [{"mark": int(i), "robot_mm": list(map(float, p))} for i, p in touches]})

    async def events(self):
        """Async iterator over the WebSocket events (dicts); needs aiohttp."""
        import aiohttp

        headers = {}
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        if self.client_id:
            headers["X-Client-Id"] = self.client_id
        async with aiohttp.ClientSession() as s:
            async with s.ws_connect(self.url + "/api/v1/events", headers=headers) as ws:
                async for msg in ws:
                    if msg.type == aiohttp.WSMsgType.TEXT:
                        yield json.loads(msg.data)
