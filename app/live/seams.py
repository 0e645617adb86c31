"""The live pipeline's seams, as :mod:`typing` protocols (all ``runtime_checkable``):

* :class:`Refiner`: what a pipeline needs of a depth refiner
  (:class:`app.surface.refine.DepthRefiner`); :class:`RefinerSpec` is how the same
  refiner is built again elsewhere (in :class:`app.live.process.ProcessPipeline`'s child);
* :class:`Pipeline`: what the GUI's Live page, the robot API
  (:mod:`app.api.service`, :mod:`app.api.bridge`) and the views use of a running
  pipeline; :class:`app.live.pipeline.LivePipeline` (threads of this process) and
  :class:`app.live.process.ProcessPipeline` (a child process) both are one, and
  ``tests/live/test_seams.py`` checks that their public members are the seam's plus
  a listed few of their own;
* :class:`WarpInfo`: what those users read of a pipeline's warper (the real warper
  of :mod:`app.warp`, or :class:`WarpReport`, what a child process reports of its own);
* :class:`BlankableOutput`: a :class:`~app.devices.base.ProjectorOutput` that can be
  blanked (:class:`app.live.output.LiveOutput`; the robot API blanks through it);
* :class:`Content` and :class:`ShownReporting`: what the pipeline shows, and a
  content that wants to be told when it is first shown (the robot API's);
* :class:`SafetyControl`: a pipeline's safety masking, as the Live page and the robot
  API see it (:class:`app.live.safety.SafetyGate` in the pipeline that masks,
  :class:`app.live.safety.RemoteSafety` in the parent of a child process).

The projector output itself is :class:`app.devices.base.ProjectorOutput` (the
devices' seam; ``app.devices`` does not import this module). No Qt here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np

from app.devices.base import ProjectorOutput

__all__ = ["BlankableOutput", "Content", "Pipeline", "ProjectorOutput", "Refiner", "RefinerSpec",
           "SafetyControl", "ShownReporting", "WarpInfo", "WarpReport"]


@runtime_checkable
class Refiner(Protocol):
    """A depth refiner (:class:`app.surface.refine.DepthRefiner`): ``refine`` turns a
    (h, w) depth in mm (0 = invalid) into a filled (h, w) float32 mm surface and may
    keep temporal state until ``reset``. ``mode`` and ``params`` say what it is:
    ``type(r)(r.mode, **r.params)`` builds the same refiner afresh (:class:`RefinerSpec`);
    ``params["decimate"]`` (if there) is its block grid, which the pipeline's depth
    crop is aligned to."""

    mode: str
    params: dict

    def refine(self, depth_mm: np.ndarray) -> np.ndarray: ...

    def reset(self) -> None: ...


@dataclass(frozen=True)
class RefinerSpec:
    """What a :class:`Refiner` is (its class, mode and parameters), without its state:
    it travels to a child process (it pickles), which builds the same refiner there."""

    kind: type
    mode: str
    params: dict = field(default_factory=dict)

    @classmethod
    def of(cls, refiner: Refiner) -> "RefinerSpec":
        if not isinstance(refiner, Refiner):
            raise TypeError(f"a refiner needs refine(), reset(), mode and params; got {type(refiner).__name__}")
        return cls(type(refiner), str(refiner.mode), dict(refiner.params))

    @classmethod
    def default(cls) -> "RefinerSpec":
        """The live pipeline's default: ``DepthRefiner("default")``."""
        from app.surface.refine import DepthRefiner

        return cls(DepthRefiner, "default", {})

    def build(self) -> Refiner:
        """A new refiner of this kind, mode and parameters (no temporal state)."""
        return self.kind(self.mode, **self.params)


@runtime_checkable
class Content(Protocol):
    """What a pipeline shows: ``render(grid)`` -> (h, w, 3) uint8 over the content grid."""

    def render(self, grid) -> np.ndarray: ...


@runtime_checkable
class ShownReporting(Protocol):
    """A :class:`Content` that wants to be told when a pipeline first shows it
    (:class:`app.api.service.SceneContent`): its first ``render`` calls
    ``on_shown`` (once; ``mark_shown`` does the same without rendering, for a
    pipeline that rendered a copy elsewhere). ``on_shown`` is a public callback
    whoever hands the content to a pipeline may set (None: nobody is told)."""

    on_shown: Callable[[int], None] | None

    def render(self, grid) -> np.ndarray: ...

    def mark_shown(self) -> None: ...


@runtime_checkable
class WarpInfo(Protocol):
    """What a pipeline's users read of its warper: the method, the projector
    positions of the coarse map (``us`` x ``vs``, fixed once the warp is built; None
    until then) and, for the frame made last, the coarse map (content px, ``OUTSIDE``
    where nothing) and the surface samples in the plane frame (None before the first)."""

    method: str
    us: np.ndarray | None
    vs: np.ndarray | None
    coarse: np.ndarray | None
    coarse_plane: np.ndarray | None


@dataclass
class WarpReport:
    """A :class:`WarpInfo` that is not a warper: what a pipeline in a child process
    reports back of its own warper (the grid once it is built, the maps with each
    frame shown), and the viewing model it was told (as a geometric warper's ``view``)."""

    method: str
    view: Any = None
    us: np.ndarray | None = None
    vs: np.ndarray | None = None
    coarse: np.ndarray | None = None
    coarse_plane: np.ndarray | None = None


@runtime_checkable
class BlankableOutput(ProjectorOutput, Protocol):
    """A :class:`~app.devices.base.ProjectorOutput` that can go black: while ``blank``
    every frame goes out black; ``set_blank(True)`` shows black at once."""

    blank: bool

    def set_blank(self, on: bool) -> None: ...


@runtime_checkable
class SafetyControl(Protocol):
    """A pipeline's safety masking (docs/safety.md): ``policy`` is ``mask``, ``dim``,
    ``blank`` or ``off``; ``set_policy`` changes it from the next frame (``ValueError`` for
    another); ``state()`` is ``{state: ok|masked|blanked, masked_pct, blank_ms, policy,
    why, blanks}``."""

    @property
    def policy(self) -> str: ...

    def set_policy(self, policy: str) -> None: ...

    def state(self) -> dict: ...


@runtime_checkable
class Pipeline(Protocol):
    """A running live pipeline, as the Live page, the robot API and the views use it
    (:class:`app.live.pipeline.LivePipeline`, :class:`app.live.process.ProcessPipeline`).

    Attributes:
        source, projector: the :class:`~app.devices.base.FrameSource` read and the
            :class:`~app.devices.base.ProjectorOutput` shown to (in this process).
        cal, area, grid: the calibration, the projection area, the content grid.
        refiner: the :class:`Refiner` the surface is refined with (a child process
            builds the same from its :class:`RefinerSpec`).
        warper: a :class:`WarpInfo`.
        on_disconnect: ``"freeze"`` or ``"blank"``; freeze_surface: the surface is held.
        frames: frames shown; connected: the camera (and a child process) is there;
            last_error: why not, or the last thing that went wrong (None);
            notices: what the source told of itself (a damaged recording's frames lost), newest last.
        surface_mm: the refined depth of the crop ``depth_roi`` (x0, y0, x1, y1) of
            the frame (None before the first; a child's may come back shrunk).
        last_frameset: the frame set read (and processed) last; shown_frameset: the
            one whose image was shown last; shown_coarse: the coarse map that made it.
        safety: its :class:`SafetyControl` (``stats()["safety"]`` is its ``state()``).
        e2e: its :class:`~app.live.latency.LatencyMeter`, camera frame to projector
            (``stats()["end_to_end"]``); shown_captured_s: the capture time of the frame
            being shown (read it from the projector's ``show``; None outside it: a fail-closed black has none); shown_mask: the safety mask
            that cut it (the projector on a grid of the SafetyConfig's ``cell`` px, True = cut;
            None: nothing cut), for a preview to show.
    """

    source: Any
    projector: ProjectorOutput
    cal: Any
    area: Any
    grid: Any
    refiner: Refiner
    warper: WarpInfo
    on_disconnect: str
    freeze_surface: bool
    frames: int
    connected: bool
    last_error: str | None
    notices: Any
    surface_mm: np.ndarray | None
    depth_roi: tuple[int, int, int, int] | None
    last_frameset: Any
    shown_frameset: Any
    shown_coarse: np.ndarray | None
    safety: SafetyControl
    e2e: Any
    shown_captured_s: float | None
    shown_mask: np.ndarray | None

    @property
    def content(self) -> Content: ...

    @property
    def view(self): ...

    def set_content(self, content: Content) -> None: ...

    def set_view(self, view) -> None: ...

    def start(self) -> None: ...

    def stop(self, timeout_s: float = 5.0) -> None: ...

    def stats(self) -> dict: ...
