"""Test-time optimisation: the Lightning module and data module, losses, rendering, inference."""
