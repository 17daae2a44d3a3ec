"""Calibration: scan aggregation and the user's own rig."""
