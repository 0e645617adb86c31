"""The live pipeline's seams (app.live.seams) hold, and cannot drift silently: both
pipelines, the outputs, the refiner and the robot API's content are what their
protocols say (``isinstance``), and each pipeline's public members are the seam's
plus a listed few of its own, with the seam's methods called the same way."""

import inspect

import numpy as np
import pytest

from app.content import GridContent
from app.devices.base import ProjectorOutput
from app.live.output import LiveOutput
from app.live.pipeline import LivePipeline
from app.live.process import ProcessPipeline
from app.live.seams import (BlankableOutput, Content, Pipeline, Refiner, RefinerSpec, ShownReporting, WarpInfo,
                            WarpReport)

#: public members a pipeline has beyond the seam (nobody outside tests and headless runs uses them
#: on "a pipeline"): a new public member goes into the seam (and then both must have it) or here
OWN = {
    # (attach_health, health: serve's bump watch; compensator, photometric: the photometric
    # correction, headless only until the child process carries a model)
    LivePipeline: {"attach_health", "compensator", "dropped", "health", "last_frame", "photometric", "pipelined",
                   "process", "step"},
    ProcessPipeline: {"wait_ready"},
}


def seam_members(proto) -> set[str]:
    names = set(getattr(proto, "__annotations__", {}))
    for klass in proto.__mro__:
        if klass is object or klass.__name__ in ("Protocol", "Generic"):
            continue
        names |= {n for n in vars(klass) if not n.startswith("_")}
        names |= {n for n in getattr(klass, "__annotations__", {}) if not n.startswith("_")}
    return names


def public_members(obj) -> set[str]:
    return {n for n in dir(obj) if not n.startswith("_")}


@pytest.fixture(scope="module")
def rig_cal():
    from app.sim import make_rig
    from app.surface.area import detect_projection_area

    rig = make_rig("wavy", 0.25)
    cal = rig.truth.calibration()
    detect_projection_area(rig.camera, rig.projector, cal)
    return rig, cal


@pytest.fixture(scope="module")
def pipelines(rig_cal):
    rig, cal = rig_cal
    out = LiveOutput(rig.projector.size)
    here = LivePipeline(rig.camera, out, cal, GridContent(spacing_mm=50.0))
    child = ProcessPipeline(rig.camera, out, cal, GridContent(spacing_mm=50.0))   # not started: no process
    return here, child


def test_both_pipelines_are_the_seam(pipelines):
    for p in pipelines:
        assert isinstance(p, Pipeline), type(p).__name__
        assert isinstance(p.warper, WarpInfo) and isinstance(p.refiner, Refiner)
        assert isinstance(p.projector, ProjectorOutput)
    assert isinstance(pipelines[1].warper, WarpReport)
    assert not isinstance(object(), Pipeline)


def test_the_pipelines_public_members_are_the_seams_and_their_listed_own(pipelines):
    seam = seam_members(Pipeline)
    assert {"start", "stop", "set_content", "set_view", "stats", "warper", "refiner", "frames"} <= seam
    for p in pipelines:
        kind = type(p)
        have = public_members(p)
        assert seam <= have, f"{kind.__name__} lacks {sorted(seam - have)}"
        extra = have - seam
        assert extra == OWN[kind], (f"{kind.__name__}'s public members beyond the seam changed: new "
                                    f"{sorted(extra - OWN[kind])}, gone {sorted(OWN[kind] - extra)} (put a new "
                                    "one in app.live.seams.Pipeline, or in OWN here if no user of a pipeline needs it)")


def test_the_seams_methods_are_called_the_same_way_on_both(pipelines):
    for name in ("start", "stop", "set_content", "set_view", "stats"):
        want = [(q.name, q.default) for q in inspect.signature(getattr(Pipeline, name)).parameters.values()]
        for p in pipelines:
            got = [(q.name, q.default) for q in inspect.signature(getattr(type(p), name)).parameters.values()]
            assert got == want, (type(p).__name__, name, got, want)


def test_the_warp_report_has_what_the_warpers_have(pipelines):
    here, child = pipelines
    seam = seam_members(WarpInfo)
    assert seam == {"method", "us", "vs", "coarse", "coarse_plane"}
    assert seam <= public_members(here.warper)
    assert public_members(child.warper) == seam | {"view"}      # nothing more: it is no warper
    assert child.warper.view == here.warper.view == here.view
    assert child.warper.method == here.warper.method


def test_the_outputs_are_projector_outputs(rig_cal):
    from app.api.service import gated_output

    rig, cal = rig_cal
    out = LiveOutput(rig.projector.size)
    gate = gated_output(rig.projector)
    for o in (out, gate):
        assert isinstance(o, BlankableOutput) and isinstance(o, ProjectorOutput)
    assert isinstance(rig.projector, ProjectorOutput) and not isinstance(rig.projector, BlankableOutput)
    # the gate keeps nothing: every frame (black while blank) goes straight on
    w, h = rig.projector.size
    seen = []
    gate = LiveOutput((w, h), sink=seen.append, keep=False)
    img = np.full((h, w, 3), 7, np.uint8)
    gate.show(img)
    assert seen[-1] is img and gate.take() is None and gate.peek()[1] is None
    gate.set_blank(True)
    gate.show(img)
    assert not seen[-1].any() and not seen[-2].any() and len(seen) == 3


def test_the_guis_outputs_are_projector_outputs(qapp):
    from app.live.output import ProjectorTee
    from ui.projector_window import ProjectorWindow

    win = ProjectorWindow(size=(64, 48))
    try:
        assert isinstance(win, ProjectorOutput)
        assert isinstance(ProjectorTee(win), ProjectorOutput)
    finally:
        win.dispose()


def test_the_refiner_seam_and_its_spec():
    from app.surface.refine import DepthRefiner

    r = DepthRefiner("default", sigma_px=5.0)
    assert isinstance(r, Refiner)
    spec = RefinerSpec.of(r)
    again = spec.build()
    assert type(again) is DepthRefiner and again.mode == "default" and again.params == r.params
    assert again is not r and RefinerSpec.default().build().params == DepthRefiner("default").params
    with pytest.raises(TypeError, match="refiner"):
        RefinerSpec.of(object())

    class NoParams:
        def refine(self, d):
            return d

        def reset(self):
            pass

    with pytest.raises(TypeError, match="refiner"):
        LivePipeline(None, None, None, None, refiner=NoParams())


def test_the_robot_apis_content_reports_its_first_showing():
    from app.api.service import SceneContent

    told = []
    c = SceneContent(np.zeros((4, 4, 3), np.uint8), 3)
    assert isinstance(c, ShownReporting) and isinstance(c, Content)
    assert not isinstance(GridContent(spacing_mm=50.0), ShownReporting)
    c.render(None)                        # nobody to tell yet
    c.on_shown = told.append
    c.mark_shown()
    c.render(None)
    assert told == [3]
