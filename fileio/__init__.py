"""Deterministic, atomic file writing (the bottom layer: imports nothing of the project)."""
