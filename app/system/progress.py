"""What long work reports and how it is stopped: one :class:`Progress` for the core's
generators (captures, decoding, solving) and the GUI's workers alike."""

from __future__ import annotations

from dataclasses import dataclass


class Cancelled(Exception):
    """The operator cancelled a long operation."""


@dataclass(frozen=True)
class Progress:
    """``fraction`` done in [0, 1] and a message; ``done`` of ``total`` where the work counts items."""

    fraction: float
    message: str = ""
    done: int | None = None
    total: int | None = None

    @classmethod
    def count(cls, done: int, total: int, message: str = "") -> "Progress":
        """``done`` of ``total`` items (the fraction follows)."""
        return cls(done / total if total else 1.0, message, done, total)
