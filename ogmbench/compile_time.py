"""Numba compile time of a process: how much of a run was one-time compilation.

Every kernel of ogmbench is ``@njit(cache=True)``: the first run after an install compiles each
specialisation (a kernel for one tuple of argument types) and writes it to numba's on-disk cache
(``NUMBA_CACHE_DIR``, else ``__pycache__`` beside the source); later runs load it from there.
:func:`record_compiles` measures the compiling part in the calling process::

    with record_compiles() as compiles:
        build_store(...)
    compiles.seconds, compiles.specialisations     # 0.0 and 0 on a warm cache

It listens to numba's ``numba:compile`` event (:mod:`numba.core.event`), which
``Dispatcher.compile`` raises only when the specialisation was neither compiled in this process
nor found in the on-disk cache, around the compiler proper (typing, lowering, LLVM). Compiles
nest (typing a kernel compiles the kernels it calls, each with its own event): ``seconds`` counts
only the outermost ones, so nothing is counted twice; ``specialisations`` counts every
(dispatcher, signature) compiled, nested ones included (numba's own ``@overload``
implementations that a kernel needs, e.g. the array allocator, are dispatchers too, compiled
once per process inside the first kernel that needs them). Numba holds one global compiler lock
around every compile, so the events of one process never interleave between threads.

Not counted: loading a specialisation from the cache (no compile happens), writing it to the
cache afterwards (``save_overload``, outside the event), and the ``numba.vectorize`` ufuncs of
:mod:`ogmbench.libm`, which numba compiles when each is first used without raising the event
(about 0.3 s for all five, once, when the cache is cold).

Work done in other processes (worker pools, Ray tasks) is measured there and sent back as a
:class:`CompileStats`, whose ``process`` names the process that measured it;
:func:`total_over_processes` adds them to the parent's figure, skipping the parent's own reports
(work run in-process is already inside the parent's recording).
"""
from __future__ import annotations

import os
import socket
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Iterable, Iterator


def this_process() -> str:
    """``host:pid`` of the calling process (a fork gets a new pid, a Ray worker on another
    machine another host)."""
    return f"{socket.gethostname()}:{os.getpid()}"


@dataclass
class FunctionCompiles:
    """One dispatcher's compiles: ``seconds`` is its own time (its nested callees' compiles
    subtracted), ``signatures`` the argument types of each specialisation, ``within`` the
    dispatcher whose compile needed each one ("" for an outermost compile)."""

    name: str
    specialisations: int = 0
    seconds: float = 0.0
    signatures: list = field(default_factory=list)
    within: list = field(default_factory=list)


@dataclass
class CompileStats:
    """Numba compiles in one process, or a sum over processes.

    :param seconds: wall seconds inside the outermost compiles (``time.perf_counter``).
    :param cpu_seconds: CPU seconds of the compiling thread in them (``time.thread_time``): the
        same on an idle machine, less when other processes share the cores.
    :param specialisations: (dispatcher, signature) pairs compiled, nested ones included.
    :param process: ``host:pid`` that measured it ("" for a sum over processes).
    :param functions: per dispatcher (``module.qualname``), filled only with ``detail=True``.
    """

    seconds: float = 0.0
    cpu_seconds: float = 0.0
    specialisations: int = 0
    process: str = ""
    functions: dict = field(default_factory=dict)

    def add(self, other: "CompileStats") -> None:
        """Add ``other``'s figures (and per-dispatcher detail) to these."""
        self.seconds += other.seconds
        self.cpu_seconds += other.cpu_seconds
        self.specialisations += other.specialisations
        for name, f in other.functions.items():
            mine = self.functions.setdefault(name, FunctionCompiles(name))
            mine.specialisations += f.specialisations
            mine.seconds += f.seconds
            mine.signatures.extend(f.signatures)
            mine.within.extend(f.within)

    def top(self, n: int = 20) -> list[FunctionCompiles]:
        """The ``n`` dispatchers with the most own compile seconds (needs ``detail=True``)."""
        return sorted(self.functions.values(), key=lambda f: -f.seconds)[:n]


def _listener_class():
    """The numba listener type, made on first use (``import ogmbench`` stays free of numba)."""
    global _Listener
    if _Listener is not None:
        return _Listener
    from numba.core import event

    class _CompileListener(event.Listener):
        def __init__(self, stats: CompileStats, detail: bool):
            self.stats, self.detail = stats, detail
            # one frame per open compile: [wall start, cpu start, wall seconds of nested
            # compiles, dispatcher name (with detail)]
            self.stack: list[list] = []

        def on_start(self, ev):
            name = _dispatcher_name(ev.data) if self.detail else ""
            self.stack.append([time.perf_counter(), time.thread_time(), 0.0, name])

        def on_end(self, ev):
            if not self.stack:   # installed half-way through a compile: nothing to pair
                return
            wall0, cpu0, nested, name = self.stack.pop()
            wall = time.perf_counter() - wall0
            self.stats.specialisations += 1
            if self.stack:
                self.stack[-1][2] += wall
            else:
                self.stats.seconds += wall
                self.stats.cpu_seconds += time.thread_time() - cpu0
            if self.detail:
                f = self.stats.functions.setdefault(name, FunctionCompiles(name))
                f.specialisations += 1
                f.seconds += wall - nested
                f.signatures.append(", ".join(str(a) for a in (ev.data or {}).get("args", ())))
                f.within.append(self.stack[-1][3] if self.stack else "")

    _Listener = _CompileListener
    return _Listener


_Listener = None


def _dispatcher_name(data) -> str:
    """``module.qualname`` of the function a ``numba:compile`` event compiles."""
    dispatcher = (data or {}).get("dispatcher")
    py_func = getattr(dispatcher, "py_func", None)
    if py_func is None:
        return str(dispatcher)
    return f"{py_func.__module__}.{py_func.__qualname__}"


@contextmanager
def record_compiles(detail: bool = False) -> Iterator[CompileStats]:
    """Measure numba's compiles in this process while the block runs.

    Yields a :class:`CompileStats` that fills as compiles end (final once the block exits): 0 s
    and 0 specialisations when every kernel the block calls was already compiled in this
    process or came from numba's on-disk cache. Recordings may nest; each counts on its own.

    :param detail: also keep per-dispatcher figures (``stats.functions``, ``stats.top()``).
    """
    from numba.core import event

    stats = CompileStats(process=this_process())
    listener = _listener_class()(stats, detail)
    with event.install_listener("numba:compile", listener):
        yield stats


def total_over_processes(parent: CompileStats, reports: Iterable[CompileStats | None]
                         ) -> tuple[CompileStats, int]:
    """(``parent`` plus every report measured in another process, the number of processes that
    compiled anything in that sum).

    Reports from the parent's own process are skipped: what ran in-process is already inside
    ``parent``. A worker that ran several jobs sends one report per job, each of its own job's
    compiles, so they add up.
    """
    total = CompileStats()
    total.add(parent)
    compiled_in = {parent.process} if parent.specialisations else set()
    for report in reports:
        if report is None or report.process == parent.process:
            continue
        total.add(report)
        if report.specialisations:
            compiled_in.add(report.process)
    return total, len(compiled_in)
