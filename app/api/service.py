"""The robot API service: JSON over HTTP for commands, a WebSocket for events
(aiohttp), over a :class:`ProjectionTarget` (the live pipeline).

Safety, in the order a request meets it:

0. connections: one that has not sent a whole request's headers within
   ``idle_timeout_s`` (and an idle keep-alive one) is closed; a body not received
   within ``BODY_TIMEOUT_S`` -> 408;
1. body size: more than ``LIMITS["body_bytes"]`` -> 413 (aiohttp stops reading);
1a. origin: a request (HTTP or the WebSocket) with an ``Origin`` header that is not the
   service's own (``http://127.0.0.1:PORT``, ``http://localhost:PORT``,
   ``http://[::1]:PORT``, or the host it was asked for) nor on the allow-list
   (``allow_origins``, ``serve --allow-origin``) -> 403: a web page cannot read or
   drive the service; requests without ``Origin`` (robots, curl) are not affected;
2. auth: with a token set, ``Authorization: Bearer TOKEN`` compared in constant time
   (:func:`hmac.compare_digest`); missing or wrong -> 401, nothing changes;
3. rate limit: a token bucket per client (``X-Client-Id`` header, else its address)
   -> 429 with ``Retry-After``;
3a. concurrency: a body larger than ``INLINE_BODY_BYTES`` counts as in flight from
   its first byte to its validation's end; at most ``MAX_HEAVY_PER_CLIENT`` per client
   id and ``MAX_HEAVY_PER_PEER`` per address, more -> 429 at once (``Retry-After``);
4. strict JSON (no NaN/Infinity, no duplicate keys, bounded depth and numbers) and
   the schema (:mod:`app.api.schema`) -> 400 with the path of the offending value; the
   schema's size bounds are checked first (:func:`app.api.schema.precheck`: an
   oversized body is refused after its parse, before the full check). Small bodies
   (an arrow) are checked on the loop (well under a millisecond); larger ones in a
   child process (:mod:`app.api.checker`), so that parsing them never holds this
   process's GIL (the loop, the rendering pool, an in-process live pipeline);
5. the symbols are prepared (images decoded, robot frame applied) before the scene
   changes; a scene replacement is all or nothing;
6. the scene is rendered to a content image on a worker thread and handed to the
   pipeline whole (:meth:`ProjectionTarget.set_content`): the live loop only swaps
   an image, so no request can stall it or show it half a change.

The service runs on its own thread with its own asyncio loop (:meth:`ApiService.start`),
so the GUI and the headless ``omnisurface serve`` use it the same way.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import math
import re
import threading
import time
from collections import OrderedDict

import numpy as np
from aiohttp import WSMsgType, web

from app.api.checker import BodyChecker
from app.api.robot_frame import (MAX_REGISTRATION_RMS_MM, check_rigid, fit_rigid, from_record, mark_positions,
                                 robot_frame_record)
from app.api.scene import RobotScene, decode_image
from app.api.schema import API_VERSION, ID_PATTERN, LIMITS, PREFIX, RequestError, openapi, parse_json, validate
from app.devices.base import ProjectorOutput
from app.live.output import LiveOutput
from app.live.seams import BlankableOutput, Pipeline

MAX_CLIENTS_TRACKED = 1024
MAX_WEBSOCKETS = 32
#: bodies up to this size are validated on the loop (cheap); larger ones on the validation thread
INLINE_BODY_BYTES = 2048
#: larger bodies in flight at once: per client id, per peer address (the next one: 429 at once)
MAX_HEAVY_PER_CLIENT = 2
MAX_HEAVY_PER_PEER = 8
#: seconds a request's body may take to arrive (then 408)
BODY_TIMEOUT_S = 10.0


class SceneContent:
    """A rendered scene as pipeline content (a :class:`~app.live.seams.ShownReporting`):
    ``render`` returns the image (no work on the live loop) and tells ``on_shown``
    (``on_shown(version)``, a public callback: :meth:`ProjectionTarget.set_content`
    sets it) the first time the pipeline uses it."""

    def __init__(self, image: np.ndarray, version: int, on_shown=None) -> None:
        self.image = image
        self.version = version
        #: called with ``version`` once, when a pipeline first shows this (None: nobody)
        self.on_shown = on_shown
        self._told = False

    def mark_shown(self) -> None:
        """Tell ``on_shown`` (the first time only) that a pipeline shows this now."""
        if not self._told and self.on_shown is not None:
            self._told = True
            self.on_shown(self.version)

    def render(self, grid) -> np.ndarray:
        self.mark_shown()
        return self.image


def gated_output(projector: ProjectorOutput) -> LiveOutput:
    """A projector output that can be blanked (while blank it shows black) over
    ``projector``: a :class:`~app.live.output.LiveOutput` that passes every frame to
    ``projector.show`` and keeps none (nobody takes them: the headless service)."""
    return LiveOutput(projector.size, sink=projector.show, keep=False)


class SurfaceShiftWatch:
    """Says when the calibration may have been bumped: the surface, as the calibration
    maps it into the plane frame, has moved along the normal by more than ``mm``
    over most of the correction area (median over the live warp's samples) compared
    with the first frames, for ``hold_s``. An object entering moves only part of the
    area, so the median stays; a camera knocked by a degree moves all of it. A bumped
    projector does not change the depth and is not seen here (the area step's
    cross-check finds it)."""

    def __init__(self, mm: float = 5.0, hold_s: float = 1.0, ref_frames: int = 10) -> None:
        self.mm, self.hold_s, self.ref_frames = mm, hold_s, ref_frames
        self._ref = None
        self._acc = []
        self._since = None
        self.shift_mm = 0.0

    def update(self, coarse_plane, size_mm, now: float) -> str | None:
        if coarse_plane is None:
            return None
        W, H = size_mm
        P = coarse_plane.reshape(-1, 3)
        if self._ref is not None and self._ref.shape[0] != P.shape[0]:
            self.__init__(self.mm, self.hold_s, self.ref_frames)     # another warp grid: start again
        if self._ref is None:
            self._acc.append(P[:, 2].copy())
            if len(self._acc) >= self.ref_frames:
                self._ref = np.nanmedian(np.stack(self._acc), axis=0)
                self._inside = (np.isfinite(self._ref) & (P[:, 0] >= 0) & (P[:, 0] <= W) & (P[:, 1] >= 0)
                                & (P[:, 1] <= H))
            return None
        d = np.abs(P[self._inside, 2] - self._ref[self._inside])
        d = d[np.isfinite(d)]
        self.shift_mm = float(np.median(d)) if d.size else 0.0
        if self.shift_mm <= self.mm:
            self._since = None
            return None
        self._since = now if self._since is None else self._since
        if now - self._since < self.hold_s:
            return None
        return (f"calibration may have been bumped: the surface moved {self.shift_mm:.0f} mm across most of the "
                "area since live started (re-run the projection area step, or recalibrate)")


class ProjectionTarget:
    """What the service drives: a :class:`app.live.seams.Pipeline` whose projector output
    is a :class:`~app.live.seams.BlankableOutput` (``gate``: :func:`gated_output`, or the
    Live page's :class:`~app.live.output.LiveOutput`). The GUI subclasses it for its own
    pipeline life cycle.

    Attributes:
        device: the camera's identity (JSON-ready) for the status.
        base: content drawn under the robot's symbols (None: black).
    """

    def __init__(self, pipeline: Pipeline | None = None, gate: BlankableOutput | None = None,
                 device: dict | None = None,
                 calib_path=None) -> None:
        self.pipeline = pipeline
        self.gate = gate
        self.device = dict(device or {})
        self.calib_path = calib_path
        self.base = None
        self.extra_faults: list[str] = []
        self.shown_version: int | None = None
        self.shown_since_frame: int | None = None
        self.bump_watch = SurfaceShiftWatch()
        self._bump_fault: str | None = None
        self._bump_frame = -1
        self._bump_pipeline = None

    # the pipeline's geometry (read once per call: the GUI may stop Live in between)
    @property
    def grid(self):
        p = self.pipeline
        return p.grid if p is not None else None

    @property
    def calibration(self):
        p = self.pipeline
        return p.cal if p is not None else None

    @property
    def size_mm(self):
        p = self.pipeline
        return tuple(p.area.size_mm) if p is not None else None

    def frames(self) -> int | None:
        p = self.pipeline
        return p.frames if p is not None else None

    def set_content(self, content: SceneContent) -> int | None:
        """Hand a content to the pipeline; the number of frames shown so far. Its
        ``on_shown`` is set: the pipeline's first use of it marks it shown."""
        p = self.pipeline
        if p is None:
            return None
        content.on_shown = lambda version: self._shown(p, version)
        p.set_content(content)
        return p.frames

    def _shown(self, pipeline, version: int) -> None:
        # called by the pipeline's worker right before the frame that first shows it
        self.shown_version = version
        self.shown_since_frame = pipeline.frames + 1

    def set_blank(self, on: bool) -> None:
        if self.gate is not None:
            self.gate.set_blank(on)

    @property
    def blank(self) -> bool:
        return bool(self.gate is not None and self.gate.blank)

    def stats(self) -> dict:
        p = self.pipeline
        return p.stats() if p is not None else {}

    def safety(self) -> dict:
        """The safety masking's state (docs/safety.md): ``{state: ok|masked|blanked, masked_pct,
        blank_ms, policy}``; ``state`` ``off`` (policy None) while no live projection runs."""
        gate = getattr(self.pipeline, "safety", None)     # (a pipeline without masking: "off")
        s = gate.state() if gate is not None else None
        if not s:
            return {"state": "off", "masked_pct": 0.0, "blank_ms": 0.0, "policy": None}
        return {"state": s["state"], "masked_pct": float(s["masked_pct"]), "blank_ms": float(s["blank_ms"]),
                "policy": s["policy"]}

    def health(self) -> dict:
        """The calibration health (docs/health.md): the live pipeline's
        :class:`~app.health.monitor.HealthMonitor` status, ``{"state": "off"}`` without one."""
        mon = getattr(self.pipeline, "health", None)
        return mon.status() if mon is not None else {"state": "off", "bumped": False, "shift_mm": None}

    #: the quick re-registration (docs/health.md): a callable ``(on_progress) -> report dict``
    #: that stops Live, runs :func:`app.health.reregister.run_quick_reregister`, saves and
    #: restarts Live (set by whoever owns the pipeline's life cycle: ``serve``, the GUI); None: not offered
    reregister = None

    def set_safety_policy(self, policy: str) -> None:
        """``mask``, ``dim`` or ``blank`` (``off`` never: only the operator turns masking off,
        in the app or on the command line): ``ValueError`` for another; ``RuntimeError`` when
        no live projection runs."""
        if policy not in ("mask", "dim", "blank"):
            raise ValueError(f"safety policy must be mask, dim or blank here, got {policy!r}")
        gate = getattr(self.pipeline, "safety", None)
        if gate is None:
            raise RuntimeError("no live projection with safety masking: start live first")
        gate.set_policy(policy)

    def faults(self) -> list[str]:
        out = list(self.extra_faults)
        p = self.pipeline
        if p is None:
            out.append("live projection is not running")
            self._bump_pipeline = None
        else:
            s = p.stats()
            if not s.get("connected", True):
                out.append(f"camera lost: {s.get('last_error') or 'disconnected'}")
            # the pipeline's own faults (app.live.watchdog); a lost camera is said above
            out.extend(f"live projection: {f['message']}" for f in s.get("active_faults", ())
                       if f.get("kind") != "disconnected")
            if p is not self._bump_pipeline:        # a new live run: a new reference
                self._bump_pipeline = p
                self.bump_watch = SurfaceShiftWatch()
                self._bump_fault = None
            frames = p.frames
            if frames != self._bump_frame:          # once per new frame
                self._bump_frame = frames
                self._bump_fault = self.bump_watch.update(_surface_samples(p), tuple(p.area.size_mm),
                                                          time.monotonic())
            if self._bump_fault:
                out.append(self._bump_fault)
        return out

    #: the predicted landing error map (docs/uncertainty.md): a callable ``(cal, area,
    #: surface_samples, spacing_mm) -> dict`` (:class:`app.accuracy.uncertainty.LiveUncertainty`,
    #: set by whoever builds the service: ``serve``, the GUI); None: ``GET /uncertainty`` is not offered
    uncertainty_map = None

    def uncertainty(self, spacing_mm: float = 20.0) -> dict | None:
        """The predicted 1-sigma landing error over the correction area on a grid of
        ``spacing_mm``, over the live warp's surface; None while no live projection runs.
        ``RuntimeError`` when not offered."""
        fn = self.uncertainty_map
        if fn is None:
            raise RuntimeError("the uncertainty map is not offered by this service")
        p = self.pipeline
        if p is None or getattr(p, "cal", None) is None or getattr(p, "area", None) is None:
            return None
        return fn(p.cal, p.area, _surface_samples(p), float(spacing_mm))

    def surface_point(self, xy) -> np.ndarray:
        """The surface point (plane frame, mm) under plane (x, y): the median height of
        the live warp's surface samples within 6 mm, else z = 0."""
        x, y = float(xy[0]), float(xy[1])
        P = _surface_samples(self.pipeline)
        if P is not None:
            P = P.reshape(-1, 3)
            d = np.hypot(P[:, 0] - x, P[:, 1] - y)
            near = np.isfinite(d) & (d < 6.0)
            if near.any():
                return np.array([x, y, float(np.median(P[near, 2]))])
        return np.array([x, y, 0.0])

    def save_robot_frame(self, record: dict):
        """Store the robot frame in the calibration (and its file, atomically, if any):
        the file is read again and only its ``robot_frame`` replaced, so an edit made on
        disk since it was loaded, and every field this app does not know, is kept."""
        cal = self.calibration
        if cal is None:
            return None
        cal.robot_frame = record
        if self.calib_path is None:
            return None
        from calibration.calfile import save_calibration      # a refusal is an OSError: answered 409
        return str(save_calibration(cal, self.calib_path, only=("robot_frame",)))


def _surface_samples(pipeline) -> np.ndarray | None:
    """The live warp's surface samples (plane frame) of ``pipeline``'s frame made last;
    None without a pipeline, or for a stand-in without a warper (the service's tests)."""
    warper = getattr(pipeline, "warper", None)
    return warper.coarse_plane if warper is not None else None


class _Bucket:
    __slots__ = ("tokens", "t")

    def __init__(self, burst: float, t: float) -> None:
        self.tokens = burst
        self.t = t


def _err(status: int, message: str, where: str = "", headers=None) -> web.Response:
    body = {"error": message}
    if where:
        body["where"] = where
    return web.json_response(body, status=status, headers=headers)


class ApiService:
    """See the module docstring.

    Args:
        target: the :class:`ProjectionTarget`.
        token: the bearer token required on every request (None: no auth, loopback only).
        rate_per_s, burst: each client's token bucket (both > 0: ``ValueError``).
        clock: monotonic seconds (tests pass their own).
        allow_origins: web origins (``http://host:port``) allowed besides the service's own.
        idle_timeout_s: a connection that has not sent a request's headers within this
            long (or idles that long between requests) is closed.
    """

    def __init__(self, target: ProjectionTarget, token: str | None = None, rate_per_s: float = 50.0,
                 burst: float = 100.0, clock=time.monotonic, tick_s: float = 0.02, allow_origins=(),
                 idle_timeout_s: float = 5.0) -> None:
        if not (math.isfinite(rate_per_s) and rate_per_s > 0 and math.isfinite(burst) and burst > 0):
            raise ValueError(f"the rate limit must be positive: rate {rate_per_s:g}/s, burst {burst:g}")
        if not (math.isfinite(idle_timeout_s) and idle_timeout_s > 0):
            raise ValueError(f"idle_timeout_s must be positive, got {idle_timeout_s:g}")
        self.target = target
        self.token = token
        self.rate, self.burst = float(rate_per_s), float(burst)
        self.allow_origins = {normalize_origin(o) for o in allow_origins}
        self.idle_timeout_s = float(idle_timeout_s)
        self._heavy: dict[str, int] = {}              # client id / peer -> large bodies in flight
        self.checker = BodyChecker()                  # larger bodies: parsed and validated in a child process
        self.clock = clock
        self.tick_s = tick_s
        self.scene = RobotScene(grid=target.grid)
        self.marks: np.ndarray | None = None         # (n, 3) plane frame, while registration runs
        self._buckets: OrderedDict[str, _Bucket] = OrderedDict()
        self._ws: set = set()
        self._applied = -1
        self._blink_key = ()
        self._last_status = None
        self._last_safety = None
        self._last_health = None
        self._rereg_busy = False
        self.requests = 0
        self.refused = 0
        self.render_ms: list[float] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._runner = None
        self._started = threading.Event()
        self._start_error: BaseException | None = None
        self.host = self.port = None
        self._loopback = True
        self._cal_seen = None
        self._last_render_at = 0.0

    # --- the aiohttp application ---------------------------------------------------------------
    def make_app(self) -> web.Application:
        app = web.Application(client_max_size=LIMITS["body_bytes"], middlewares=[self._guard])
        r = app.router
        P = PREFIX
        r.add_get(f"{P}/openapi.json", self.h_openapi)
        r.add_get(f"{P}/status", self.h_status)
        r.add_get(f"{P}/uncertainty", self.h_uncertainty)
        r.add_get(f"{P}/symbols", self.h_symbols)
        r.add_get(f"{P}/symbols/{{symbol_id}}", self.h_symbol_get)
        r.add_put(f"{P}/symbols/{{symbol_id}}", self.h_symbol_put)
        r.add_delete(f"{P}/symbols/{{symbol_id}}", self.h_symbol_delete)
        r.add_put(f"{P}/scene", self.h_scene_put)
        r.add_delete(f"{P}/scene", self.h_scene_delete)
        r.add_put(f"{P}/projector", self.h_projector)
        r.add_put(f"{P}/safety", self.h_safety)
        r.add_post(f"{P}/reregister", self.h_reregister)
        r.add_put(f"{P}/image", self.h_image_put)
        r.add_delete(f"{P}/image", self.h_image_delete)
        r.add_post(f"{P}/heartbeat", self.h_heartbeat)
        r.add_get(f"{P}/robot-frame", self.h_robot_get)
        r.add_put(f"{P}/robot-frame", self.h_robot_put)
        r.add_post(f"{P}/robot-frame/marks", self.h_marks)
        r.add_post(f"{P}/robot-frame/register", self.h_register)
        r.add_get(f"{P}/events", self.h_events)
        app.on_startup.append(self._on_startup)
        app.on_shutdown.append(self._on_shutdown)
        return app

    def client_id(self, request) -> str:
        """The ``X-Client-Id`` header (checked), else ``addr:`` and the peer's address."""
        cid = request.headers.get("X-Client-Id")
        if cid is None:
            return f"addr:{request.remote}"
        if not _ID_RE.fullmatch(cid):
            raise RequestError(f"X-Client-Id {cid[:80]!r}: 1-{LIMITS['id_chars']} of letters, digits, _ . : -",
                               where="X-Client-Id")
        return cid

    def _rate_ok(self, key: str, k: float = 1.0) -> float:
        """0 when allowed, else seconds until a request would be (bucket ``k`` times the size)."""
        now = self.clock()
        rate, burst = self.rate * k, self.burst * k
        b = self._buckets.get(key)
        if b is None:
            b = self._buckets[key] = _Bucket(burst, now)
            while len(self._buckets) > MAX_CLIENTS_TRACKED:
                self._buckets.popitem(last=False)
        else:
            self._buckets.move_to_end(key)
            b.tokens = min(burst, b.tokens + (now - b.t) * rate)
            b.t = now
        if b.tokens >= 1.0:
            b.tokens -= 1.0
            return 0.0
        return (1.0 - b.tokens) / rate

    @web.middleware
    async def _guard(self, request, handler):
        self.requests += 1
        try:
            if self._loopback and not _loopback_host(request.host):
                self.refused += 1             # DNS rebinding: a web page's request for another name
                return _err(403, f"request for host {request.host[:80]!r}: this service answers only to "
                                 "127.0.0.1, localhost or [::1]")
            origin = request.headers.get("Origin")
            if origin is not None and not self._origin_ok(origin, request.host):
                self.refused += 1             # a web page (any site) must not read the status or drive it
                return _err(403, f"Origin {origin[:80]!r} is not allowed (only the service's own, or one given "
                                 "with serve --allow-origin)")
            if self.token is not None and request.path != f"{PREFIX}/openapi.json":
                auth = request.headers.get("Authorization", "")
                given = auth[7:].strip() if auth[:7].lower() == "bearer " else ""
                if not hmac.compare_digest(given.encode("utf-8", "replace"), self.token.encode()):
                    self.refused += 1
                    return _err(401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"})
            raw = request.headers.get("X-Client-Id")
            cid = raw if raw is not None and _ID_RE.fullmatch(raw) else f"addr:{request.remote}"
            # a bucket per client id, and one per address four times as large (rotating ids gains nothing)
            wait = max(self._rate_ok(f"peer:{request.remote}", 4.0), self._rate_ok(cid))
            if wait > 0:
                self.refused += 1
                return _err(429, f"rate limit: {self.rate:g} requests/s (burst {self.burst:g}) per client",
                            headers={"Retry-After": str(max(1, math.ceil(wait)))})
            if raw is not None and cid != raw:
                self.client_id(request)                   # raises: says what is wrong with it
            self.scene.heartbeat(cid, self.clock())       # any request from a client keeps it alive
            return await handler(request)
        except RequestError as exc:
            self.refused += 1
            return _err(exc.status, str(exc), exc.where, headers=exc.headers)
        except web.HTTPException as exc:                  # 404, 405, 413 from aiohttp, as JSON
            if exc.status < 400:
                raise
            self.refused += 1
            keep = {k: v for k, v in exc.headers.items() if k.lower() in ("allow", "retry-after")}
            return _err(exc.status, exc.reason or exc.text or "refused", headers=keep or None)

    def _origin_ok(self, origin: str, host: str) -> bool:
        o = normalize_origin(origin)
        if o in self.allow_origins:
            return True
        own = {f"http://{h}:{self.port}" for h in ("127.0.0.1", "localhost", "[::1]")}
        if not self._loopback:            # a remote service: a page it served itself, by the name it was asked
            own.add(normalize_origin(f"http://{host}"))
        return o in own

    async def _body(self, request, schema: str):
        if request.content_type != "application/json":
            raise RequestError(f"Content-Type must be application/json, got {request.content_type!r}", status=415)
        n = request.content_length
        if n is not None and n <= INLINE_BODY_BYTES:
            raw = await self._read(request)
            value = parse_json(raw, schema)            # small: well under a millisecond, on the loop
            validate(schema, value)
            return value
        raw_id = request.headers.get("X-Client-Id")
        keys = (f"id:{raw_id if raw_id is not None and _ID_RE.fullmatch(raw_id) else 'addr:' + str(request.remote)}",
                f"peer:{request.remote}")
        for key, most in zip(keys, (MAX_HEAVY_PER_CLIENT, MAX_HEAVY_PER_PEER)):
            if self._heavy.get(key, 0) >= most:
                raise RequestError(f"at most {most} request bodies over {INLINE_BODY_BYTES} bytes in flight per "
                                   f"{'client' if key.startswith('id:') else 'address'}: wait for an answer",
                                   status=429, headers={"Retry-After": "1"})
        for key in keys:
            self._heavy[key] = self._heavy.get(key, 0) + 1
        try:
            raw = await self._read(request)
            return await self.checker.check(schema, raw)
        finally:
            for key in keys:
                left = self._heavy.get(key, 0) - 1
                if left > 0:
                    self._heavy[key] = left
                else:
                    self._heavy.pop(key, None)

    async def _read(self, request) -> bytes:
        try:
            return await asyncio.wait_for(request.read(), BODY_TIMEOUT_S)
        except web.HTTPRequestEntityTooLarge:
            raise RequestError(f"body larger than {LIMITS['body_bytes']} bytes", status=413) from None
        except asyncio.TimeoutError:
            raise RequestError(f"the body did not arrive within {BODY_TIMEOUT_S:g} s", status=408) from None

    def _sid(self, request) -> str:
        sid = request.match_info["symbol_id"]
        validate_id(sid)
        return sid

    # --- applying the scene ------------------------------------------------------------------
    def _sync_calibration(self) -> None:
        """Take the robot frame of the calibration the target runs now (the GUI's changes)."""
        cal = self.target.calibration
        if cal is not self._cal_seen:
            self._cal_seen = cal
            rec = getattr(cal, "robot_frame", None) if cal is not None else None
            try:
                self.scene.T_plane_robot = from_record(rec) if rec else None
            except ValueError:
                self.scene.T_plane_robot = None

    async def _apply(self, force: bool = False) -> int | None:
        """Render the scene (worker thread) and hand it to the target; frames shown so far."""
        self._sync_calibration()
        async with self._apply_lock:
            grid = self.target.grid
            if grid is None:
                return None
            self.scene.grid = grid
            now = self.clock()
            version, key = self.scene.version, self.scene.blink_key(now)
            if not force and version == self._applied and key == self._blink_key:
                return self.target.frames()
            if force:
                self.scene.invalidate()
            loop = asyncio.get_running_loop()
            t0 = time.perf_counter()
            img = await loop.run_in_executor(None, self.scene.render, grid, now, self.target.base)
            self._last_render_at = self.clock()
            self.render_ms.append(1000.0 * (time.perf_counter() - t0))
            while self.scene.draw_errors:
                await self._emit({"type": "fault", "fault": self.scene.draw_errors.pop(0)})
            del self.render_ms[:-200]
            self._applied, self._blink_key = version, key
            # on a held surface (camera lost) the pipeline re-warps at once: not on this loop's thread
            frame = await loop.run_in_executor(None, self.target.set_content, SceneContent(img, version))
            await self._emit({"type": "scene", "version": version, "symbols": len(self.scene)})
            return frame

    def _ack(self, version: int, frame, **extra) -> web.Response:
        return web.json_response({"ok": True, "version": version, "frame": frame, **extra})

    async def _require_live(self):
        self._sync_calibration()
        if self.target.grid is None:
            raise RequestError("no live projection: calibrate (with a projection area) and start live first",
                               status=409)

    # --- handlers ---------------------------------------------------------------------------
    async def h_openapi(self, request):
        return web.json_response(openapi())

    def status(self) -> dict:
        s = self.target.stats()
        size = self.target.size_mm
        return {
            "calibrated": self.target.calibration is not None and size is not None,
            "device": self.target.device,
            "correction_area_mm": [float(v) for v in size] if size is not None else None,
            "fps": s.get("fps"), "latency_ms": s.get("latency_ms"), "end_to_end": s.get("end_to_end"),
            "frames": int(s.get("frames") or 0),
            "blank": self.target.blank, "symbols": len(self.scene), "content_version": self.scene.version,
            "shown_version": self.target.shown_version, "shown_since_frame": self.target.shown_since_frame,
            "robot_frame": self.scene.T_plane_robot is not None, "faults": self.target.faults(),
            "safety": self.target.safety(), "api_version": API_VERSION,
            "health": self.target.health(),
        }

    async def h_status(self, request):
        return web.json_response(self.status())

    async def h_uncertainty(self, request):
        """The predicted landing error map (docs/uncertainty.md); ``?spacing_mm=`` 5 to 100 (20)."""
        raw = request.query.get("spacing_mm", "20")
        try:
            spacing = float(raw)
        except ValueError:
            spacing = float("nan")
        if not 5.0 <= spacing <= 100.0:
            raise RequestError(f"spacing_mm must be a number from 5 to 100, got {raw[:40]!r}", where="spacing_mm")
        await self._require_live()
        loop = asyncio.get_running_loop()
        try:
            out = await loop.run_in_executor(None, self.target.uncertainty, spacing)
        except (ValueError, RuntimeError) as exc:  # not offered, or a calibration without a depth model
            raise RequestError(f"no uncertainty map: {exc}", status=409) from None
        if out is None:
            raise RequestError("no live projection: calibrate (with a projection area) and start live first",
                               status=409)
        return web.json_response(out)

    async def h_symbols(self, request):
        return web.json_response({"symbols": self.scene.specs()})

    async def h_symbol_get(self, request):
        return web.json_response(self.scene.get(self._sid(request)))

    async def h_symbol_put(self, request):
        sid = self._sid(request)
        spec = await self._body(request, "Symbol")
        await self._require_live()
        loop = asyncio.get_running_loop()
        version = await loop.run_in_executor(None, self.scene.put, sid, spec, self.client_id(request), self.clock())
        return self._ack(version, await self._apply(), id=sid)

    async def h_symbol_delete(self, request):
        version = self.scene.delete(self._sid(request))
        return self._ack(version, await self._apply())

    async def h_scene_put(self, request):
        body = await self._body(request, "Scene")
        for sid in body["symbols"]:
            validate_id(sid)
        await self._require_live()
        loop = asyncio.get_running_loop()
        version = await loop.run_in_executor(None, self.scene.replace, body["symbols"], self.client_id(request),
                                             self.clock())
        return self._ack(version, await self._apply())

    async def h_scene_delete(self, request):
        version, n = self.scene.clear()
        self.marks = None
        return self._ack(version, await self._apply(), removed=n)

    async def h_projector(self, request):
        body = await self._body(request, "Projector")
        self.target.set_blank(body["blank"])
        await self._emit({"type": "status", "blank": self.target.blank})
        return self._ack(self.scene.version, self.target.frames())

    async def h_safety(self, request):
        body = await self._body(request, "Safety")     # the schema refuses "off"
        try:
            self.target.set_safety_policy(body["policy"])
        except RuntimeError as exc:
            raise RequestError(str(exc), status=409) from None
        await self._safety_events()
        return self._ack(self.scene.version, self.target.frames(), safety=self.target.safety())

    async def h_reregister(self, request):
        """The quick re-registration (docs/health.md): Live pauses for its few seconds."""
        run = getattr(self.target, "reregister", None)
        if run is None:
            raise RequestError("quick re-registration is not offered here (no live projection this service "
                               "can pause)", status=409)
        if self._rereg_busy:
            raise RequestError("a quick re-registration is already running", status=409)
        self._rereg_busy = True
        loop = asyncio.get_running_loop()
        try:
            await self._emit({"type": "health", "health": {**self.target.health(), "state": "reregistering"}})
            report = await loop.run_in_executor(None, run, None)
        except (RuntimeError, ValueError, OSError) as exc:
            raise RequestError(f"quick re-registration failed: {exc}", status=409) from None
        finally:
            self._rereg_busy = False
        await self._health_events()
        return web.json_response({"ok": True, "report": report, "health": self.target.health()})

    async def h_image_put(self, request):
        body = await self._body(request, "Image")
        await self._require_live()
        loop = asyncio.get_running_loop()
        img = await loop.run_in_executor(None, decode_image, body["image_base64"], LIMITS["image_bytes"],
                                         "image_base64")
        version = self.scene.set_image(img, body.get("fit", "contain"))
        return self._ack(version, await self._apply())

    async def h_image_delete(self, request):
        version = self.scene.set_image(None)
        return self._ack(version, await self._apply())

    async def h_heartbeat(self, request):
        body = await self._body(request, "Heartbeat")
        cid = self.client_id(request)
        self.scene.heartbeat(cid, self.clock(), body.get("timeout_s"))
        return self._ack(self.scene.version, self.target.frames(), id=cid)

    async def h_robot_get(self, request):
        cal = self.target.calibration
        rec = getattr(cal, "robot_frame", None) if cal is not None else None
        T = self.scene.T_plane_robot
        return web.json_response({"T_plane_robot": T.tolist() if T is not None else None,
                                  "rms_mm": (rec or {}).get("rms_mm")})

    async def h_robot_put(self, request):
        body = await self._body(request, "RobotFrame")
        try:
            T = check_rigid(body["T_plane_robot"])
        except ValueError as exc:
            raise RequestError(f"T_plane_robot: {exc}", status=422) from None
        saved = await self._store_robot_frame(T, None, 0)
        return self._ack(self.scene.version, self.target.frames(), **({"saved": saved} if saved else {}))

    async def _store_robot_frame(self, T, residuals, touches):
        self.scene.T_plane_robot = T
        loop = asyncio.get_running_loop()
        try:
            return await loop.run_in_executor(None, self.target.save_robot_frame,
                                              robot_frame_record(T, residuals, touches))
        except OSError as exc:
            raise RequestError(f"the robot frame is in use but could not be saved: {exc}", status=409) from None

    async def h_marks(self, request):
        body = await self._body(request, "Marks")
        await self._require_live()
        n = int(body.get("n", 4))
        xy = mark_positions(self.target.size_mm, n)
        marks = np.array([self.target.surface_point(p) for p in xy])
        specs = {}
        for i, (x, y) in enumerate(xy):
            specs[f"mark:{i}"] = {"kind": "target", "position_mm": [x, y], "size_mm": 20.0, "color": "#ffffff"}
            specs[f"mark:{i}:label"] = {"kind": "text", "text": str(i), "position_mm": [x + 18.0, y + 12.0],
                                        "size_mm": 10.0, "color": "#ffff00"}
        loop = asyncio.get_running_loop()
        version = await loop.run_in_executor(None, self.scene.put_many, specs, "marks", self.clock(), "mark:")
        self.marks = marks
        frame = await self._apply()
        return web.json_response({"ok": True, "version": version, "frame": frame,
                                  "marks": [[float(v) for v in m] for m in marks]})

    async def h_register(self, request):
        body = await self._body(request, "Registration")
        if self.marks is None:
            raise RequestError("no marks shown: POST /api/v1/robot-frame/marks first", status=409)
        touches = body["touches"]
        idx = [int(t["mark"]) for t in touches]     # JSON Schema counts 2.0 as an integer
        if len(set(idx)) != len(idx):
            raise RequestError("touches: each mark at most once", status=422)
        if max(idx) >= len(self.marks):
            raise RequestError(f"touches: mark {max(idx)} was not shown (0..{len(self.marks) - 1})", status=422)
        P_robot = np.array([t["robot_mm"] for t in touches], np.float64)
        try:
            T, res = fit_rigid(P_robot, self.marks[idx])
        except ValueError as exc:
            raise RequestError(f"touches: {exc}", status=422) from None
        rms = float(np.sqrt(np.mean(res ** 2)))
        if rms > MAX_REGISTRATION_RMS_MM:
            worst = int(np.argmax(res))
            raise RequestError(f"the touches disagree with the marks by {rms:.1f} mm rms (mark {idx[worst]}: "
                               f"{res[worst]:.1f} mm; limit {MAX_REGISTRATION_RMS_MM:g} mm): check the mark "
                               "numbers and the tool offset", status=422)
        saved = await self._store_robot_frame(T, res, len(touches))
        self.marks = None
        version = self.scene.remove_prefix("mark:")
        frame = await self._apply()
        return web.json_response({"ok": True, "version": version, "frame": frame, "T_plane_robot": T.tolist(),
                                  "rms_mm": rms, "residuals_mm": res.tolist(), "saved": saved})

    async def h_events(self, request):
        if len(self._ws) >= MAX_WEBSOCKETS:
            raise RequestError(f"at most {MAX_WEBSOCKETS} event streams", status=429)
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=4096)
        if not ws.can_prepare(request).ok:
            raise RequestError("GET /api/v1/events is a WebSocket: send an Upgrade request", status=400)
        self._ws.add(ws)                      # the slot is taken before the (awaited) handshake
        try:
            await ws.prepare(request)
            await ws.send_str(json.dumps({"type": "hello", "status": self.status()}))
            async for msg in ws:             # clients need not send; reading keeps pings answered
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            self._ws.discard(ws)
        return ws

    async def _emit(self, event: dict) -> None:
        if not self._ws:
            return
        event = {"t": time.time(), **event}
        text = json.dumps(event)
        for ws in list(self._ws):
            if not ws.prepared:
                continue
            try:                              # a client that does not read is dropped, not waited for
                await asyncio.wait_for(ws.send_str(text), 0.5)
            except (ConnectionError, RuntimeError, asyncio.TimeoutError):
                self._ws.discard(ws)
                asyncio.get_running_loop().create_task(ws.close())

    # --- background: TTL, heartbeats, blink, status changes ------------------------------------
    async def _ticker(self) -> None:
        last_status = 0.0
        while True:
            await asyncio.sleep(self.tick_s)
            try:
                now = self.clock()
                events = self.scene.tick(now)
                blink_due = (self.scene.has_blink() and self.scene.blink_key(now) != self._blink_key
                             # blinking never takes more than a third of a core: wait twice the last render
                             and now - self._last_render_at >= max(0.04, 2e-3 * (self.render_ms or [0])[-1]))
                if self.scene.version != self._applied or blink_due:
                    await self._apply()
                for ev in events:                    # after the projector stopped showing them
                    await self._emit(ev)
                await self._safety_events()          # every tick: a person in the light is news at once
                await self._health_events()
                if now - last_status >= 0.5:
                    last_status = now
                    await self._status_events()
            except asyncio.CancelledError:
                raise
            except Exception as exc:                  # never let the ticker die silently
                await self._emit({"type": "fault", "fault": f"api internal error: {exc}"})

    async def _safety_events(self) -> None:
        """A ``safety`` event when the safety state or policy changes (ok / masked / blanked)."""
        st = self.target.safety()
        key = (st["state"], st["policy"])
        if key != self._last_safety:
            self._last_safety = key
            await self._emit({"type": "safety", "safety": st})

    async def _health_events(self) -> None:
        """A ``health`` event when the calibration health's state changes (ok / bumped / ...)."""
        st = self.target.health()
        if st.get("state") != self._last_health:
            self._last_health = st.get("state")
            await self._emit({"type": "health", "health": st})

    async def _status_events(self) -> None:
        faults = self.target.faults()
        key = (tuple(faults), self.target.blank, self.status()["calibrated"])
        if key != self._last_status:
            old = set(self._last_status[0]) if self._last_status else set()
            for f in faults:
                if f not in old:
                    await self._emit({"type": "fault", "fault": f})
            self._last_status = key
            await self._emit({"type": "status", "status": self.status()})

    async def _on_startup(self, app) -> None:
        self._apply_lock = asyncio.Lock()
        self._tick_task = asyncio.get_running_loop().create_task(self._ticker())

    async def _on_shutdown(self, app) -> None:
        self._tick_task.cancel()
        await self.checker.close()
        for ws in list(self._ws):
            await ws.close()

    # --- running on a thread ---------------------------------------------------------------------
    def start(self, host: str = "127.0.0.1", port: int = 8765, timeout_s: float = 10.0) -> str:
        """Serve on a background thread; returns the base URL. Raises ``OSError`` when
        the port cannot be bound (says which)."""
        if self._thread is not None:
            raise RuntimeError("the API service is already running")
        self._started.clear()
        from app.system.memory import give_back_large_blocks

        give_back_large_blocks()   # large request bodies are given back when freed (a long-running process)
        self._loopback = host in ("127.0.0.1", "::1", "localhost")
        self._thread = threading.Thread(target=self._serve, args=(host, port), name="robot-api", daemon=True)
        self._thread.start()
        if not self._started.wait(timeout_s):
            raise TimeoutError("the API service did not start in time")
        if self._start_error is not None:
            self._thread = None
            err, self._start_error = self._start_error, None
            raise OSError(f"cannot serve the robot API on {host}:{port}: {err}") from err
        return self.url

    @property
    def url(self) -> str:
        h = self.host if ":" not in str(self.host) else f"[{self.host}]"
        return f"http://{h}:{self.port}"

    def _serve(self, host, port) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        asyncio.set_event_loop(loop)

        async def up():
            # keepalive_timeout also closes a connection that sends no (or part of a) request's headers
            self._runner = web.AppRunner(self.make_app(), access_log=None, handle_signals=False,
                                         keepalive_timeout=self.idle_timeout_s)
            await self._runner.setup()
            site = web.TCPSite(self._runner, host, port)
            await site.start()
            self.host, self.port = self._runner.addresses[0][:2]

        try:
            loop.run_until_complete(up())
        except BaseException as exc:      # noqa: BLE001 - reported to start()
            self._start_error = exc
            self._started.set()
            loop.run_until_complete(self._runner.cleanup()) if self._runner else None
            loop.close()
            return
        self._started.set()
        try:
            loop.run_forever()
        finally:
            loop.run_until_complete(self._runner.cleanup())
            loop.close()

    def call(self, coro_fn, *args, timeout_s: float = 10.0):
        """Run ``coro_fn(*args)`` on the service's loop from another thread."""
        return asyncio.run_coroutine_threadsafe(coro_fn(*args), self._loop).result(timeout_s)

    @property
    def running(self) -> bool:
        """The service's loop runs (between :meth:`start` and :meth:`stop`)."""
        loop = self._loop
        return loop is not None and loop.is_running()

    def refresh(self, wait: bool = True) -> bool:
        """Re-render and hand over the scene (e.g. the GUI's base content changed):
        waited for, or (``wait=False``) only scheduled on the service's loop, so that
        the caller (the GUI thread) goes on at once. False (nothing done) when the
        service is not running."""
        loop = self._loop
        if loop is None or not loop.is_running():
            return False
        if wait:
            self.call(self._apply, True)
        else:
            asyncio.run_coroutine_threadsafe(self._apply(True), loop)
        return True

    def stop(self, timeout_s: float = 5.0) -> None:
        if self._thread is None:
            return
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout_s)
        self._thread = None


_ID_RE = re.compile(ID_PATTERN)


def _loopback_host(host: str) -> bool:
    h = (host or "").strip().lower()
    if h.startswith("["):
        h = h[1:h.find("]")] if "]" in h else h
    else:
        h = h.rsplit(":", 1)[0] if h.count(":") == 1 else h
    return h in ("127.0.0.1", "localhost", "::1")


def normalize_origin(origin: str) -> str:
    """An origin as compared: lower case, no trailing slash, no default port (80)."""
    o = origin.strip().lower().rstrip("/")
    return o[:-3] if o.startswith("http://") and o.endswith(":80") else o


def validate_id(sid: str) -> None:
    if not _ID_RE.fullmatch(sid):
        raise RequestError(f"symbol id {sid[:80]!r}: 1-{LIMITS['id_chars']} of letters, digits, _ . : -",
                           where="symbol_id")


def rig_target(surface: str = "wavy", scale: float = 1.0, seed: int = 0):
    """A virtual rig with its true calibration and detected projection area, and a
    :class:`ProjectionTarget` over a live pipeline on it (black content, not started):
    ``(rig, area, target)``; ``target.pipeline`` is the pipeline. For tests, the
    benchmark and the docs' pictures."""
    from app.content import SymbolScene
    from app.live.pipeline import LivePipeline
    from app.sim import make_rig
    from app.surface.area import detect_projection_area

    rig = make_rig(surface, scale, seed)
    cal = rig.truth.calibration()
    area = detect_projection_area(rig.camera, rig.projector, cal)
    cal.set_projection_area(area)
    gate = gated_output(rig.projector)
    pipeline = LivePipeline(rig.camera, gate, cal, SymbolScene())
    return rig, area, ProjectionTarget(pipeline, gate, device=rig.camera.identity.to_json())

