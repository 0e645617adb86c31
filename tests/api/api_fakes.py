"""A projection target without devices (the service's tests and the fuzz run), and a
running service fixture."""

import threading

import numpy as np
import pytest

from app.api.service import ApiService, ProjectionTarget
from app.warp import ContentGrid


class FakePipeline:
    """What :class:`ProjectionTarget` reads of a LivePipeline: a grid, an area size,
    frames, stats; ``set_content`` renders at once as the live worker would."""

    def __init__(self, size_mm=(300.0, 200.0), px_per_mm=2.0) -> None:
        class Area:
            pass
        self.area = Area()
        self.area.size_mm = size_mm
        self.grid = ContentGrid.for_area(size_mm, px_per_mm)
        self.cal = object()
        self.frames = 0
        self.content = None
        self.image = None
        self.connected = True
        self.lock = threading.Lock()

    def set_content(self, content) -> None:
        with self.lock:
            self.content = content
            self.image = content.render(self.grid)
            self.frames += 1

    def stats(self) -> dict:
        return {"fps": 30.0, "latency_ms": 20.0, "frames": self.frames, "connected": self.connected,
                "last_error": None if self.connected else "camera unplugged"}


class FakeGate:
    def __init__(self) -> None:
        self.blank = False

    def set_blank(self, on) -> None:
        self.blank = bool(on)


def make_service(token=None, rate=1000.0, burst=2000.0, calib_path=None, **kw):
    pipe = FakePipeline()
    target = ProjectionTarget(pipe, FakeGate(), device={"kind": "fake"}, calib_path=calib_path)
    svc = ApiService(target, token=token, rate_per_s=rate, burst=burst, **kw)
    url = svc.start("127.0.0.1", 0)
    return svc, url, pipe


@pytest.fixture
def service():
    svc, url, pipe = make_service()
    yield svc, url, pipe
    svc.stop()


def content_px(pipe, xy_mm):
    """The content pixel value at plane (x, y) mm."""
    u, v = np.round(pipe.grid.plane_to_px(np.asarray(xy_mm, float))).astype(int)
    return pipe.image[v, u]
