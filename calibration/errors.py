"""Errors the calibration engine raises for bad input: one clear sentence, with advice."""


class CalibrationError(ValueError):
    """A calibration cannot be computed from the given input; the message says why and what to do."""
