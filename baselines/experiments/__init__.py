"""Measured experiments behind choices in the baselines' presets (each documented in docs/baselines.md)."""
