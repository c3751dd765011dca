"""Small, reproducible LOPR experiments (each a ``python -m`` script; results in docs/lopr.md)."""
