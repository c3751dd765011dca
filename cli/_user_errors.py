"""Turn the library's user-facing errors into one-line ``click`` errors (exit 1, no traceback)."""
from __future__ import annotations

import contextlib

import click

from ogmbench.store import StoreError


def _user_error_types() -> tuple[type[BaseException], ...]:
    from ogmbench.evaluate import ResultsFormatError
    from ogmbench.figures import FigureError
    from ogmbench.forecaster import ForecasterError
    from ogmbench.leaderboard import LeaderboardError
    from ogmbench.sources.base import SourceError
    from ogmbench.windows import WindowError
    return (StoreError, ForecasterError, ResultsFormatError, LeaderboardError, WindowError,
            FigureError, SourceError, FileNotFoundError, PermissionError)


@contextlib.contextmanager
def user_errors():
    """Re-raise known user mistakes as ``click.ClickException`` with their first line."""
    try:
        yield
    except _user_error_types() as exc:
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise click.ClickException(text) from None
