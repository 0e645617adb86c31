"""Scripted intruders in the virtual rig: people's parts (and a box) moving through the
projector's light, with the truth of which projector pixels' rays hit them first.

An :class:`Intruder` is a few analytic shapes (:class:`Capsule`, :class:`Ellipsoid`,
:class:`Box`) in the rig's ``world`` frame (mm, z towards the devices), moved by a
script of time (seconds from the scenario's start; the rig's frame ``n`` is at
``n / fps``). :meth:`app.sim.rig.VirtualRig.set_intruders` puts a list of them into the
scene: the depth frames see them (Z with the D435's noise, or no depth at all for a
``dark`` one such as black hair; the shadows they cast towards the second imager and the
emitter lose depth too) and the colour frames see them (a flat colour under the ambient
light; the projector's light on them is not rendered). :func:`projector_truth` is the
referee: the projector pixels whose rays hit an intruder before the surface.

:func:`scenarios` are the scripted cases of ``omnisurface bench-safety`` (issue #17): an
arm sweeping at 1 and at 2 m/s, a head leaning in, a dark-haired head that gives no
depth, a hand resting (still but for a small drift, as a resting hand does) on the
surface, and a box put down that must join the surface (``joins_surface_after_s``).

This is the rig's own code (its ray casting is analytic and independent of the app's).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

# --- shapes -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Capsule:
    """All points within ``r`` of the segment ``a``-``b`` (an arm, a forearm)."""

    a: tuple
    b: tuple
    r: float

    def bound(self):
        a, b = np.asarray(self.a, float), np.asarray(self.b, float)
        return (a + b) / 2, np.linalg.norm(b - a) / 2 + self.r

    def cast(self, o, d):
        a, b = np.asarray(self.a, float), np.asarray(self.b, float)
        ab = b - a
        L = np.linalg.norm(ab)
        ax = ab / L
        oa = np.asarray(o, float) - a
        # the infinite cylinder: |(oa + t d) x ax| = r (one origin: vector products, no broadcast)
        dax = d @ ax
        dp = d - dax[:, None] * ax
        oax = oa @ ax
        op = oa - (oax[:, None] if oa.ndim == 2 else oax) * ax
        A = np.einsum("ij,ij->i", dp, dp)
        B = 2 * _rowdot(dp, op)
        C = np.sum(op * op, axis=-1) - self.r ** 2
        disc = B * B - 4 * A * C
        t = np.full(d.shape[0], np.inf)
        ok = (disc >= 0) & (A > 1e-12)
        with np.errstate(invalid="ignore", divide="ignore"):
            t_c = (-B - np.sqrt(np.maximum(disc, 0))) / (2 * np.where(A > 1e-12, A, 1.0))
            s = oax + t_c * dax                 # (oa + t d) . ax: along the segment
        hit_c = ok & (t_c > 0) & (s >= 0) & (s <= L)
        t[hit_c] = t_c[hit_c]
        for c in (a, b):                   # the end caps
            t = np.minimum(t, _sphere(o, d, c, (self.r, self.r, self.r)))
        return t


def _rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot of (N, 3) ``a`` with ``b``: one (3,) vector or (N, 3) rows."""
    return a @ b if b.ndim == 1 else np.einsum("ij,ij->i", a, b)


@dataclass(frozen=True)
class Ellipsoid:
    """An axis-aligned ellipsoid: centre ``c``, semi-axes ``radii`` (a head, a hand)."""

    c: tuple
    radii: tuple

    def bound(self):
        return np.asarray(self.c, float), float(max(self.radii))

    def cast(self, o, d):
        return _sphere(o, d, np.asarray(self.c, float), self.radii)


@dataclass(frozen=True)
class Box:
    """An axis-aligned box from ``lo`` to ``hi`` (a box put down)."""

    lo: tuple
    hi: tuple

    def bound(self):
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        return (lo + hi) / 2, np.linalg.norm(hi - lo) / 2

    def cast(self, o, d):
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(np.abs(d) > 1e-12, d, 1e-12)
            t1, t2 = (lo - o) * inv, (hi - o) * inv
        tn = np.minimum(t1, t2).max(axis=1)
        tf = np.maximum(t1, t2).min(axis=1)
        return np.where((tf >= tn) & (tn > 0), tn, np.inf)


def _sphere(o, d, c, radii):
    """First positive t of rays o + t d on the axis-aligned ellipsoid (c, radii); inf on a miss."""
    r = np.asarray(radii, float)
    oc = (np.asarray(o, float) - c) / r
    dd = d / r
    A = np.einsum("ij,ij->i", dd, dd)
    B = 2 * _rowdot(dd, oc)
    C = np.sum(oc * oc, axis=-1) - 1.0
    disc = B * B - 4 * A * C
    with np.errstate(invalid="ignore"):
        t = (-B - np.sqrt(np.maximum(disc, 0))) / (2 * A)
    return np.where((disc >= 0) & (t > 0), t, np.inf)


# --- intruders ------------------------------------------------------------------------------------


@dataclass
class Intruder:
    """Shapes moved by a script: ``shapes(t_s)`` -> the shapes at ``t_s`` seconds.
    ``dark``: gives no depth (black hair, a dark sleeve); ``color_bgr``: its colour
    (reflectance, 0-1) in the colour frames; ``person``: a person's part (a box is not)."""

    name: str
    shapes: Callable[[float], list]
    dark: bool = False
    color_bgr: tuple = (0.45, 0.55, 0.75)
    person: bool = True

    def cast(self, o, d, t_s: float) -> np.ndarray:
        """Distance along each unit ray (o: (3,), d: (N, 3)) to this intruder at ``t_s``; inf on a miss."""
        t = np.full(d.shape[0], np.inf)
        for s in self.shapes(t_s):
            t = np.minimum(t, s.cast(o, d))
        return t

    def bounds(self, t_s: float):
        return [s.bound() for s in self.shapes(t_s)]


def cast_all(intruders, o, d, t_s: float):
    """(t, index of the intruder hit, -1 where none) of rays against every intruder."""
    t = np.full(d.shape[0], np.inf)
    which = np.full(d.shape[0], -1, np.int16)
    for i, it in enumerate(intruders):
        ti = it.cast(o, d, t_s)
        nearer = ti < t
        t[nearer] = ti[nearer]
        which[nearer] = i
    return t, which


def bound_rect(bounds, T_world_cam: np.ndarray, cam, pad_px: float = 2.0):
    """The pixel rectangle (x0, y0, x1, y1) of camera ``cam`` (a :class:`~app.sim.optics.SimCamera`
    at ``T_world_cam``) that can see the bounding spheres ``bounds``; None when none can."""
    w, h = cam.size
    R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
    x0 = y0 = np.inf
    x1 = y1 = -np.inf
    for c, r in bounds:
        P = (np.asarray(c) - o) @ R            # into the camera frame
        if P[2] <= 1.0:
            return 0, 0, w, h
        if P[2] - r <= 1.0:                     # the sphere reaches the camera: all of it
            return 0, 0, w, h
        # the sphere's silhouette lies within the box of its 8 corner points' projections
        corners = P + r * np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        u, v, _ = cam.project(corners)
        x0, x1 = min(x0, u.min()), max(x1, u.max())
        y0, y1 = min(y0, v.min()), max(y1, v.max())
    if not np.isfinite(x0):
        return None
    # a margin for the lens distortion between the corners
    k = 0.15 * max(x1 - x0, y1 - y0) + pad_px
    rx0, ry0 = int(max(0, np.floor(x0 - k))), int(max(0, np.floor(y0 - k)))
    rx1, ry1 = int(min(w, np.ceil(x1 + k) + 1)), int(min(h, np.ceil(y1 + k) + 1))
    if rx1 <= rx0 or ry1 <= ry0:
        return None
    return rx0, ry0, rx1, ry1


def projector_truth(rig, t_s: float | None = None, step: int = 1) -> np.ndarray:
    """(h, w) bool over the projector's pixels (every ``step``-th pixel, the rest False
    when ``step`` > 1: ``[::step, ::step]`` of the result is the sampled grid): the
    pixels whose rays hit an intruder before the surface at ``t_s`` (default: the rig's
    current frame). The referee of the safety bench."""
    cfg = rig.config
    w, h = cfg.projector.size
    out = np.zeros((h, w), bool)
    its = rig.intruders
    if not its:
        return out
    t_s = rig.intruder_time() if t_s is None else t_s
    T = cfg.T_world_proj
    bounds = [b for it in its for b in it.bounds(t_s)]
    rect = bound_rect(bounds, T, cfg.projector)
    if rect is None:
        return out
    x0, y0, x1, y1 = rect
    x0 = -(-x0 // step) * step
    y0 = -(-y0 // step) * step
    us = np.arange(x0, x1, step, dtype=np.float64)
    vs = np.arange(y0, y1, step, dtype=np.float64)
    if us.size == 0 or vs.size == 0:
        return out
    uu, vv = np.meshgrid(us, vs)
    d = rig.projector_rays_world()[y0:y1:step, x0:x1:step].reshape(-1, 3).astype(np.float64)
    t_i, _ = cast_all(its, T[:3, 3], d, t_s)
    hit = np.isfinite(t_i)
    if np.any(hit):
        t_s_surf = rig.projector_surface_t(uu.ravel()[hit], vv.ravel()[hit], d[hit])
        first = np.zeros(hit.size, bool)
        first[np.nonzero(hit)[0]] = t_i[hit] < t_s_surf
        out[y0:y1:step, x0:x1:step] = first.reshape(uu.shape)
    return out


# --- the scenarios ------------------------------------------------------------------------------------


@dataclass
class Scenario:
    """A scripted case: intruders, how long it runs (s), and when the scene is static
    (no one there: the false-mask figure is taken then)."""

    name: str
    intruders: list
    duration_s: float
    depth_holes: bool = False
    #: a box that joins the surface: after this many seconds it is surface, not an intruder
    joins_surface_after_s: float | None = None
    meta: dict = field(default_factory=dict)


def _height(surface, x, y) -> float:
    return float(surface.h(np.array([x]), np.array([y]))[0])


def arm_sweep(speed_mps: float, z_mm: float = 170.0, span_mm: float = 700.0) -> Intruder:
    """An arm (upper arm and forearm, 45 mm radius) reaching in from the front edge
    (-y) and sweeping along +x at ``speed_mps``, from outside the light to beyond it."""
    v = 1000.0 * speed_mps
    x_start = -span_mm / 2

    def shapes(t):
        x = x_start + v * t
        hand = (x, 20.0, z_mm)
        elbow = (x - 40.0, -260.0, z_mm + 40.0)
        shoulder = (x - 80.0, -560.0, z_mm + 120.0)
        return [Capsule(elbow, hand, 40.0), Capsule(shoulder, elbow, 50.0)]

    return Intruder(f"arm_{speed_mps:g}mps", shapes)


def head_leaning(dark: bool = False, speed_mps: float = 0.5, z_mm: float = 280.0) -> Intruder:
    """A head (semi-axes 80 x 95 x 110 mm) leaning in from the -x side at ``speed_mps``,
    stopping near the middle and swaying a little; ``dark``: black hair, no depth."""
    v = 1000.0 * speed_mps
    x0, x_stop = -420.0, -40.0

    def shapes(t):
        x = min(x0 + v * t, x_stop) + 6.0 * np.sin(2 * np.pi * 0.7 * t)
        return [Ellipsoid((x, 10.0, z_mm), (80.0, 95.0, 110.0))]

    return Intruder("dark_head" if dark else "head", shapes, dark=dark,
                    color_bgr=(0.03, 0.03, 0.04) if dark else (0.45, 0.55, 0.75))


def _resting_z(surface, x, y, radii) -> float:
    """The centre height of an ellipsoid with semi-axes ``radii`` lying on the surface at
    (x, y): its lowest point on the highest surface point under it (never inside)."""
    ax, ay, az = radii
    t = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
    top = max([_height(surface, x, y)] + [_height(surface, x + f * ax * np.cos(a), y + f * ay * np.sin(a))
                                           for f in (0.5, 0.9) for a in t])
    return top + az


def hand_resting(surface, speed_mps: float = 0.5, drift_mm: float = 4.0) -> Intruder:
    """A hand (semi-axes 90 x 45 x 16 mm: 32 mm thick) slid in from the +x side along the
    surface at ``speed_mps``, lying on it (never inside it: on a wavy surface it rides the
    crests), then resting there: still but for a slow drift of ``drift_mm`` (a hand at rest
    shifts by a few mm over seconds; one truly still for the settle time would join the
    surface, see docs/safety.md)."""
    v = 1000.0 * speed_mps
    x0, x_stop, y = 420.0, 60.0, -30.0
    radii = (90.0, 45.0, 16.0)
    z_rest = _resting_z(surface, x_stop, y, radii)

    def shapes(t):
        x = max(x0 - v * t, x_stop) + drift_mm * np.sin(2 * np.pi * 0.4 * t)
        z = _resting_z(surface, x, y, radii) if x > x_stop + drift_mm else z_rest
        return [Ellipsoid((x, y, z), radii)]

    return Intruder("hand_resting", shapes)


def box_put_down(surface, down_s: float = 0.6, size_mm=(110.0, 80.0, 60.0)) -> tuple[Intruder, float]:
    """A box carried in from above the surface's -x half and set down in ``down_s``, then
    left still; returns (the intruder, the time it comes to rest, s)."""
    sx, sy, sz = size_mm
    cx, cy = -90.0, 40.0
    base = max(_height(surface, cx + dx, cy + dy) for dx in (-sx / 2, 0, sx / 2) for dy in (-sy / 2, 0, sy / 2))
    z_high = base + 220.0

    def shapes(t):
        f = min(max(t / down_s, 0.0), 1.0)
        z = z_high + (base - z_high) * f
        x = cx - 250.0 * (1.0 - f)
        return [Box((x - sx / 2, cy - sy / 2, z), (x + sx / 2, cy + sy / 2, z + sz))]

    return Intruder("box", shapes, color_bgr=(0.25, 0.45, 0.6), person=False), down_s


def delayed(it: Intruder, delay_s: float) -> Intruder:
    """``it`` starting ``delay_s`` later (nothing there before: far away, behind the devices)."""
    def shapes(t):
        if t < delay_s:
            return []
        return it.shapes(t - delay_s)

    return Intruder(it.name, shapes, dark=it.dark, color_bgr=it.color_bgr, person=it.person)


#: seconds of static scene before each intruder enters (the false-mask figure is taken there)
LEAD_S = 0.5


def scenarios(surface, settle_s: float = 3.0) -> list[Scenario]:
    """The bench's scripted cases (see the module docstring), each with ``LEAD_S`` of
    empty scene first. The hand rests for longer than ``settle_s``; the box is left
    still for ``settle_s`` and a second more."""
    box, rest_s = box_put_down(surface)
    out = [
        Scenario("arm_1mps", [delayed(arm_sweep(1.0), LEAD_S)], LEAD_S + 0.9),
        Scenario("arm_2mps", [delayed(arm_sweep(2.0), LEAD_S)], LEAD_S + 0.5),
        Scenario("head_leaning", [delayed(head_leaning(), LEAD_S)], LEAD_S + 1.3),
        Scenario("dark_head", [delayed(head_leaning(dark=True), LEAD_S)], LEAD_S + 1.3, depth_holes=True),
        Scenario("hand_resting", [delayed(hand_resting(surface), LEAD_S)], LEAD_S + 0.8 + settle_s + 0.7),
        Scenario("box_put_down", [delayed(box, LEAD_S)], LEAD_S + rest_s + settle_s + 1.0,
                 joins_surface_after_s=LEAD_S + rest_s),
    ]
    return out
