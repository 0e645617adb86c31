"""The photometric model and compensation on a synthetic projector-camera pair: a fake
projector and a fake camera whose physics (reflectance, room light, falloff, the
projector's and the camera's gamma) the test knows and the code under test does not."""

import cv2
import numpy as np
import pytest

from app.devices.base import FrameSet
from app.photometric.model import LEVELS, capture_levels, fit_model

PW, PH = 96, 64          # projector
CW, CH = 120, 80         # camera
PROJ_GAMMA, CAM_GAMMA = 2.4, 2.2
AMBIENT, IRR, BLACK = 0.08, 0.75, 0.004
LIGHT_P99, LIGHT_MEAN = 0.008, 0.002      # measured 0.0055, 0.0013 (of the projector's white)


def _reflectance() -> np.ndarray:
    """(PH, PW, 3) BGR: a 4 x 3 grid of coloured sheets on a grey-brown table."""
    alb = np.empty((PH, PW, 3))
    alb[...] = (0.35, 0.45, 0.55)
    rng = np.random.default_rng(3)
    for i in range(4):
        for j in range(3):
            alb[6 + 19 * j:20 + 19 * j, 6 + 22 * i:24 + 22 * i] = rng.uniform(0.25, 0.9, 3)
    return alb


def _falloff() -> np.ndarray:
    v, u = np.mgrid[0:PH, 0:PW]
    r2 = ((u - PW / 2) / PW) ** 2 + ((v - PH / 2) / PH) ** 2
    return (1.0 - 0.8 * r2)[..., None]                # 0.8 at the corners


class FakeRig:
    """What the projector shows appears in the camera's next frame: radiance per projector
    pixel, resampled to the camera (bilinear), gamma-encoded, with a little noise."""

    def __init__(self, ambient: float = AMBIENT) -> None:
        self.size = (PW, PH)
        self.ambient = ambient
        self.alb = _reflectance()
        self.fall = _falloff()
        self.shown = np.zeros((PH, PW, 3), np.uint8)
        self.rng = np.random.default_rng(0)
        self.n = 0

    # ProjectorOutput
    def show(self, image) -> None:
        img = np.asarray(image)
        self.shown = img if img.ndim == 3 else np.repeat(img[..., None], 3, axis=2)

    # FrameSource
    def read(self, timeout_s: float = 1.0) -> FrameSet:
        lvl = BLACK + (1 - BLACK) * (self.shown / 255.0) ** PROJ_GAMMA
        rad = self.alb * (self.ambient + IRR * self.fall * lvl)
        cam = cv2.resize(rad.astype(np.float32), (CW, CH), interpolation=cv2.INTER_LINEAR)
        cam = np.clip(cam + self.rng.normal(0, 0.002, cam.shape), 0, 1)
        color = np.round(255.0 * cam ** (1 / CAM_GAMMA)).astype(np.uint8)
        self.n += 1
        return FrameSet(color, np.zeros((4, 4), np.uint16), 1.0, 33.3 * self.n, 33.3 * self.n, self.n, self.n)

    def close(self) -> None:
        pass


def _maps():
    """Camera pixel of each projector pixel (the resize's own geometry: known exactly here)."""
    u = (np.arange(PW) + 0.5) * CW / PW - 0.5
    v = (np.arange(PH) + 0.5) * CH / PH - 0.5
    mx, my = np.meshgrid(u.astype(np.float32), v.astype(np.float32))
    return mx, my


@pytest.fixture(scope="module")
def fitted():
    rig = FakeRig()
    caps = capture_levels(rig, rig, LEVELS, frames=2)
    model = fit_model(caps, LEVELS, _maps(), (PW, PH))
    return rig, model, model.compensator(clip_pct=2.0)


def _camera_linear(rig, frame):
    rig.show(frame)
    c = rig.read().color.astype(np.float64)
    inner = c[4:-4, 4:-4]          # away from the image edge's half-covered pixels
    return inner, (inner / 255.0) ** CAM_GAMMA


def test_photometric_model_learns_reflectance_and_projector_curve(fitted):
    rig, model, _ = fitted
    # k = projector light at full level as the camera sees it: alb * IRR * falloff * (1 - BLACK)
    # (camera-linear units; the camera's resampling blurs sheet edges: compare sheet interiors)
    want_k = rig.alb * IRR * rig.fall * (1 - BLACK)
    want_a = rig.alb * (AMBIENT + IRR * rig.fall * BLACK)
    inner = np.zeros((PH, PW), bool)
    inner[10:16, 10:20] = inner[29:35, 32:42] = inner[3:5, 3:90] = True
    rel_k = np.abs(model.k[inner] / want_k[inner] - 1)
    rel_a = np.abs(model.a[inner] / want_a[inner] - 1)
    assert rel_k.max() < 0.025         # measured 1.7 %
    assert rel_a.max() < 0.08          # measured 5.4 % (room light is a tenth of the light)
    # the projector's curve: f(L) = (L / 255) ** 2.4 (black level taken into a)
    L = np.array([20, 64, 100, 140, 180, 230])
    want_f = (L / 255.0) ** PROJ_GAMMA
    got_f = np.median(model.response, axis=0)[L]
    assert np.max(np.abs(got_f - want_f)) < 0.002          # measured 0.0009


def test_photometric_compensation_makes_grey_uniform_and_colours_as_promised(fitted):
    rig, model, comp = fitted
    grey = np.full((PH, PW, 3), 128, np.uint8)
    _, lin_before = _camera_linear(rig, grey)
    m = lin_before.mean(axis=2)
    cov_before = m.std() / m.mean()
    assert cov_before > 0.14                   # the sheets and the falloff: 0.164
    _, lin_after = _camera_linear(rig, comp.correct(grey))
    m = lin_after.mean(axis=2)
    cov_after = m.std() / m.mean()
    assert cov_after < 0.03                    # measured 0.020 (2 % of the pixels may clip)
    # a colour from mid-grey up (where the rule promises uniformity): the camera sees it where
    # the promise puts it, T_c(x) = lo_c + (hi_c - lo_c) x / 255; the white at least 2x the black
    x = np.array([140, 190, 230])
    code, _ = _camera_linear(rig, comp.correct(np.broadcast_to(x.astype(np.uint8), (PH, PW, 3)).copy()))
    want = comp.target_lo + (comp.target_hi - comp.target_lo) * x / 255.0
    med = np.median(code.reshape(-1, 3), axis=0)
    assert np.max(np.abs(med - want)) < 0.7     # measured 0.32 levels
    share = np.mean(np.all(np.abs(code - want) < 4.0, axis=2))
    assert share > 0.9                          # measured 0.948
    assert np.all(comp.target_hi >= 2.0 * comp.target_lo)
    assert 0.0 <= comp.clipped_pct < 3.0        # measured 1.8


def test_photometric_fast_tables_match_the_float_model(fitted):
    rig, model, comp = fitted
    rng = np.random.default_rng(5)
    frame = rng.integers(0, 256, (PH, PW, 3), dtype=np.uint8)
    fast = comp.correct(frame).astype(np.float64)
    ref = np.stack([comp.predict_level(frame[v, u], (u, v)) for v in range(PH) for u in range(PW)]
                   ).reshape(PH, PW, 3)
    err = np.abs(fast - ref)
    # 8-bit working values: compared as the light the projector sends (its curve is steep
    # near black, where a level is little light)
    f = (np.arange(256) / 255.0) ** PROJ_GAMMA
    light = np.abs(np.interp(fast, np.arange(256), f) - np.interp(ref, np.arange(256), f))
    assert np.percentile(light, 99) < LIGHT_P99
    assert light.mean() < LIGHT_MEAN
    # inside a crop only; the rest untouched
    out = frame.copy()
    comp.apply(out, (10, 30, 5, 20))
    assert np.array_equal(out[:5], frame[:5]) and np.array_equal(out[:, 30:], frame[:, 30:])
    assert not np.array_equal(out[5:20, 10:30], frame[5:20, 10:30])


def test_photometric_strength_backs_off_in_a_bright_room():
    """Room light 0.45 of the projector's head-on white and sheets 0.25-0.9: no grey is
    within every pixel's reach; a full correction clips a third of the area, the chosen
    strength less, and leaves the grey more uniform (both measured in the camera)."""
    rig = FakeRig(ambient=0.34)
    model = fit_model(capture_levels(rig, rig, LEVELS, frames=2), LEVELS, _maps(), (PW, PH))
    auto, full = model.compensator(), model.compensator(strength=1.0)
    assert auto.strength < 1.0                          # measured 0.7
    assert auto.clipped_pct < full.clipped_pct - 8.0    # measured 19.9 vs 32.1 %
    grey = np.full((PH, PW, 3), 128, np.uint8)
    covs = {}
    for name, comp in (("auto", auto), ("full", full), ("none", None)):
        _, lin = _camera_linear(rig, grey if comp is None else comp.correct(grey))
        m = lin.mean(axis=2)
        covs[name] = m.std() / m.mean()
    assert covs["auto"] < 0.97 * covs["full"]           # measured 0.074 vs 0.080
    assert covs["auto"] < 0.55 * covs["none"]           # measured 0.074 vs 0.153
