"""The Zarr (v3) store of built grids: one group per scene, complete-or-absent.

Layout (see docs/build.md)::

    <store>/                       attrs: ogmbench_version, source, grid, fusion, created, ...
      scenes/<scene>/ogm           uint8 (T, H, W), chunked along T
      scenes/<scene>/camera        uint8 (T, n_cam, 3, H, W)      (when built with cameras)
      scenes/<scene>/map           uint8 (T, n_layers, H, W)      (when built with maps)
      scenes/<scene>/timestamp_us  int64 (T,)
      scenes/<scene>/ego_pose      float64 (T, 4, 4)              (global_from_ego)
      scenes/<scene>/boxes         float32 (N, 9)   (format 2, sources with boxes; see SceneBoxes)
      scenes/<scene>/box_offsets   int64 (T + 1,)   frame t's boxes are rows offsets[t]:offsets[t+1]
      scenes/<scene>/box_instance  int32 (N,)       index into attrs box_instances
      scenes/<scene>/box_category  int16 (N,)       index into attrs box_categories
      scenes/<scene>/box_points    int32 (N,)       lidar points inside the box at that frame
                                   attrs: split, location, frames, complete (written last)

Format 2 added the box arrays; format 1 stores (no boxes) are still read, and evaluate without
the agent metrics. A scene built from a source without boxes has none of the box arrays.

Integrity: every chunk of a scene is written (none left implicit as fill value) and carries a
zstd content checksum; such scenes record ``chunk_checksums: true``. Readers turn a missing,
truncated or corrupt chunk into a :class:`StoreError` naming the scene, the array and the frames,
never into zeros (:class:`SceneArray`); :func:`verify_store` reads every chunk. Scenes built
before checksums existed are still read: a missing chunk of their ogm, timestamps or poses is
caught, a flipped bit is not.

Readers and the writer exclude each other through ``<store>.lock``: the writer holds an
exclusive lock, evaluation, training and ``info`` a shared one (:class:`StoreLock`,
:func:`open_for_reading`), and a reader also checks that the store it opened is still the same
build when it is done (:meth:`OgmStore.check_unchanged`).

A scene counts only when its ``complete`` attribute is true. Writing a scene first removes any
incomplete leftover of the same name, writes every array, and sets ``complete`` last, so a crash
leaves a scene that readers ignore and the next build rebuilds.
"""
from __future__ import annotations

import datetime as _dt
import errno
import fcntl
import hashlib
import json
import os
import re
import contextlib
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import zarr

import ogmbench
from ogmbench.grid import GridSpec
from ogmbench.hooks import pause_point

STORE_FORMAT = 2
READABLE_FORMATS = (1, 2)   # format 1: no box arrays
BOX_COLUMNS = ("x", "y", "z", "length", "width", "height", "yaw", "vx", "vy")
_SCENE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,127}$")
_FRAME_CHUNK = 16
# Every chunk written, each with zstd's content checksum: damage is an error, never zeros.
_ARRAY_OPTIONS = {"compressors": zarr.codecs.ZstdCodec(level=0, checksum=True),
                  "config": {"write_empty_chunks": True}}
# Arrays whose chunks can never be all fill value (0), so a scene built before every chunk was
# written still has every chunk of them on disk.
_NEVER_EMPTY = ("ogm", "timestamp_us", "ego_pose")
# What zarr and its codecs raise for a chunk that is truncated, overwritten or fails its checksum.
_DECODE_ERRORS = (RuntimeError, ValueError, TypeError, OSError, EOFError)


from ogmbench.errors import StoreError  # noqa: E402,F401  (re-exported)


def is_store(path: str | os.PathLike) -> bool:
    """True when ``path`` is an ogmbench store: a directory whose ``zarr.json`` is a Zarr v3 group
    carrying the ``ogmbench_store_format`` attribute that :meth:`OgmStore.create` writes. Nothing
    else is ever deleted or overwritten as a store."""
    meta = Path(path) / "zarr.json"
    try:
        doc = json.loads(meta.read_text())
    except (OSError, ValueError):
        return False
    return (isinstance(doc, dict) and doc.get("node_type") == "group"
            and isinstance(doc.get("attributes"), dict)
            and "ogmbench_store_format" in doc["attributes"])


def remove_store(path: str | os.PathLike) -> None:
    """Delete a store, refusing (``StoreError``) anything :func:`is_store` does not recognise."""
    path = Path(path)
    if not is_store(path):
        raise StoreError(f"{path}: not an ogmbench store; refusing to delete it")
    shutil.rmtree(path)


def lock_path(store: str | os.PathLike) -> Path:
    """The writer lock of a store: ``<store>.lock`` beside it (so deleting or re-creating the
    store never deletes the lock someone holds)."""
    p = Path(store)
    return p.with_name(p.name + ".lock")


class StoreLock:
    """The lock on a store that keeps its writer and its readers apart (``fcntl.flock`` on
    :func:`lock_path`).

    The writer (build-grids) holds it exclusively and writes its PID into the file; readers
    (evaluate, train, info) hold it shared, so any number of them read at once and a build never
    starts under one. Without ``wait`` a conflict fails at once with one line (naming the
    writer's PID); with ``wait`` a reader blocks until the writer is done. The operating system
    releases the lock when its holder exits, however it exits (kill -9 included), so a stale
    lock file never blocks anyone. Use as a context manager, or :meth:`acquire` /
    :meth:`release`.

    :param shared: a reader's lock. A reader of a path that holds no store and no lock file
        takes no lock (it creates no lock file beside a mistyped path; opening the store then
        fails), nor does one on a read-only file system, where no build can write either.
    """

    def __init__(self, store: str | os.PathLike, *, shared: bool = False, wait: bool = False):
        self.store = Path(store)
        self.path = lock_path(store)
        self.shared, self.wait = shared, wait
        self._fd: int | None = None

    def acquire(self) -> "StoreLock":
        while True:
            fd = self._open()
            if fd is None:  # a reader with nothing to lock against
                return self
            mode = fcntl.LOCK_SH if self.shared else fcntl.LOCK_EX
            try:
                fcntl.flock(fd, mode | (0 if self.wait else fcntl.LOCK_NB))
            except OSError as exc:
                holder = _read_pid(fd)
                os.close(fd)
                if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                    raise StoreError(self._conflict(holder)) from None
                raise StoreError(f"{self.path}: cannot lock: {exc.strerror}") from None
            # The holder before us may have unlinked the file between our open and flock: then
            # we locked an orphan inode. Only a lock on the file the path names counts.
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        # The writer writes its PID; a reader clears what a killed writer left, so that the next
        # writer refused by readers is not told about a process long gone.
        os.ftruncate(fd, 0)
        if not self.shared:
            os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        return self

    def _open(self) -> int | None:
        try:
            if self.shared:
                if not self.path.exists() and not is_store(self.store):
                    return None
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            return os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            if self.shared and exc.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
                return None
            raise StoreError(f"{self.store}: cannot create the lock file {self.path}: "
                             f"{exc.strerror}") from None

    def _conflict(self, holder: str) -> str:
        if self.shared:
            return (f"{self.store}: a build is writing this store (PID {holder or 'unknown'}, "
                    f"lock {self.path}); wait for it to finish, or pass --wait")
        if not holder:
            return (f"{self.store}: the store is being read (evaluate, train or info; lock "
                    f"{self.path}); wait for the readers to finish or choose another --out")
        return (f"{self.store}: another build is writing this store (PID {holder}, lock "
                f"{self.path}); wait for it to finish or choose another --out")

    def release(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        if self.shared:  # the last reader out removes the file: only it gets the lock alone
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                return
        try:
            if os.fstat(fd).st_ino == os.stat(self.path).st_ino:
                os.unlink(self.path)  # while still holding it: see acquire()
        except OSError:
            pass
        os.close(fd)

    def __enter__(self) -> "StoreLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


@contextlib.contextmanager
def open_for_reading(path: str | os.PathLike, *, wait: bool = False) -> Iterator["OgmStore"]:
    """Open a store under a shared :class:`StoreLock` (held until the block ends), and check on
    a clean exit that it is still the build that was opened (:meth:`OgmStore.check_unchanged`).

    :param wait: wait for a build that holds the store, instead of failing at once.
    """
    with StoreLock(path, shared=True, wait=wait):
        store = OgmStore.open(path)
        yield store
        store.check_unchanged()


def _read_pid(fd: int) -> str:
    """The PID a lock holder wrote (empty if it has not written it yet, or the holders are
    readers)."""
    import time

    for _ in range(20):  # the holder writes its PID right after locking
        text = os.pread(fd, 32, 0).decode(errors="replace").strip()
        if text:
            return text
        time.sleep(0.01)
    return ""


def validate_scene_name(name: str) -> str:
    """Return ``name`` if it is safe as a single path component, else raise ``StoreError``
    (a ``ValueError``).

    Allowed: letters, digits, ``_``, ``-``, ``.``; starting with a letter or digit; no ``..``.
    """
    if not isinstance(name, str) or not _SCENE_NAME.match(name) or ".." in name:
        raise StoreError(f"invalid scene name {name!r}: use letters, digits, '_', '-', '.' "
                         "(no path separators, no '..')")
    return name


def safe_scene_name(raw: str) -> str:
    """A valid scene name made from a file or folder name: characters other than letters,
    digits, ``_ - .`` become ``_``, runs of dots ``_``, leading punctuation is cut, at most 128
    characters. ``ValueError`` if nothing is left."""
    name = re.sub(r"[^A-Za-z0-9_.\-]", "_", raw)
    name = re.sub(r"\.{2,}", "_", name)
    name = re.sub(r"^[^A-Za-z0-9]+", "", name)[:128]
    if not name:
        raise ValueError(f"cannot derive a scene name from {raw!r}")
    return validate_scene_name(name)


def probability_to_uint8(p: np.ndarray) -> np.ndarray:
    """Store encoding of occupancy probabilities: ``round(255 p)`` as uint8 (p clipped to [0, 1])."""
    return np.rint(np.clip(p, 0.0, 1.0) * 255.0).astype(np.uint8)


def uint8_to_probability(q: np.ndarray) -> np.ndarray:
    """Inverse of :func:`probability_to_uint8`: float32 ``q / 255``."""
    return np.asarray(q, dtype=np.float32) / np.float32(255.0)


class SceneArray:
    """One array of a scene, read through checks that name the scene, the array and the frames.

    Indexing it reads like the zarr array it wraps (``ogm[a:b]`` -> NumPy), except that:

    - a chunk file that is missing is a :class:`StoreError`, never zeros (checked once, when the
      array is first read: every chunk of a scene with ``chunk_checksums``, else the chunks of
      the arrays that can never be all zeros);
    - a chunk that is truncated, overwritten or fails its checksum is a :class:`StoreError`
      naming the frames of the chunk;
    - a store rebuilt while it was read says so (:meth:`OgmStore.check_unchanged`).
    """

    def __init__(self, scene: "Scene", key: str, array: zarr.Array):
        self.scene, self.key, self._array = scene, key, array
        self._chunks_checked = False

    shape = property(lambda self: self._array.shape)
    dtype = property(lambda self: self._array.dtype)
    ndim = property(lambda self: self._array.ndim)
    chunks = property(lambda self: self._array.chunks)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, selection):
        if not self._chunks_checked:
            missing = self.missing_chunks() if self._chunks_required() else []
            if missing:
                self._fail(f"missing chunk file {missing[0][1]}", missing[0][0])
            self._chunks_checked = True
        try:
            return self._array[selection]
        except _DECODE_ERRORS as exc:
            self._fail(f"damaged chunk ({_one_line(exc)})", self._bad_chunk(selection))

    def _chunks_required(self) -> bool:
        return bool(self.scene.group.attrs.get("chunk_checksums")) or self.key in _NEVER_EMPTY

    def _chunk_files(self) -> Iterator[tuple[int, Path]]:
        """(first row, file) of every chunk of the array."""
        root = self.scene.path / self.key
        for coords in np.ndindex(*self._array.cdata_shape):
            yield (coords[0] * self.chunks[0],
                   root / self._array.metadata.encode_chunk_key(coords))

    def missing_chunks(self) -> list[tuple[int, Path]]:
        """(first row, file) of the chunks with no file."""
        return [(row, f) for row, f in self._chunk_files() if not f.is_file()]

    def damaged_chunks(self) -> list[tuple[int, str]]:
        """(first row, what is wrong) of every chunk that is missing (where required) or does
        not decode: reads the whole array, one chunk at a time."""
        out = []
        required = self._chunks_required()
        for row, f in self._chunk_files():
            if not f.is_file():
                if required:
                    out.append((row, f"missing chunk file {f}"))
                continue
            try:
                self._array[row:row + self.chunks[0]]
            except _DECODE_ERRORS as exc:
                out.append((row, f"damaged chunk ({_one_line(exc)})"))
        return out

    def _bad_chunk(self, selection) -> int | None:
        """First row of the first chunk of ``selection`` that does not decode (None if the
        selection is not a row range)."""
        first = selection[0] if isinstance(selection, tuple) and selection else selection
        if first is Ellipsis:
            first = slice(None)
        if isinstance(first, (int, np.integer)):
            first = slice(int(first), int(first) + 1)
        if not isinstance(first, slice):
            return None
        start, stop, _ = first.indices(self.shape[0])
        step = self.chunks[0]
        for row in range(start // step * step, stop, step):
            try:
                self._array[row:row + step]
            except _DECODE_ERRORS:
                return row
        return None

    def _fail(self, what: str, row: int | None):
        store = self.scene.store
        if store is not None:
            store.check_unchanged()  # a rebuild under us: say that, not "damaged"
        where = "" if row is None else (
            f", frames {row}-{min(row + self.chunks[0], self.shape[0]) - 1}"
            if self.key != "boxes" and not self.key.startswith("box_") else
            f", rows {row}-{min(row + self.chunks[0], self.shape[0]) - 1}")
        raise StoreError(f"{self.scene.path}: scene {self.scene.name!r}, array {self.key!r}"
                         f"{where}: {what}; the store is damaged: rebuild the scene "
                         "(`ogmbench info --verify` lists every damaged chunk)")


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


@dataclass
class Scene:
    """Arrays of one complete scene (:class:`SceneArray` handles; index them to load).

    The arrays' shapes are checked against the scene's frame count and the store's grid when
    first asked for, so an edited or damaged ``zarr.json`` is one line, not a broadcast error.
    """

    name: str
    group: zarr.Group
    store: "OgmStore | None" = field(default=None, repr=False)

    @property
    def path(self) -> Path:
        return Path(self.store.path if self.store is not None else ".") / "scenes" / self.name

    @property
    def attrs(self) -> dict:
        return dict(self.group.attrs)

    @property
    def split(self) -> str:
        return self.group.attrs["split"]

    @property
    def num_frames(self) -> int:
        return int(self.group.attrs["frames"])

    @property
    def has_checksums(self) -> bool:
        """True when every chunk was written with a zstd checksum (see the module docstring)."""
        return bool(self.group.attrs.get("chunk_checksums", False))

    def array(self, key: str, expect: tuple | None = None) -> SceneArray:
        """The scene's array ``key``; ``expect`` its shape (None: any; a None entry: any size).

        :raises StoreError: the array's metadata is unreadable or its shape is not ``expect``.
        """
        try:
            arr = self.group[key]
        except KeyError:
            raise StoreError(f"{self.path}: scene {self.name!r} has no array {key!r}") from None
        except (ValueError, TypeError, OSError, zarr.errors.BaseZarrError) as exc:
            raise StoreError(f"{self.path}/{key}/zarr.json: unreadable array metadata "
                             f"({_one_line(exc)}); the store is damaged: rebuild the scene"
                             ) from None
        if expect is not None and (len(arr.shape) != len(expect) or any(
                e is not None and e != a for e, a in zip(expect, arr.shape))):
            want = "(" + ", ".join("*" if e is None else str(e) for e in expect) + ")"
            raise StoreError(f"{self.path}/{key}/zarr.json: shape {tuple(arr.shape)}, expected "
                             f"{want} for a scene of {self.num_frames} frames; the store is "
                             "damaged: rebuild the scene")
        return SceneArray(self, key, arr)

    def _grid_shape(self) -> tuple:
        return tuple(self.store.grid.shape) if self.store is not None else (None, None)

    @property
    def ogm(self) -> SceneArray:
        """uint8 (T, H, W)."""
        return self.array("ogm", (self.num_frames, *self._grid_shape()))

    @property
    def timestamp_us(self) -> SceneArray:
        return self.array("timestamp_us", (self.num_frames,))

    @property
    def ego_pose(self) -> SceneArray:
        return self.array("ego_pose", (self.num_frames, 4, 4))

    @property
    def camera(self) -> SceneArray | None:
        """uint8 (T, n_cam, 3, H, W), or None."""
        if "camera" not in self.group:
            return None
        return self.array("camera", (self.num_frames, None, 3, None, None))

    @property
    def map(self) -> SceneArray | None:
        """uint8 (T, n_layers, H, W), or None."""
        if "map" not in self.group:
            return None
        return self.array("map", (self.num_frames, None, *self._grid_shape()))

    @property
    def has_boxes(self) -> bool:
        return "boxes" in self.group

    def array_keys(self) -> list[str]:
        """Names of the scene's arrays."""
        return sorted(self.group.array_keys())

    def boxes(self) -> "SceneBoxes | None":
        """All ground-truth boxes of the scene (read whole: a few kB a frame), or None."""
        if not self.has_boxes:
            return None
        g = self.group
        offsets = np.asarray(self.array("box_offsets", (self.num_frames + 1,))[...])
        n = int(offsets[-1]) if len(offsets) else 0
        return SceneBoxes(boxes=np.asarray(self.array("boxes", (n, len(BOX_COLUMNS)))[...]),
                          offsets=offsets,
                          instance=np.asarray(self.array("box_instance", (n,))[...]),
                          category=np.asarray(self.array("box_category", (n,))[...]),
                          points=np.asarray(self.array("box_points", (n,))[...]),
                          instances=tuple(g.attrs.get("box_instances", ())),
                          categories=tuple(g.attrs.get("box_categories", ())))


@dataclass(frozen=True)
class SceneBoxes:
    """The ground-truth boxes of one scene, ragged by frame.

    :param boxes: <np.float32: N, 9> columns :data:`BOX_COLUMNS`: centre x, y, z, length (along
        yaw), width, height (metres), yaw (radians, counter-clockwise from x), ground-relative
        velocity vx, vy (m/s, NaN where unknown), all in the EGO frame of the box's frame (the
        grid's frame: x forward, y left).
    :param offsets: <np.int64: T + 1> frame t's boxes are rows ``offsets[t]:offsets[t + 1]``.
    :param instance: <np.int32: N> index into ``instances`` (stable across the scene's frames).
    :param category: <np.int16: N> index into ``categories``.
    :param points: <np.int32: N> lidar returns inside the box in the frame's sweep.
    """

    boxes: np.ndarray
    offsets: np.ndarray
    instance: np.ndarray
    category: np.ndarray
    points: np.ndarray
    instances: tuple[str, ...]
    categories: tuple[str, ...]

    def frame(self, t: int) -> slice:
        """Rows of frame ``t``."""
        return slice(int(self.offsets[t]), int(self.offsets[t + 1]))

    @property
    def speed(self) -> np.ndarray:
        """<np.float32: N> ground speed, m/s (NaN where unknown)."""
        return np.hypot(self.boxes[:, 7], self.boxes[:, 8])


class OgmStore:
    """A built dataset on disk. Create with :meth:`create`, open with :meth:`open`."""

    def __init__(self, root: zarr.Group, path: Path, mode: str = "r"):
        self.root = root
        self.path = path
        self.mode = mode
        self._identity = self._read_identity()

    # -- opening ---------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, *, source: str, grid: GridSpec, **attrs) -> "OgmStore":
        """Create a store, or open an existing one for appending if its grid and source match.

        :param attrs: further JSON-serialisable attributes (fusion parameters, layers, ...).
        """
        path = Path(path)
        if (path / "zarr.json").exists():
            store = cls.open(path, mode="r+")
            if store.grid != grid or store.attrs.get("source") != source:
                raise StoreError(f"{path}: existing store was built with source="
                                 f"{store.attrs.get('source')!r}, grid={store.grid}; "
                                 "use --overwrite to rebuild it")
            store.root.attrs.update(attrs)
            store._identity = store._read_identity()
            return store
        root = zarr.open_group(str(path), mode="w", zarr_format=3)
        root.attrs.update({
            "ogmbench_store_format": STORE_FORMAT,
            "ogmbench_version": ogmbench.__version__,
            "source": source,
            "grid": grid.to_dict(),
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "store_id": uuid.uuid4().hex,  # new at every create: a rebuild is another store
            **attrs,
        })
        root.create_group("scenes")
        return cls(root, path, mode="w")

    @classmethod
    def open(cls, path: str | Path, mode: str = "r") -> "OgmStore":
        """Open an existing store; ``StoreError`` (one line, naming the path) if it is not one."""
        path = Path(path)
        if not (path / "zarr.json").is_file():
            raise StoreError(f"{path}: not an ogmbench store (no zarr.json)")
        try:
            root = zarr.open_group(str(path), mode=mode, zarr_format=3)
        except Exception as exc:  # zarr raises several types for a damaged store
            raise StoreError(f"{path}: cannot open as a Zarr v3 group ({exc})") from None
        fmt = root.attrs.get("ogmbench_store_format")
        if fmt not in READABLE_FORMATS:
            raise StoreError(f"{path}: store format {fmt!r}, this ogmbench reads formats "
                             f"{', '.join(map(str, READABLE_FORMATS))}")
        if mode != "r" and fmt != STORE_FORMAT:
            raise StoreError(f"{path}: store format {fmt} (no ground-truth boxes) cannot be "
                             f"extended by this ogmbench (format {STORE_FORMAT}); rebuild it "
                             "with --overwrite or choose another --out")
        if "scenes" not in root:
            raise StoreError(f"{path}: store has no 'scenes' group")
        return cls(root, path, mode=mode)

    def _read_identity(self) -> tuple:
        """(store_id, created, inode of the folder) as on disk now, not as zarr cached them."""
        try:
            attrs = json.loads((self.path / "zarr.json").read_text()).get("attributes", {})
            inode = os.stat(self.path).st_ino
        except (OSError, ValueError, AttributeError):
            return (None, None, None)
        return (attrs.get("store_id"), attrs.get("created"), inode)

    def check_unchanged(self) -> None:
        """``StoreError`` if the store on disk is no longer the build this object opened (it was
        deleted or rebuilt meanwhile by a writer that did not honour the lock), so that nothing
        is ever scored from two builds."""
        now = self._read_identity()
        if now != self._identity:
            what = "deleted" if now == (None, None, None) else (
                f"rebuilt (created {self._identity[1]}, now {now[1]})")
            raise StoreError(f"{self.path}: the store was {what} while it was being read; "
                             "nothing read from it is used: run again on the finished store")

    # -- reading ---------------------------------------------------------------------------
    @property
    def attrs(self) -> dict:
        return dict(self.root.attrs)

    @property
    def grid(self) -> GridSpec:
        return GridSpec.from_dict(self.root.attrs["grid"])

    def _scenes_group(self) -> zarr.Group:
        return self.root["scenes"]

    def scene_names(self, split: str | None = None, *, complete_only: bool = True) -> list[str]:
        """Sorted names of the scenes (complete ones only, unless asked), optionally of one split.

        A scene whose group metadata cannot be read is an error for a reader (``StoreError``
        naming it) and an incomplete scene for the writer, which rebuilds it.
        """
        names = []
        scenes = self._scenes_group()
        # The folder listing, not zarr's group_keys(), which reads (and fails on) every member.
        folder = Path(self.path) / "scenes"
        for name in sorted(p.name for p in folder.iterdir() if (p / "zarr.json").is_file()):
            try:
                attrs = scenes[name].attrs
            except (ValueError, TypeError, OSError, KeyError, zarr.errors.BaseZarrError) as exc:
                if self.mode != "r":
                    if not complete_only:
                        names.append(name)
                    continue
                raise StoreError(f"{self.path}/scenes/{name}/zarr.json: unreadable scene "
                                 f"metadata ({_one_line(exc)}); the store is damaged: rebuild "
                                 "the scene") from None
            if complete_only and not attrs.get("complete", False):
                continue
            if split is not None and attrs.get("split") != split:
                continue
            names.append(name)
        return sorted(names)

    def is_complete(self, name: str) -> bool:
        scenes = self._scenes_group()
        try:
            return name in scenes and bool(scenes[name].attrs.get("complete", False))
        except (ValueError, TypeError, OSError, zarr.errors.BaseZarrError):
            if self.mode != "r":
                return False  # the writer rebuilds it
            raise StoreError(f"{self.path}/scenes/{name}/zarr.json: unreadable scene metadata; "
                             "the store is damaged: rebuild the scene") from None

    def scene(self, name: str) -> Scene:
        validate_scene_name(name)
        if not self.is_complete(name):
            raise StoreError(f"{self.path}: no complete scene {name!r}")
        return Scene(name, self._scenes_group()[name], self)

    # -- writing ---------------------------------------------------------------------------
    def remove_scene(self, name: str) -> None:
        """Delete a scene group (complete or not)."""
        validate_scene_name(name)
        target = self.path / "scenes" / name
        if target.exists():
            shutil.rmtree(target)

    def write_scene(self, name: str, *, ogm: np.ndarray, timestamp_us: np.ndarray,
                    ego_pose: np.ndarray, split: str, location: str = "",
                    camera: np.ndarray | None = None, map: np.ndarray | None = None,
                    boxes: "SceneBoxes | None" = None, **attrs) -> Scene:
        """Write one scene whole; ``complete`` is set only after every array is on disk.

        :param ogm: <np.uint8: T, H, W> store-encoded probabilities (see probability_to_uint8).
        :param timestamp_us: <np.int64: T>.
        :param ego_pose: <np.float64: T, 4, 4> global_from_ego.
        :param camera: <np.uint8: T, n_cam, 3, H, W> or None.
        :param map: <np.uint8: T, n_layers, H, W> or None.
        :param boxes: the scene's ground-truth boxes (``offsets`` of length T + 1), or None.
        """
        validate_scene_name(name)
        grid = self.grid
        t = len(ogm)
        if ogm.dtype != np.uint8 or ogm.shape != (t, *grid.shape):
            raise ValueError(f"ogm must be uint8 (T, {grid.height}, {grid.width}), got "
                             f"{ogm.dtype} {ogm.shape}")
        if np.shape(timestamp_us) != (t,) or np.shape(ego_pose) != (t, 4, 4):
            raise ValueError("timestamp_us must be (T,) and ego_pose (T, 4, 4) with T = len(ogm)")
        self.remove_scene(name)  # an incomplete leftover of an interrupted run
        group = self._scenes_group().create_group(name)
        group.attrs.update({"complete": False})
        chunk = min(_FRAME_CHUNK, max(t, 1))

        def put(key: str, data: np.ndarray) -> None:
            arr = group.create_array(key, shape=data.shape, dtype=data.dtype,
                                     chunks=(chunk, *data.shape[1:]), **_ARRAY_OPTIONS)
            arr[...] = data

        put("ogm", ogm)
        put("timestamp_us", np.asarray(timestamp_us, dtype=np.int64))
        put("ego_pose", np.asarray(ego_pose, dtype=np.float64))
        if camera is not None:
            put("camera", np.asarray(camera, dtype=np.uint8))
        if map is not None:
            put("map", np.asarray(map, dtype=np.uint8))
        if boxes is not None:
            _put_boxes(group, boxes, t)
        group.attrs.update({"split": split, "location": location, "frames": t,
                            "chunk_checksums": True, **attrs})
        pause_point("scene-before-complete")   # a test's stop: every array written, not complete
        group.attrs.update({"complete": True})  # last: only now does the scene count
        return Scene(name, group, self)


_BOX_CHUNK = 4096


def _put_boxes(group: zarr.Group, boxes: SceneBoxes, frames: int) -> None:
    """Write the box arrays of a scene (rows chunked by 4096; a zero-box scene still gets them)."""
    n = len(boxes.boxes)
    if np.shape(boxes.boxes) != (n, len(BOX_COLUMNS)) or np.shape(boxes.offsets) != (frames + 1,):
        raise ValueError(f"boxes must be (N, {len(BOX_COLUMNS)}) with offsets (T + 1,), got "
                         f"{np.shape(boxes.boxes)} and {np.shape(boxes.offsets)}")
    if boxes.offsets[0] != 0 or boxes.offsets[-1] != n or np.any(np.diff(boxes.offsets) < 0):
        raise ValueError("box offsets must rise from 0 to the number of boxes")
    for key, data, dtype in (("boxes", boxes.boxes, np.float32),
                             ("box_instance", boxes.instance, np.int32),
                             ("box_category", boxes.category, np.int16),
                             ("box_points", boxes.points, np.int32)):
        data = np.asarray(data, dtype=dtype)
        arr = group.create_array(key, shape=data.shape, dtype=dtype,
                                 chunks=(min(_BOX_CHUNK, max(n, 1)), *data.shape[1:]),
                                 **_ARRAY_OPTIONS)
        if n:
            arr[...] = data
    offsets = np.asarray(boxes.offsets, dtype=np.int64)
    arr = group.create_array("box_offsets", shape=offsets.shape, dtype=np.int64,
                             chunks=offsets.shape, **_ARRAY_OPTIONS)
    arr[...] = offsets
    group.attrs.update({"box_instances": list(boxes.instances),
                        "box_categories": list(boxes.categories),
                        "box_columns": list(BOX_COLUMNS)})


def store_identity(store: OgmStore) -> dict:
    """What tells one build of a store from another, for records that must not mix builds (a
    training run folder, a reader's check that nothing was rebuilt under it).

    :return: ``{"path", "store_id", "created", "grid", "build_sha256"}``: the resolved path, the
        id written at creation (None for stores made before it existed), the creation time, the
        grid, and the sha256 of the recorded build options (None without a record).
    """
    attrs = store.attrs
    build = attrs.get("build")
    return {"path": str(Path(store.path).resolve()), "store_id": attrs.get("store_id"),
            "created": attrs.get("created"), "grid": attrs.get("grid"),
            "build_sha256": None if build is None else hashlib.sha256(
                json.dumps(build, sort_keys=True).encode()).hexdigest()}


@dataclass(frozen=True)
class ChunkDamage:
    """One damaged chunk found by :func:`verify_store`."""

    scene: str
    array: str
    first_row: int   # first frame (or box row) of the chunk
    last_row: int
    what: str        # "missing chunk file ...", "damaged chunk (...)", "unreadable metadata ..."

    def __str__(self) -> str:
        rows = "rows" if self.array.startswith("box") else "frames"
        return f"scene {self.scene!r}, array {self.array!r}, {rows} {self.first_row}-" \
               f"{self.last_row}: {self.what}"


def verify_store(store: OgmStore, progress: bool = False) -> tuple[list[ChunkDamage], dict]:
    """Read every chunk of every complete scene; return the damaged ones and counts.

    :return: (damage, {"scenes", "chunks", "scenes_without_checksums"}).
    """
    from tqdm import tqdm

    damage: list[ChunkDamage] = []
    counts = {"scenes": 0, "chunks": 0, "scenes_without_checksums": 0}
    for name in tqdm(store.scene_names(), desc="verify", unit="scene", disable=not progress):
        scene = store.scene(name)
        counts["scenes"] += 1
        counts["scenes_without_checksums"] += not scene.has_checksums
        for key in scene.array_keys():
            try:
                arr = scene.array(key)
            except StoreError as exc:
                damage.append(ChunkDamage(name, key, 0, -1, str(exc).split(": ", 1)[-1]))
                continue
            step = arr.chunks[0] if arr.ndim else 1
            counts["chunks"] += int(np.prod(arr._array.cdata_shape))
            for row, what in arr.damaged_chunks():
                damage.append(ChunkDamage(name, key, row, min(row + step, len(arr)) - 1, what))
    return damage, counts


def store_summary(store: OgmStore) -> dict:
    """Scenes and frames per split, incomplete scene count and bytes on disk."""
    splits: dict[str, dict[str, int]] = {}
    for name in store.scene_names():
        scene = store.scene(name)
        row = splits.setdefault(scene.split, {"scenes": 0, "frames": 0})
        row["scenes"] += 1
        row["frames"] += scene.num_frames
    incomplete = len(store.scene_names(complete_only=False)) - sum(r["scenes"] for r in splits.values())
    size = sum(p.stat().st_size for p in Path(store.path).rglob("*") if p.is_file())
    return {"splits": splits, "incomplete": incomplete, "bytes": size}
