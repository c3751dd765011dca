"""Timings and self-checks of this machine (``ogmbench bench ...``, ``ogmbench selfcheck``)."""
from __future__ import annotations

import os
import platform

from ogmbench.machine import cpu_model


def machine_summary() -> dict:
    """Where a figure was measured: CPU, core count, Python and numba versions."""
    import numba
    import numpy

    return {"cpu": cpu_model(), "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": numpy.__version__, "numba": numba.__version__,
            "numba_threads": numba.get_num_threads()}


def format_report(title: str, results: dict, indent: int = 0) -> str:
    """Aligned ``key: value`` lines of a (nested) result dict; floats to 4 significant digits."""
    lines = [title] if title else []
    pad = " " * indent
    width = max((len(k) for k in results), default=0)
    for key, value in results.items():
        if isinstance(value, dict):
            lines.append(format_report(f"{pad}  {key}:", value, indent + 2))
        else:
            text = f"{value:.4g}" if isinstance(value, float) else str(value)
            lines.append(f"{pad}  {key.ljust(width)}  {text}")
    return "\n".join(lines)
