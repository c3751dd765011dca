"""Deterministic pause points, for tests that stop a process at an exact place (``kill -9``
half-way through a write, a second process racing the first).

Code marks a place with ``pause_point("some-name")``. Normally that returns at once. When the
environment variable ``OGMBENCH_PAUSE_AT`` is ``some-name``, the first time the process reaches
that point it writes its PID to the file named by ``OGMBENCH_PAUSE_FILE`` (when set; written
whole, through a temp file and a rename, so a reader never sees half a PID) and then stops
itself (``SIGSTOP``), for the test to kill it (``SIGKILL``) or let it go on (``SIGCONT``). ``OGMBENCH_PAUSE_AT=some-name:N`` pauses at the
N-th time instead (N >= 1; earlier hits return at once), e.g. at the second checkpoint write.

Points in the code:

- ``checkpoint-before-rename``: a training checkpoint is written, flushed and fsynced into a
  temp file beside its target, not yet renamed over it (``ogmbench.models.training``).
- ``build-scene-written``: build-grids has written a scene, complete, and holds the store's
  lock (``ogmbench.data.build``; in the worker process that built it).
- ``scene-before-complete``: every array of a scene is written, its ``complete`` attribute not
  yet (``ogmbench.data.store.OgmStore.write_scene``).
"""
from __future__ import annotations

import os
import signal

PAUSE_AT = "OGMBENCH_PAUSE_AT"
PAUSE_FILE = "OGMBENCH_PAUSE_FILE"

_hits: dict[str, int] = {}


def _wanted(value: str) -> tuple[str, int]:
    """(name, n) of an ``OGMBENCH_PAUSE_AT`` value: ``name`` or ``name:n``."""
    name, sep, count = value.rpartition(":")
    if sep and count.isdigit() and int(count) >= 1:
        return name, int(count)
    return value, 1


def _stop() -> None:
    os.kill(os.getpid(), signal.SIGSTOP)


def pause_point(name: str) -> None:
    """Stop the process here when ``OGMBENCH_PAUSE_AT`` names this point (see the module);
    return when it is continued."""
    value = os.environ.get(PAUSE_AT)
    if not value:
        return
    target, nth = _wanted(value)
    if name != target:
        return
    _hits[name] = _hits.get(name, 0) + 1
    if _hits[name] != nth:
        return
    pid_file = os.environ.get(PAUSE_FILE)
    if pid_file:
        tmp = f"{pid_file}.{os.getpid()}.tmp"
        with open(tmp, "w") as f:
            f.write(f"{os.getpid()}\n")
        os.replace(tmp, pid_file)
    _stop()
