"""Omnisurface's data files (symbols, calibration boards, icons), installed with the
code as package data. Every file here is found through :func:`asset_path`, the one
place that knows where the assets live (the source tree or an installed wheel)::

    from assets import asset_path
    asset_path("symbols", "arrow.json")
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path


def asset_path(*parts: str) -> Path:
    """The file or folder ``assets/PARTS...`` (it need not exist)."""
    return Path(str(files(__name__).joinpath(*parts)))
