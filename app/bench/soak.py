"""``omnisurface soak``: the live pipeline under injected faults and a hostile robot-API
client, for a bounded time, with the figures #16 asks for.

What runs (all on this machine, loopback only):

* the virtual rig's depth frames (a bank rendered once, like ``omnisurface bench``)
  served at ``fps`` by a camera stand-in, behind a
  :class:`~app.live.faults.FaultySource` (the fault injection), behind a
  :class:`~app.devices.resilient.ResilientSource` (the reconnecting wrapper a real
  camera gets by default), into the live pipeline the GUI runs
  (:class:`~app.live.process.ProcessPipeline`, a child process; ``pipeline="thread"``:
  the in-process :class:`~app.live.pipeline.LivePipeline` that ``serve`` runs);
* the robot API (:class:`~app.api.service.ApiService`) on a free loopback port over that
  pipeline, and :func:`app.bench.hostile.run_hostile` against it (oversized bodies,
  half-open connections, bad-Origin WebSockets, a connect flood) while a probe PUTs a
  plain arrow and times each answer;
* a fault every ``period_s``, in turn: driver errors (``read``), malformed frames
  (``frame``), a stall, an unplug and replug (``disconnected``), a killed child
  (``child``, process pipeline only).

The calibration is the rig's own (as in ``omnisurface bench``: a speed and reliability
run, not an accuracy one), with the projection area found by the area step.

Figures:

``faults_injected``
    faults injected;
``faults_reported``
    of those, how many the pipeline reported (``stats()["faults"]``, an entry of the
    injected kind, or the fault it shows as) within ``REPORT_LIMIT_S`` (1 s) of the
    injection; ``report_s_max`` the slowest report;
``recovered``
    of those, how many were followed, within ``RECOVER_LIMIT_S`` (5 s; a killed child
    ``RECOVER_LIMIT_CHILD_S``, 15 s) of the injection's end,
    by frames shown again with no fault active (every source here recovers: the
    replugged camera, the restarted child); ``recover_s_max`` the slowest;
``projection_fps_min``
    the lowest frames-shown rate over 5 s windows outside the faults (a window that
    overlaps an injection, from its start to its recovery plus 1 s, is left out);
    ``projection_fps_free`` the rate of the first, fault-free and client-free warm-up
    (``warmup_s``), the reference ``projection_fps_ratio`` is against;
``put_latency_ms_p99``
    the probe's arrow PUTs while the hostile mix runs (p50, max, failures beside it);
``rss_growth_mb``
    resident memory of this process and the pipeline's child together, from the end of
    the warm-up to the end.
"""

from __future__ import annotations

import os
import threading
import time

import numpy as np

#: the faults injected in turn (``child`` only with the process pipeline)
KINDS = ("read", "frame", "stall", "disconnected", "child")
#: a fault is reported within this (the issue's target)
REPORT_LIMIT_S = 1.0
#: frames flow again with no fault within this of the injection's end
RECOVER_LIMIT_S = 5.0
#: a killed child is started again (a fresh interpreter, its imports, its warp): longer
RECOVER_LIMIT_CHILD_S = 15.0
#: reads that fail (driver errors) or come malformed in one injection
FAILING_READS = 10
WINDOW_S = 5.0


def _rss_mb(pid: int | None = None) -> float:
    try:
        with open(f"/proc/{pid or 'self'}/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
    except (OSError, ValueError):
        return float("nan")


def _child_pids() -> list[int]:
    import multiprocessing as mp

    return [c.pid for c in mp.active_children() if c.name == "omnisurface-live" and c.pid]


def _total_rss_mb() -> tuple[float, float]:
    """(this process, its live pipeline children) resident MB."""
    return _rss_mb(), sum(_rss_mb(p) for p in _child_pids())


class _Shown:
    """The projector: counts frames and keeps when each was shown (nothing is displayed)."""

    def __init__(self, size) -> None:
        self.size = tuple(size)
        self.times: list[float] = []

    def show(self, image) -> None:
        self.times.append(time.monotonic())


def _matches(kind: str, entry_kind: str) -> bool:
    # a stall behind the ResilientSource is the source's own timeout report, or the watchdog's
    if kind == "stall":
        return entry_kind in ("stall", "read")
    return entry_kind == kind


def run_soak(minutes: float = 10.0, surface: str = "wavy", scale: float = 1.0, fps: float = 30.0,
             pipeline: str = "process", hostile: bool = True, period_s: float = 15.0, warmup_s: float = 10.0,
             progress=None, seed: int = 0) -> dict:
    """Run the soak (see the module docstring) and return its figures."""
    from app.api.service import ApiService, ProjectionTarget, gated_output
    from app.bench.live import BankSource
    from app.content import Symbol, SymbolScene
    from app.devices.resilient import ResilientSource
    from app.live.faults import FaultySource, kill_child
    from app.sim import make_rig
    from app.surface.area import detect_projection_area
    from app.surface.refine import DepthRefiner

    say = progress or (lambda m: None)
    if not (minutes > 0 and np.isfinite(minutes)):
        raise ValueError(f"--minutes must be a positive number, got {minutes!r}")
    if not (0 < fps <= 300):
        raise ValueError(f"--fps must be in (0, 300], got {fps!r}")
    if pipeline not in ("process", "thread"):
        raise ValueError(f"pipeline must be 'process' or 'thread', got {pipeline!r}")
    if period_s < 4.0:
        raise ValueError(f"period_s must be at least 4 s (a fault, its recovery and a gap), got {period_s!r}")
    say(f"setting up the virtual rig ({surface}, scale {scale:g}) and the projection area ...")
    rig = make_rig(surface, scale=scale, seed=seed)
    cal = rig.truth.calibration()
    area = detect_projection_area(rig.camera, rig.projector, cal, refiner=DepthRefiner(mode="default"))
    cal.set_projection_area(area)
    bank = [np.ascontiguousarray(rig.render_depth()) for _ in range(4)]
    cam = FaultySource(BankSource(cal, bank, cal.depth_unit_mm, 1.0 / fps))
    src = ResilientSource(cam.reopen, reconnect_interval_s=0.2)
    shown = _Shown(cal.projector.size)
    W, H = area.size_mm
    scene = SymbolScene([Symbol("arrow", (0.3 * W, 0.5 * H), 0.3 * W, 20, (0, 255, 0))])
    gate = gated_output(shown)
    if pipeline == "process":
        from app.live.process import ProcessPipeline

        live = ProcessPipeline(src, gate, cal, scene)
    else:
        from app.live.pipeline import LivePipeline

        live = LivePipeline(src, gate, cal, scene)
    kinds = [k for k in KINDS if pipeline == "process" or k != "child"]
    target = ProjectionTarget(live, gate)
    service = ApiService(target, rate_per_s=200.0, burst=400.0)
    total_s = 60.0 * minutes
    live.start()
    if hasattr(live, "wait_ready") and not live.wait_ready(120.0):
        why = live.stats().get("last_error")
        live.stop()
        raise RuntimeError(f"the live pipeline did not start within 120 s: {why}")
    try:
        base = service.start("127.0.0.1", 0)
    except Exception:
        live.stop()
        raise
    injections: list[dict] = []
    hostile_result: dict = {}
    rss_series: list[tuple] = []      # (s since the start, this process MB, the child MB)
    try:
        say(f"warm-up: {warmup_s:g} s without faults or clients ...")
        time.sleep(warmup_s)
        t_free0 = time.monotonic() - warmup_s / 2
        free = [t for t in shown.times if t >= t_free0]
        fps_free = (len(free) - 1) / (free[-1] - free[0]) if len(free) > 1 else float("nan")
        rss0 = _total_rss_mb()
        t_start = time.monotonic()
        end = t_start + total_s
        sampling = threading.Event()

        def sample():
            while not sampling.wait(5.0):
                rss_series.append((round(time.monotonic() - t_start, 1), *(round(v, 1) for v in _total_rss_mb())))

        threading.Thread(target=sample, name="soak-rss", daemon=True).start()
        hostile_thread = None
        if hostile:
            def mix():
                from app.bench.hostile import run_hostile

                hostile_result.update(run_hostile(base, seconds=max(5.0, end - time.monotonic())))

            hostile_thread = threading.Thread(target=mix, name="soak-hostile", daemon=True)
            hostile_thread.start()
        say(f"soaking for {minutes:g} min: a fault every {period_s:g} s ({', '.join(kinds)} in turn)"
            + (", the hostile client mix running" if hostile else "") + " ...")
        i = 0
        next_fault = t_start + period_s / 2
        while time.monotonic() < end - period_s / 2:
            time.sleep(max(0.0, next_fault - time.monotonic()))
            kind = kinds[i % len(kinds)]
            inj = {"kind": kind, "t": time.monotonic()}
            if kind == "read":
                cam.fail(FAILING_READS)                     # a burst of driver errors
            elif kind == "frame":
                cam.malformed(FAILING_READS, ("shape", "dtype", "none", "3d")[(i // len(kinds)) % 4])
            elif kind == "stall":
                cam.stall(2.0)
            elif kind == "disconnected":
                cam.unplug(2.0)
            elif kill_child() == 0:
                inj["note"] = "no child to kill"
            injections.append(inj)
            _follow(live, shown, cam, inj)
            say(f"  {kind}: reported after {_fmt(inj.get('reported_s'))} s, "
                f"recovered {_fmt(inj.get('recovered_s'))} s after its end")
            i += 1
            next_fault = inj["t"] + period_s
        time.sleep(max(0.0, end - time.monotonic()))
        if hostile_thread is not None:
            hostile_thread.join(120.0)
        rss1 = _total_rss_mb()
        sampling.set()
    finally:
        service.stop()
        live.stop()
    t_end = time.monotonic()
    return _figures(injections, shown.times, t_start, t_end, fps_free, rss0, rss1, rss_series, hostile_result, dict(
        minutes=minutes, surface=surface, scale=scale, camera_fps=fps, pipeline=pipeline, hostile=hostile,
        period_s=period_s, projector_size=list(cal.projector.size), depth_size=list(cal.depth.size)))


def _growth(rss0, rss1, series, which) -> float:
    """Resident MB at the end minus at the start (``which``: 0 this process, 1 the child,
    None both): the medians of the last three samples and of the start and the first
    two (the child's use swings by ~100 MB from frame to frame, and a restarted one
    starts small)."""
    def pick(r):
        return sum(r) if which is None else r[which]
    first = [pick(rss0)] + [pick(r[1:]) for r in series[:2]]
    last = [pick(r[1:]) for r in series[-2:]] + [pick(rss1)]
    return round(float(np.median(last) - np.median(first)), 1)


def _second_half_growth(series) -> float | None:
    """Resident MB (both processes) at the end minus at the middle of the run: a leak
    keeps growing, buffers filled once do not."""
    if len(series) < 4:
        return None
    mid = series[len(series) // 2]
    return round((series[-1][1] + series[-1][2]) - (mid[1] + mid[2]), 1)


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.2f}"


def _follow(live, shown, cam, inj: dict) -> None:
    """Wait for the injection's report and for the recovery; note both in ``inj``
    (``until``: when the injected fault itself was over: its last failing read, the end
    of the stall or unplug; a kill is over at once)."""
    t0 = inj["t"]
    kind = inj["kind"]
    seen = None
    while time.monotonic() < t0 + REPORT_LIMIT_S + 1.0:
        st = live.stats()
        hit = [e for e in st.get("faults", ()) if e.get("t", 0) >= t0 - 0.05 and _matches(kind, e.get("kind", ""))]
        if hit:
            seen = hit[0]["t"] - t0
            inj["reported_as"] = hit[0]["kind"]
            inj["message"] = hit[0].get("message", "")[:200]
            break
        time.sleep(0.02)
    inj["reported_s"] = None if seen is None else max(0.0, seen)
    while cam.pending and time.monotonic() < t0 + 30.0:
        time.sleep(0.005)
    t_until = inj["until"] = time.monotonic()
    inj["lasted_s"] = t_until - t0
    # recovered: after the injection's end, frames are shown and no fault is active
    deadline = t_until + (RECOVER_LIMIT_CHILD_S if kind == "child" else RECOVER_LIMIT_S)
    while time.monotonic() < deadline:
        now = time.monotonic()
        st = live.stats()
        fresh = [t for t in shown.times[-5:] if t > max(t_until, t0)]
        if now >= t_until and len(fresh) >= 3 and not st.get("active_faults"):
            inj["recovered_s"] = fresh[0] - t_until if fresh[0] > t_until else 0.0
            inj["recovered_at"] = fresh[-1]
            return
        time.sleep(0.02)
    inj["recovered_s"] = None
    inj["active_at_end"] = [e.get("kind") for e in live.stats().get("active_faults", ())]


def _figures(injections, times, t_start, t_end, fps_free, rss0, rss1, rss_series, hostile: dict,
             setup: dict) -> dict:
    t = np.asarray(times)
    # 5 s windows outside the faults (an injection from its start to its recovery + 1 s)
    busy = [(j["t"] - 0.1, (j.get("recovered_at") or j["until"] + RECOVER_LIMIT_CHILD_S) + 1.0) for j in injections]
    rates = []
    w0 = t_start
    while w0 + WINDOW_S <= t_end:
        w1 = w0 + WINDOW_S
        if any(a < w1 and b > w0 for a, b in busy):
            # move on to the end of the busy span that overlaps
            w0 = max(b for a, b in busy if a < w1 and b > w0)
            continue
        n = int(np.count_nonzero((t >= w0) & (t < w1)))
        rates.append(n / WINDOW_S)
        w0 = w1
    reported = [j for j in injections if j.get("reported_s") is not None and j["reported_s"] <= REPORT_LIMIT_S]
    recovered = [j for j in injections if j.get("recovered_s") is not None]
    fps_min = min(rates) if rates else None
    out = {
        "faults_injected": len(injections),
        "faults_reported": len(reported),
        "recovered": len(recovered),
        "report_s_max": max((j["reported_s"] for j in reported), default=None),
        "recover_s_max": max((j["recovered_s"] for j in recovered), default=None),
        "projection_fps_min": fps_min,
        "projection_fps_free": fps_free,
        "projection_fps_ratio": (fps_min / fps_free) if fps_min is not None and fps_free > 0 else None,
        "fps_windows": len(rates),
        "put_latency_ms_p99": hostile.get("put_latency_ms_p99"),
        "put_latency_ms_p50": hostile.get("put_latency_ms_p50"),
        "put_latency_ms_max": hostile.get("put_latency_ms_max"),
        "put_ok": hostile.get("put_ok"),
        "put_failed": hostile.get("put_failed"),
        "hostile": hostile.get("hostile"),
        "rss_start_mb": sum(rss0),
        "rss_end_mb": sum(rss1),
        "rss_growth_mb": _growth(rss0, rss1, rss_series, None),
        "rss_growth_parent_mb": _growth(rss0, rss1, rss_series, 0),
        "rss_growth_child_mb": _growth(rss0, rss1, rss_series, 1),
        "rss_growth_second_half_mb": _second_half_growth(rss_series),
        "rss_series": rss_series,
        "by_kind": {},
        "injections": [{k: (round(v, 3) if isinstance(v, float) else v) for k, v in j.items()
                        if k not in ("t", "until", "recovered_at")} for j in injections],
        "setup": setup,
    }
    for j in injections:
        b = out["by_kind"].setdefault(j["kind"], {"injected": 0, "reported": 0, "recovered": 0})
        b["injected"] += 1
        b["reported"] += int(j in reported)
        b["recovered"] += int(j in recovered)
    return out
