"""The ``--rig`` spec: ``sim``, ``realsense[:SERIAL]`` or ``bag:FILE``, read in one place.

Every option that names a rig is read by :meth:`RigSpec.parse`: the headless commands
(through :func:`app.rigs.open.open_rig`) and the GUI's device choice
(:meth:`app.session.DeviceChoice.parse`). It lives at the devices' level so that both
can use it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

RIG_HELP = "sim (the virtual rig), realsense[:SERIAL] (a camera) or bag:FILE (a .db3/.bag recording)"


@dataclass(frozen=True)
class RigSpec:
    kind: str                 # "sim" | "realsense" | "bag"
    serial: str | None = None
    path: Path | None = None

    @classmethod
    def parse(cls, spec: str) -> "RigSpec":
        s = str(spec).strip()
        if s == "sim":
            return cls("sim")
        if s == "realsense" or s.startswith("realsense:"):
            serial = s.partition(":")[2].strip() or None
            if s.startswith("realsense:") and not serial:
                raise ValueError("--rig realsense:SERIAL needs a serial number after the colon")
            return cls("realsense", serial=serial)
        if s.startswith("bag:"):
            p = s[4:].strip()
            if not p:
                raise ValueError("--rig bag:FILE needs a recording file after the colon")
            return cls("bag", path=Path(p))
        raise ValueError(f"unknown rig {spec!r}; use {RIG_HELP}")
