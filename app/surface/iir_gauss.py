"""Recursive (IIR) Gaussian smoothing whose cost does not grow with sigma.

Young & van Vliet, "Recursive implementation of the Gaussian filter", Signal
Processing 44 (1995) 139-151: a causal third-order all-pole filter run forwards
and then backwards along each axis (eqs. 9a/9b, coefficients eqs. 8c/11b).
The borders are treated as if the signal continued with its edge value
(like ``scipy.ndimage.gaussian_filter(mode="nearest")``): the forward pass
starts in the steady state of that constant, and the backward pass starts from
the exact continuation of the forward pass (Triggs & Sdika, "Boundary
conditions for Young-van Vliet recursive filtering", IEEE TSP 54 (2006)),
whose 3x3 matrix is computed numerically per sigma and cached.

Each pass is one ``scipy.signal.lfilter`` call over the whole image along one
axis, so the cost is 4 x 3 multiply-adds per pixel for any sigma.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.signal import lfilter


@lru_cache(maxsize=64)
def yvv_coefficients(sigma: float) -> tuple[float, tuple[float, float, float], np.ndarray]:
    """(B, (a1, a2, a3), M) for sigma in samples: the filter is
    ``w[n] = B x[n] + a1 w[n-1] + a2 w[n-2] + a3 w[n-3]`` (and the same backwards);
    M maps the forward pass's last three outputs (minus the edge value) to the
    backward pass's three initial outputs (minus the edge value)."""
    if not np.isfinite(sigma) or sigma < 0.5:
        raise ValueError(f"recursive Gaussian needs sigma >= 0.5 samples, got {sigma!r}")
    if sigma >= 2.5:
        q = 0.98711 * sigma - 0.96330
    else:
        q = 3.97156 - 4.14554 * np.sqrt(1.0 - 0.26891 * sigma)
    b0 = 1.57825 + 2.44413 * q + 1.4281 * q * q + 0.422205 * q ** 3
    b1 = 2.44413 * q + 2.85619 * q * q + 1.26661 * q ** 3
    b2 = -(1.4281 * q * q + 1.26661 * q ** 3)
    b3 = 0.422205 * q ** 3
    a = (b1 / b0, b2 / b0, b3 / b0)
    B = 1.0 - sum(a)
    # Triggs-Sdika: beyond the end the input is constant (deviation 0), so the forward
    # output's deviation evolves freely from its last three values; run that free
    # response out, filter it backwards from far away, read the first three outputs.
    L = int(20 * sigma) + 60
    M = np.zeros((3, 3))
    den = [1.0, -a[0], -a[1], -a[2]]
    for k in range(3):
        w = np.zeros(L + 3)
        w[2 - k] = 1.0          # w[0..2] = last three forward outputs, oldest first
        for n in range(3, L + 3):
            w[n] = a[0] * w[n - 1] + a[1] * w[n - 2] + a[2] * w[n - 3]
        ext = w[3:]             # forward output at N, N+1, ... (deviation)
        y = lfilter([B], den, ext[::-1])[::-1]
        M[:, k] = y[:3]         # backward output at N, N+1, N+2
    return float(B), a, M


def _zi(a, y1, y2, y3):
    """lfilter (direct form II transposed) state from the three previous outputs
    y[-1], y[-2], y[-3] of an all-pole filter (denominator 1, -a1, -a2, -a3)."""
    a1, a2, a3 = a
    return np.stack([a1 * y1 + a2 * y2 + a3 * y3, a2 * y1 + a3 * y2, a3 * y1], axis=-1)


def iir_gaussian_1d(x: np.ndarray, sigma: float, axis: int = -1) -> np.ndarray:
    """Recursive Gaussian along one axis of ``x`` (float32 or float64, any shape)."""
    B, a, M = yvv_coefficients(float(sigma))
    x = np.moveaxis(np.asarray(x), axis, -1)
    dt = np.float32 if x.dtype == np.float32 else np.float64
    x = x.astype(dt, copy=False)
    if x.shape[-1] == 0:
        return np.moveaxis(x.copy(), -1, axis)
    den = np.array([1.0, -a[0], -a[1], -a[2]], dt)
    num = np.array([B], dt)
    # the filter has unit gain, so G(x) = G(x - c) + c for c constant along the axis:
    # filtering deviations from each line's first sample keeps float32 precise
    # (depths of ~500 mm would otherwise lose ~0.03 mm at sigma 8)
    c = x[..., :1].copy()
    x = x - c
    x0 = x[..., 0]
    w, _ = lfilter(num, den, x, axis=-1, zi=_zi(a, x0, x0, x0).astype(dt))
    xn = x[..., -1:]
    n = x.shape[-1]
    # last three forward outputs, newest first: w[N-1], w[N-2], w[N-3] (edge-replicated if short)
    idx = [max(n - 1 - i, 0) for i in range(3)]
    d = w[..., idx] - xn
    # column k of M is the response to a unit deviation of w[N-1-k] (w[2-k] above)
    yb = d @ M.T.astype(dt) + xn          # y[N], y[N+1], y[N+2]
    rev = w[..., ::-1]
    y, _ = lfilter(num, den, rev, axis=-1, zi=_zi(a, yb[..., 0], yb[..., 1], yb[..., 2]).astype(dt))
    y = y[..., ::-1]
    y += c
    return np.moveaxis(y, -1, axis)


def iir_gaussian(img: np.ndarray, sigma: float | tuple[float, float]) -> np.ndarray:
    """Recursive Gaussian of a 2-D image (or a stack (..., h, w)) over its last two axes;
    ``sigma`` in pixels, scalar or (sigma_y, sigma_x)."""
    sy, sx = (sigma, sigma) if np.isscalar(sigma) else sigma
    out = iir_gaussian_1d(img, sx, axis=-1)
    return iir_gaussian_1d(out, sy, axis=-2)
