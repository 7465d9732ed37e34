"""Lung, valve and plant models, held as python-control systems."""
