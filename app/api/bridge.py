"""The robot API inside the GUI: the same :class:`app.api.service.ApiService` as
``omnisurface serve``, over the Live page's pipeline.

* The operator's content (grid, image, clicked symbols) is the layer under the
  robot's symbols: :class:`ApiBridge` routes the Live page's content changes through
  the service (``LivePage.content_router``), which draws the robot's symbols over it
  on its own thread and hands the finished image to the pipeline.
* Blank from the API blanks the Live output (``LiveOutput.blank``); the operator's
  Blank button stays the operator's.
* Faults: the camera (from the pipeline), the projector screen going away (from the
  device controller's signal) and the calibration bump watch.
* The service runs from the app's start to its end; when Live is not running it
  answers status and refuses changes with 409 ("no live projection").
"""

from __future__ import annotations

from app.api.service import ApiService, ProjectionTarget


class GuiTarget(ProjectionTarget):
    """A :class:`ProjectionTarget` over the Live page, whose pipeline comes and goes."""

    def __init__(self, page, controller) -> None:
        super().__init__(pipeline=None, gate=None, device={})
        self.page = page
        self.controller = controller
        self._blank = False
        self.screen_lost: str | None = None

    @property
    def pipeline(self):
        return self.page.pipeline

    @pipeline.setter
    def pipeline(self, value) -> None:      # the base class sets it; the page owns it
        pass

    @property
    def device(self):
        dev = self.controller.device
        ident = getattr(getattr(dev, "source", None), "identity", None)
        return ident.to_json() if ident is not None else {}

    @device.setter
    def device(self, value) -> None:
        pass

    @property
    def calib_path(self):
        return getattr(self.page.session, "calibration_path", "") or None

    @calib_path.setter
    def calib_path(self, value) -> None:
        pass

    def set_blank(self, on: bool) -> None:
        self._blank = bool(on)
        out = self.page.output
        if out is not None:
            out.set_blank(self._blank)

    @property
    def blank(self) -> bool:
        return self._blank

    def faults(self) -> list[str]:
        out = super().faults()
        if self.screen_lost:
            out.append(f"projector screen lost: {self.screen_lost}")
        return out


class ApiBridge:
    """Starts the service for a Live page; ``stop`` at the app's end."""

    def __init__(self, page, controller, token: str | None = None, rate_per_s: float = 50.0) -> None:
        self.page = page
        self.target = GuiTarget(page, controller)
        self.service = ApiService(self.target, token=token, rate_per_s=rate_per_s, burst=2 * rate_per_s)
        page.content_router = self.route
        page.live_output_created = self._output_created
        controller.projector_lost.connect(self._lost)
        controller.projector_back.connect(self._back)
        self.url: str | None = None

    def start(self, host: str = "127.0.0.1", port: int = 8765) -> str:
        self.url = self.service.start(host, port)
        return self.url

    def route(self, content) -> None:
        """The operator's content changed (or Live started): draw the robot's symbols over it."""
        self.target.base = content
        if not self.service.refresh(wait=False):     # not waited for: the GUI goes on
            if self.page.pipeline is not None:       # no service loop: the content as it is
                self.page.pipeline.set_content(content)

    def _output_created(self, output) -> None:
        output.blank = self.target.blank

    def _lost(self, name: str) -> None:
        self.target.screen_lost = name or "the projector's screen"

    def _back(self, name: str) -> None:
        self.target.screen_lost = None

    def stop(self) -> None:
        self.service.stop()
        self.page.content_router = None
        self.page.live_output_created = None
        for sig, slot in ((self.target.controller.projector_lost, self._lost),
                          (self.target.controller.projector_back, self._back)):
            try:
                sig.disconnect(slot)
            except (RuntimeError, TypeError):
                pass
