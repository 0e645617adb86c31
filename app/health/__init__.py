"""Calibration health while live: the misregistration monitor and the quick re-registration (docs/health.md)."""
