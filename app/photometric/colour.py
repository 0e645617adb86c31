"""Colour science for the photometric measurement: sRGB (8-bit, BGR order as OpenCV
keeps images) to CIE L*a*b* (D65), and the CIEDE2000 colour difference.

CIEDE2000 follows G. Sharma, W. Wu and E. N. Dalal, "The CIEDE2000 color-difference
formula: implementation notes, supplementary test data, and mathematical
observations", Color Research & Application 30(1), 2005: equations (1)-(22) there,
with its notes on the hue angle where a chroma is zero (h' = 0), the mean hue where
the hues lie more than 180 degrees apart, and kL = kC = kH = 1.
"""

from __future__ import annotations

import numpy as np

# sRGB (IEC 61966-2-1) primaries, D65 white: linear RGB -> XYZ
_M_RGB_XYZ = np.array([[0.4124564, 0.3575761, 0.1804375],
                       [0.2126729, 0.7151522, 0.0721750],
                       [0.0193339, 0.1191920, 0.9503041]])
_WHITE_D65 = _M_RGB_XYZ.sum(axis=1)


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    """sRGB values in [0, 1] to linear light (the standard's piecewise curve)."""
    v = np.asarray(v, np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def bgr8_to_lab(bgr: np.ndarray) -> np.ndarray:
    """(..., 3) sRGB in BGR order, 0..255 (uint8 or float, clipped to that range) to
    CIE L*a*b* (..., 3) under D65."""
    c = np.clip(np.asarray(bgr, np.float64), 0.0, 255.0) / 255.0
    rgb = srgb_to_linear(c[..., ::-1])
    xyz = rgb @ _M_RGB_XYZ.T / _WHITE_D65
    eps, kappa = 216.0 / 24389.0, 24389.0 / 27.0
    f = np.where(xyz > eps, np.cbrt(xyz), (kappa * xyz + 16.0) / 116.0)
    L = 116.0 * f[..., 1] - 16.0
    a = 500.0 * (f[..., 0] - f[..., 1])
    b = 200.0 * (f[..., 1] - f[..., 2])
    return np.stack([L, a, b], axis=-1)


def delta_e2000(lab1: np.ndarray, lab2: np.ndarray, kL: float = 1.0, kC: float = 1.0, kH: float = 1.0
                ) -> np.ndarray:
    """CIEDE2000 difference of (..., 3) L*a*b* arrays (broadcast), Sharma et al. 2005."""
    lab1 = np.asarray(lab1, np.float64)
    lab2 = np.asarray(lab2, np.float64)
    L1, a1, b1 = lab1[..., 0], lab1[..., 1], lab1[..., 2]
    L2, a2, b2 = lab2[..., 0], lab2[..., 1], lab2[..., 2]
    # (2)-(6): a' from the mean chroma
    C1, C2 = np.hypot(a1, b1), np.hypot(a2, b2)
    Cm7 = ((C1 + C2) / 2.0) ** 7
    G = 0.5 * (1.0 - np.sqrt(Cm7 / (Cm7 + 25.0 ** 7)))
    a1p, a2p = (1.0 + G) * a1, (1.0 + G) * a2
    C1p, C2p = np.hypot(a1p, b1), np.hypot(a2p, b2)
    # (7): h' in degrees, 0 where a' = b' = 0
    h1p = np.where((a1p == 0) & (b1 == 0), 0.0, np.degrees(np.arctan2(b1, a1p)) % 360.0)
    h2p = np.where((a2p == 0) & (b2 == 0), 0.0, np.degrees(np.arctan2(b2, a2p)) % 360.0)
    # (8)-(10)
    dLp = L2 - L1
    dCp = C2p - C1p
    zero = (C1p * C2p) == 0
    dh = h2p - h1p
    dhp = np.where(zero, 0.0, np.where(dh > 180.0, dh - 360.0, np.where(dh < -180.0, dh + 360.0, dh)))
    dHp = 2.0 * np.sqrt(C1p * C2p) * np.sin(np.radians(dhp) / 2.0)
    # (12)-(14): means; the mean hue with the 180-degree rule, the sum where a chroma is zero
    Lpm = (L1 + L2) / 2.0
    Cpm = (C1p + C2p) / 2.0
    hsum = h1p + h2p
    far = np.abs(h1p - h2p) > 180.0
    hpm = np.where(zero, hsum, np.where(far, np.where(hsum < 360.0, (hsum + 360.0) / 2.0, (hsum - 360.0) / 2.0),
                                        hsum / 2.0))
    # (15)-(22)
    T = (1.0 - 0.17 * np.cos(np.radians(hpm - 30.0)) + 0.24 * np.cos(np.radians(2.0 * hpm))
         + 0.32 * np.cos(np.radians(3.0 * hpm + 6.0)) - 0.20 * np.cos(np.radians(4.0 * hpm - 63.0)))
    dtheta = 30.0 * np.exp(-(((hpm - 275.0) / 25.0) ** 2))
    Cpm7 = Cpm ** 7
    RC = 2.0 * np.sqrt(Cpm7 / (Cpm7 + 25.0 ** 7))
    SL = 1.0 + 0.015 * (Lpm - 50.0) ** 2 / np.sqrt(20.0 + (Lpm - 50.0) ** 2)
    SC = 1.0 + 0.045 * Cpm
    SH = 1.0 + 0.015 * Cpm * T
    RT = -np.sin(np.radians(2.0 * dtheta)) * RC
    tl, tc, th = dLp / (kL * SL), dCp / (kC * SC), dHp / (kH * SH)
    return np.sqrt(tl * tl + tc * tc + th * th + RT * tc * th)
