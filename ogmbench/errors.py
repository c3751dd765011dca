"""The user-facing error hierarchy: every error a user can cause subclasses :class:`OgmbenchError`.

The CLI catches ``OgmbenchError`` (and the operating system's ``OSError``: a full disk, a
read-only file system) and prints its first line as ``Error: ...`` with exit status 1; anything
else is a bug and keeps its traceback. The classes of the core modules live here; the others
subclass ``OgmbenchError`` where they are defined (``ForecasterError`` in
``ogmbench.models.registry``, ``WindowError`` in ``ogmbench.models.windows``, ...).

The classes that were ``ValueError`` subclasses before this hierarchy existed stay ``ValueError``
subclasses too, because callers catch ``ValueError`` around e.g. scene-name validation; code in
this package catches the specific class, never ``ValueError``, so an internal ``ValueError`` (a
bug) is never mistaken for bad input.
"""
from __future__ import annotations


class OgmbenchError(Exception):
    """Base of every error whose cause is the user's input, data or environment."""


class StoreError(OgmbenchError, ValueError):
    """A store that is missing, locked, of another format or other options, or asked for
    something it does not hold; or an ``--out`` that must not become one."""


class SourceError(OgmbenchError, ValueError):
    """The dataset as a whole cannot be read (wrong dataroot, version, missing tables...)."""


class FrameError(OgmbenchError, ValueError):
    """One sweep or image cannot be read or is implausible; the pipeline skips and counts it
    unless --strict. ``reason`` is the report's category ("unreadable sweep", ...)."""

    def __init__(self, message: str, reason: str = "unreadable"):
        super().__init__(message)
        self.reason = reason

    def __reduce__(self):  # keep ``reason`` across processes (pool workers, Ray tasks)
        return (type(self), (str(self), self.reason))


class BuildError(OgmbenchError):
    """A scene could not be built (per-frame faults under ``strict``, a scene too large)."""


class TrainingError(OgmbenchError, ValueError):
    """A training request that cannot be served (unknown model, bad config, missing store,
    a resume checkpoint that is not plain tensors and containers)."""
