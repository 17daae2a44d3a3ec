"""Calibration: the capture protocol (what the person performs, and when)."""
