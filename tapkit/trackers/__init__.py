"""Trackers that need no test-time optimisation (direct methods)."""
