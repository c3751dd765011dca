"""ogmbench: LiDAR occupancy-grid-map prediction, from raw driving logs to a leaderboard.

The core package. It never imports ``lopr``, ``baselines`` or ``cli``.
"""
from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("ogmbench")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

from ogmbench.grid import GridSpec  # noqa: E402

__all__ = ["GridSpec", "__version__"]
