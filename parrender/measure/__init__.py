"""Measurement: what a run records about its frames, and how results are compared and shown."""
