"""``omnisurface serve``: the robot API with live projection, headless.

With the virtual rig (``--rig sim``) and no projector screen it runs without any
window: the rig's projector shows the frames. With a real camera the projector is a
screen, so ``--projector-screen`` runs the GUI's live panel with the API (the
``omnisurface`` launcher routes it there). Without it, a camera or a recording
(``--rig bag:FILE``, looped) runs headless too: its depth drives the live pipeline and
the API, and the projector frames (the calibration's projector size) go nowhere, or
with ``--projector-out FILE.png`` the newest one into that file every few seconds.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

LOOPBACK = ("127.0.0.1", "::1", "localhost")


def add_serve_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--calib", type=Path, required=True, metavar="FILE.json",
                   help="calibration with a projection area (from omnisurface sim calibrate, omnisurface area, "
                        "or the GUI)")
    p.add_argument("--rig", default="sim", metavar="sim|realsense[:SERIAL]|bag:FILE",
                   help="the camera (default sim, the virtual rig); a recording is played in a loop")
    p.add_argument("--surface", default="wavy", help="virtual rig surface (plane, wavy, corner, floor, boxes, .npy)")
    p.add_argument("--sim-scale", type=float, default=1.0, metavar="F", help="virtual rig resolution factor")
    from app.cli.common import add_realism_arguments, add_safety_arguments
    add_realism_arguments(p)
    p.add_argument("--projector-screen", default=None, metavar="INDEX|NAME",
                   help="show the projector frames on this screen (runs the GUI's live panel); without it "
                        "a camera or a recording runs headless, its projector frames going nowhere "
                        "(or to --projector-out)")
    p.add_argument("--projector-out", type=Path, default=None, metavar="FILE.png",
                   help="keep the newest projector frame in this PNG file (written atomically every "
                        "--projector-out-every seconds and at the end), with any rig; not with "
                        "--projector-screen")
    p.add_argument("--projector-out-every", type=float, default=1.0, metavar="S",
                   help="seconds between --projector-out writes (default 1)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --projector-out file")
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (default 127.0.0.1, loopback only)")
    p.add_argument("--port", type=int, default=8765, help="TCP port to listen on (default 8765; 0: any free one)")
    p.add_argument("--allow-remote", action="store_true",
                   help="required to listen on a non-loopback interface; a bearer token is then always required")
    p.add_argument("--auth", action="store_true", help="require the bearer token on loopback too")
    p.add_argument("--token-file", type=Path, default=None,
                   help="token file (default: ~/.config/omnisurface/api-token, created 0600)")
    p.add_argument("--rate", type=float, default=50.0, help="requests per second per client (> 0; default 50)")
    p.add_argument("--burst", type=float, default=None,
                   help="requests a client may send at once before --rate applies (> 0; default twice --rate)")
    p.add_argument("--allow-origin", action="append", default=[], metavar="URL",
                   help="a web origin (http://host:port) whose pages may use the API (repeatable); requests "
                        "with any other Origin header are refused (403), those without one are not affected")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long (default: until Ctrl-C)")
    add_safety_arguments(p)


def register(sub) -> None:
    p = sub.add_parser("serve", help="the robot API (HTTP + WebSocket) with live projection")
    add_serve_args(p)
    s = sub.add_parser("api-schema", help="print (or write) the robot API's OpenAPI document")
    s.add_argument("--out", type=Path, default=None, metavar="FILE.json", help="write it here (atomically)")
    b = sub.add_parser("api-bench", help="time the robot API on the virtual rig")
    b.add_argument("--surface", default="wavy", help="virtual rig surface (plane, wavy, corner, floor, boxes)")
    b.add_argument("--scale", type=float, default=1.0, help="virtual rig resolution factor (default 1)")
    b.add_argument("--updates", type=int, default=40, help="symbol updates timed from PUT to shown (default 40)")
    b.add_argument("--json", action="store_true", help="print one JSON object")


def run_bench(args) -> int:
    from app.bench.api import run_api_bench
    from app.cli.common import print_result
    print_result(run_api_bench(args.surface, args.scale, args.updates), args.json, width=28)
    return 0


def run_schema(args) -> int:
    import json

    from app.api.schema import openapi
    text = json.dumps(openapi(), indent=1, sort_keys=True) + "\n"
    if args.out is None:
        sys.stdout.write(text)
        return 0
    from calibration.fileio import atomic_write_bytes
    print(atomic_write_bytes(args.out, text.encode()))
    return 0


def auth_settings(host: str, allow_remote: bool, auth: bool, token_file) -> tuple[str | None, str]:
    """The token to require (None: none) and a line saying so. Raises ``ValueError``
    for a non-loopback host without ``--allow-remote``."""
    from app.api.auth import load_or_create_token

    remote = host not in LOOPBACK
    if remote and not allow_remote:
        raise ValueError(f"--host {host} listens beyond this machine: add --allow-remote (a bearer token is then "
                         "required on every request)")
    if not (remote or auth):
        return None, "no token required (loopback only)"
    token, path, created = load_or_create_token(token_file)
    return token, f"bearer token required: {'created' if created else 'read from'} {path} (mode 0600)"


def rate_settings(rate: float, burst: float | None) -> tuple[float, float]:
    """``(rate, burst)`` for the service (burst default: twice the rate). Raises
    ``ValueError`` for a rate or burst that is not a positive finite number."""
    import math

    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"--rate must be a positive number of requests per second, got {rate:g}")
    burst = 2.0 * rate if burst is None else burst
    if not (math.isfinite(burst) and burst > 0):
        raise ValueError(f"--burst must be a positive number of requests, got {burst:g}")
    return rate, burst


def check_origin(origin: str) -> str:
    """An ``--allow-origin`` value: ``http(s)://host[:port]`` with nothing after (ValueError)."""
    import re

    if not re.fullmatch(r"https?://(\[[0-9a-fA-F:.]+\]|[A-Za-z0-9.-]+)(:[0-9]{1,5})?/?", origin):
        raise ValueError(f"--allow-origin {origin!r}: give an origin as http://host:port (no path)")
    return origin


def headless_projector(rig, cal, out_png=None, every_s: float = 1.0):
    """The service's projector output: ``(projector, preview, where)``. With the virtual
    rig its projector; with a camera or a recording there is none (the calibration's
    projector size; the frames go nowhere). With ``out_png`` also a
    :class:`~app.live.output.PreviewFileSink` (``preview``, else None) that keeps the
    newest frame in that file (black at once, so that a bad path is found now:
    ``OSError``). ``where`` says where the frames go, for the start line."""
    import numpy as np

    from app.live.output import HeadlessProjector, PreviewFileSink

    if rig.projector is not None:
        size, sinks, where = tuple(rig.projector.size), [rig.projector.show], "to the virtual rig's projector"
    else:
        size, sinks = tuple(cal.projector.size), []
        where = f"nowhere (no projector screen; {size[0]}x{size[1]} px, the calibration's)"
    preview = None
    if out_png is not None:
        preview = PreviewFileSink(out_png, every_s)
        try:
            preview.write_now(np.zeros((size[1], size[0], 3), np.uint8))
        except OSError:
            preview.close()
            raise
        sinks.append(preview)
        into = f"the newest into {out_png} every {every_s:g} s"
        where = f"{where} and {into}" if rig.projector is not None else \
            f"to no screen ({size[0]}x{size[1]} px, the calibration's); {into}"
    return HeadlessProjector(size, sinks), preview, where


def stop_preview(preview) -> None:
    """Write the last frame and stop the preview's writer (after the frames stopped)."""
    if preview is not None:
        preview.close()
        if preview.error:
            print(f"omnisurface serve: warning: {preview.path}: {preview.error}", file=sys.stderr, flush=True)


def _reregister(target, calib_path, on_progress=None) -> dict:
    """POST /reregister (docs/health.md): stop Live, re-estimate the projector's pose from a
    Gray code on the surface, save it into the calibration file (atomically, a backup kept),
    and start Live again with it (the old calibration again where it fails)."""
    from app.health.monitor import HealthMonitor
    from app.health.reregister import reregister_live
    from app.live.pipeline import LivePipeline

    old = target.pipeline
    try:
        new_cal, report = reregister_live(old, calib_path, on_progress)
    except Exception:
        old.start()
        raise
    new = LivePipeline(old.source, old.projector, new_cal, old.content, safety=old.safety.config)
    new.attach_health(HealthMonitor.for_pipeline(new))
    target.pipeline = new
    new.start()
    return report


def run(args) -> int:
    from app.api.service import ApiService, ProjectionTarget, gated_output
    from app.content import SymbolScene
    from app.rigs.open import open_rig
    from app.live.pipeline import LivePipeline
    from app.live.safety import SafetyConfig
    from app.cli.common import fail
    from calibration.calfile import CalibrationFileError, load_calibration

    try:
        rate, burst = rate_settings(args.rate, args.burst)
        origins = [check_origin(o) for o in args.allow_origin]
        token, auth_line = auth_settings(args.host, args.allow_remote, args.auth, args.token_file)
        cal = load_calibration(args.calib)
    except (ValueError, PermissionError, CalibrationFileError) as exc:
        return fail(str(exc))
    if cal.projection_area is None:
        return fail(f"{args.calib} has no projection area: run the area step first (omnisurface area --calib "
                    f"{args.calib} --out FILE.json, or the GUI's Projection area step)")
    if cal.projector is None or cal.depth is None:
        return fail(f"{args.calib} has no {'projector' if cal.projector is None else 'depth camera'} model")
    if args.projector_out is not None:
        from app.io import check_writable
        try:
            check_writable([args.projector_out], args.overwrite)
            if not args.projector_out_every > 0:
                raise ValueError(f"--projector-out-every must be positive, got {args.projector_out_every:g}")
        except (FileExistsError, ValueError) as exc:
            return fail(str(exc))
    from app.rigs.match import calibration_device_warning, calibration_mismatch
    try:
        # a camera or a recording the calibration was not made with is refused there, both named
        from app.sim import rig_config
        rig = open_rig(args.rig, surface=args.surface, scale=args.sim_scale, fallback=False, loop=True,
                       need_color=False, calibration=cal,
                       sim_config=rig_config(1.0, realism=args.realism, device_seed=args.device_seed,
                                             **args.rig_config.overrides))
    except (ValueError, OSError, RuntimeError) as exc:
        return fail(str(exc))
    why = calibration_mismatch(cal, rig.source) if rig.kind == "sim" else None
    if why:
        rig.source.close()
        return fail(f"{why} (a --sim-scale mismatch?)")
    ident = getattr(rig.source, "identity", None)
    warning = calibration_device_warning(cal, ident) if ident is not None else None
    if warning:
        print(f"omnisurface serve: warning: {warning}", file=sys.stderr, flush=True)
    if rig.projector is not None and tuple(cal.projector.size) != tuple(rig.projector.size):
        rig.source.close()
        return fail(f"the calibration's projector is {cal.projector.size[0]}x{cal.projector.size[1]} px, the "
                    f"rig's {rig.projector.size[0]}x{rig.projector.size[1]} (a --sim-scale mismatch?)")
    try:
        projector, preview, where = headless_projector(rig, cal, args.projector_out, args.projector_out_every)
    except OSError as exc:
        rig.source.close()
        return fail(f"--projector-out {args.projector_out}: {exc}")
    gate = gated_output(projector)
    try:
        pipeline = LivePipeline(rig.source, gate, cal, SymbolScene(),   # black until a robot says more
                                safety=SafetyConfig(blank_after_s=args.safety_stale_ms / 1000.0))
    except (ValueError, RuntimeError) as exc:
        stop_preview(preview)
        rig.source.close()
        return fail(f"cannot start live projection: {exc}")
    device = {"kind": rig.kind, "message": rig.message}
    if ident is not None:
        device.update(ident.to_json())
    target = ProjectionTarget(pipeline, gate, device=device, calib_path=args.calib)
    from app.accuracy.uncertainty import LiveUncertainty

    target.uncertainty_map = LiveUncertainty()          # GET /uncertainty (docs/uncertainty.md)
    from app.health.monitor import HealthMonitor

    pipeline.attach_health(HealthMonitor.for_pipeline(pipeline))    # the bump watch (docs/health.md)
    target.reregister = lambda on_progress=None: _reregister(target, args.calib, on_progress)
    if warning:
        target.extra_faults.append(f"calibration: {warning}")
    service = ApiService(target, token=token, rate_per_s=rate, burst=burst, allow_origins=origins)
    pipeline.start()
    try:
        url = service.start(args.host, args.port)
    except OSError as exc:
        pipeline.stop()
        stop_preview(preview)
        rig.source.close()
        return fail(str(exc))
    print(f"omnisurface serve: {rig.message}; projector frames {where}; robot API at {url}/api/v1 ({auth_line}); "
          f"schema at {url}/api/v1/openapi.json", flush=True)
    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: done.set())
    signal.signal(signal.SIGTERM, lambda *a: done.set())
    done.wait(args.seconds)
    service.stop()
    target.pipeline.stop()          # (a re-registration replaces the pipeline)
    stop_preview(preview)
    rig.source.close()
    print("omnisurface serve: stopped", flush=True)
    return 0
