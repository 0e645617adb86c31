"""The "calibration grid" content: dots on a square lattice in the correction area."""

from __future__ import annotations

import numpy as np

from app.content.render import SymbolScene

DOTS_SPACING_MM = 50.0


def dots_lattice(size_mm, spacing_mm: float = DOTS_SPACING_MM) -> np.ndarray:
    """(N, 2) plane positions of a square lattice of dots, ``spacing_mm`` apart, centred
    in the area (the "calibration grid" content)."""
    W, H = size_mm
    nx, ny = max(1, int(W // spacing_mm)), max(1, int(H // spacing_mm))
    xs = (W - (nx - 1) * spacing_mm) / 2 + spacing_mm * np.arange(nx)
    ys = (H - (ny - 1) * spacing_mm) / 2 + spacing_mm * np.arange(ny)
    xx, yy = np.meshgrid(xs, ys)
    return np.stack([xx.ravel(), yy.ravel()], axis=1)


class DotsGrid(SymbolScene):
    """The "calibration grid" content: dots on a lattice (a :class:`~app.content.SymbolScene`
    the picker tells apart from the operator's symbols)."""
