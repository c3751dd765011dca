"""The CPU a figure was measured on (results, train summaries and benchmarks record it)."""
from __future__ import annotations

import platform


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (e.g. "AMD EPYC 7B13"), else
    ``platform.processor()`` or the machine type: these VMs change hardware between sessions,
    and "x86_64" cannot tell two of them apart."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()
