"""Turn the library's user-facing errors into one-line ``click`` errors (exit 1, no traceback).

One type is caught: :class:`ogmbench.errors.OgmbenchError`, the base of every error a user can
cause. ``OSError`` (a full disk, a read-only file system, a missing or unreadable file) is the
operating system's word for the same thing and is shown as one line naming the file. Anything
else is a bug and keeps its traceback.
"""
from __future__ import annotations

import contextlib

import click

from ogmbench.errors import OgmbenchError


def first_line(exc: BaseException) -> str:
    """The first non-empty line of an exception's message (its type name if it has none)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def os_error_line(exc: OSError) -> str:
    """``<file>: <reason>`` of an OSError, e.g. ``/data/s.zarr: No space left on device``."""
    reason = exc.strerror or first_line(exc)
    name = exc.filename if exc.filename is not None else ""
    return f"{name}: {reason}" if name else reason


@contextlib.contextmanager
def user_errors():
    """Re-raise user mistakes and environment faults as ``click.ClickException`` (one line)."""
    try:
        yield
    except OgmbenchError as exc:
        raise click.ClickException(first_line(exc)) from None
    except OSError as exc:
        raise click.ClickException(os_error_line(exc)) from None
