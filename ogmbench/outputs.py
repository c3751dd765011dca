"""Writing a command's ``--out`` without destroying what it should not.

- :func:`check_output`, before the run: the target is absent, or a file this kind of command
  writes (an ogmbench results JSON, a leaderboard CSV / Markdown table), never one of the run's
  own inputs, a symbolic link, a folder or another file; its folder is writable.
- :func:`write_atomic`: a temp file of a unique name (``O_EXCL``, so never one a symlink points
  elsewhere) in the target's folder, written, flushed to disk and renamed over the target. A
  failure (full disk, read-only folder) names the file and removes the temp file; the old target
  stays whole.
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import BinaryIO, Iterator

from ogmbench.errors import OgmbenchError

#: kind -> (what it is, the first bytes such a file starts with; None: a JSON whose "format" is
#: ``ogmbench.evaluation.results.RESULTS_FORMAT``, not imported here since results imports this module).
KINDS = {"results": ("an ogmbench results file", None),
         "leaderboard-csv": ("an ogmbench leaderboard CSV", b"model,inputs,"),
         "leaderboard-md": ("an ogmbench leaderboard table", b"| model | inputs |"),
         "checkpoint": ("an ogmbench checkpoint", None)}


class OutputError(OgmbenchError, ValueError):
    """An ``--out`` that would destroy something, or cannot be written; one line for the user."""


def _is_kind(path: Path, kind: str) -> bool:
    prefix = KINDS[kind][1]
    try:
        if prefix is not None:
            with open(path, "rb") as f:
                head = f.read(4096)
            if kind == "leaderboard-md" and head.startswith(b"## "):
                # several stores: one "## <store>, <split> split (<n> windows)" section each
                lines = [line for line in head.split(b"\n")[1:4] if line.strip()]
                return bool(lines) and lines[0].startswith(prefix)
            return head.startswith(prefix)
        if kind == "checkpoint":   # a safetensors file whose metadata names ogmbench
            from ogmbench.models.registry import load_checkpoint
            return bool(load_checkpoint(path).model)
        data = json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError):   # CheckpointError is a ValueError
        return False
    return isinstance(data, dict) and data.get("format") == "ogmbench-results"


def check_output(path: str | Path, kind: str, *, inputs: tuple = ()) -> Path:
    """Refuse an ``--out`` that must not be written (see module docstring) before any work.

    :param kind: a key of ``KINDS``. :param inputs: paths the run reads (store, checkpoint, results).
    :return: the path.
    """
    path = Path(path)
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}")
    target = path.resolve()
    for given in inputs:
        if given is None:
            continue
        src = Path(given).resolve()
        if target == src or src in target.parents:
            raise OutputError(f"{path}: is {'one of the run' if target == src else 'inside one of the run'}'s "
                              f"inputs ({given}); give another --out")
    if path.is_symlink():
        raise OutputError(f"{path}: is a symbolic link; give the file itself as --out")
    if path.is_dir():
        raise OutputError(f"{path}: is a folder; give a file name as --out")
    if path.exists() and not _is_kind(path, kind):
        raise OutputError(f"{path}: exists and is not {KINDS[kind][0]}; it is left alone (remove it, "
                          f"or give another --out)")
    folder = path.parent if str(path.parent) else Path(".")
    existing = folder
    while not existing.exists():
        existing = existing.parent
    if not os.access(existing, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: cannot write into {existing} (permission denied)")
    return path


@contextlib.contextmanager
def replacing(path: str | Path, *, pause: str | None = None) -> Iterator[BinaryIO]:
    """A binary file that replaces ``path`` whole when the block ends, or not at all.

    It is a temp file of a unique name in ``path``'s folder (``.<name>.<random>.tmp``, created
    with ``O_EXCL``, so never one a symlink points elsewhere), flushed, fsynced, given the
    umask's permissions and renamed over ``path`` (atomic on one file system), and the folder
    is fsynced; if the block or the write fails, the temp file is removed and the error
    (``OSError``) goes on. ``pause`` names a :func:`ogmbench.hooks.pause_point` just before the
    rename.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        if pause is not None:
            from ogmbench.hooks import pause_point

            pause_point(pause)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # the rename itself survives a power cut
        folder = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(folder)
        finally:
            os.close(folder)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_atomic(path: str | Path, data: str | bytes) -> Path:
    """Write ``data`` to ``path`` through :func:`replacing` (see the module docstring).

    :raises OutputError: naming the file, with the temp file removed."""
    path = Path(path)
    raw = data.encode() if isinstance(data, str) else data
    try:
        with replacing(path) as f:
            f.write(raw)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write: {exc.strerror or exc}") from None
    return path
