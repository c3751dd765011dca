"""What every source adapter hands to the build pipeline.

A source (nuScenes, Waymo, a directory of point clouds, ...) is described by a small picklable
config, so that worker processes and Ray tasks can each open it themselves. It lists its scenes
as :class:`SceneInfo`; :meth:`Source.open_scene` gives a :class:`SceneReader` that yields the
scene's LiDAR sweeps in time order at the sensor's own rate, the camera images, and a map
rasterizer. Everything after that (ground segmentation, ray casting, fusion, 10 Hz emission,
camera resize, the store) is shared by all sources.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Callable, Protocol

import numba as nb
import numpy as np

from ogmbench.data.stages import stage
from ogmbench.grid import GridSpec

from ogmbench.errors import FrameError, SourceError  # noqa: F401  (re-exported: the sources raise them)


@dataclass(frozen=True)
class SceneInfo:
    """A scene as listed by a source: enough to open it in another process."""

    name: str
    split: str
    location: str = ""
    key: str = ""          # source-specific handle (a scene token, a file path)


@dataclass
class LidarSweep:
    """One LiDAR sweep.

    :param timestamp_us: sweep time, microseconds.
    :param points: <np.float32: 3+, n> returns in the SENSOR frame (x, y, z, ...), or a callable
        returning them (so the pipeline can read lazily and count read failures per sweep).
    :param ego_from_sensor: <np.float64: 4, 4> sensor calibration.
    :param global_from_ego: <np.float64: 4, 4> ego pose at the sweep time.
    :param path: the file the points come from, for messages.
    """

    timestamp_us: int
    points: np.ndarray | Callable[[], np.ndarray]
    ego_from_sensor: np.ndarray
    global_from_ego: np.ndarray
    path: str = ""
    boxes: Callable[[], "AgentBoxes"] | None = None

    def load_points(self) -> np.ndarray:
        return self.points() if callable(self.points) else self.points

    def load_boxes(self) -> "AgentBoxes | None":
        """The ground-truth boxes at this sweep, or None where the source has no boxes."""
        return None if self.boxes is None else self.boxes()


@dataclass(frozen=True)
class AgentBoxes:
    """Ground-truth agent boxes at one sweep, in that sweep's EGO frame (the grid's frame: x
    forward, y left, metres). ``boxes`` of a :class:`LidarSweep` returns one.

    :param center: <np.float64: n, 3> box centre.
    :param size: <np.float64: n, 3> length (along ``yaw``), width, height.
    :param yaw: <np.float64: n> heading of the length axis, radians counter-clockwise from x.
    :param velocity: <np.float64: n, 2> ground-relative velocity in the ego axes, m/s (NaN where
        the source cannot tell).
    :param category: n category names as the source spells them.
    :param instance: n instance ids, the same for one agent in every sweep of the scene.
    """

    center: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    category: tuple[str, ...]
    instance: tuple[str, ...]

    def __post_init__(self) -> None:
        n = len(self.instance)
        shapes = {"center": (n, 3), "size": (n, 3), "yaw": (n,), "velocity": (n, 2)}
        for name, shape in shapes.items():
            if np.shape(getattr(self, name)) != shape:
                raise FrameError(f"AgentBoxes.{name} has shape {np.shape(getattr(self, name))}, "
                                 f"expected {shape}", reason="implausible")
        if len(self.category) != n:
            raise FrameError("AgentBoxes: one category per box", reason="implausible")

    def __len__(self) -> int:
        return len(self.instance)

    @classmethod
    def empty(cls) -> "AgentBoxes":
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2)), (), ())


@dataclass
class CameraImage:
    """One camera image: timestamp and a loader returning <np.uint8: h, w, 3> RGB."""

    timestamp_us: int
    channel: str
    load: Callable[[], np.ndarray]
    path: str = ""


class SceneReader(Protocol):
    info: SceneInfo

    def sweeps(self) -> list[LidarSweep]:
        """All LiDAR sweeps of the scene in time order (points may load lazily)."""

    def camera_images(self, channel: str, min_size: tuple[int, int] | None = None
                      ) -> list[CameraImage]:
        """All images of one camera channel in time order (empty if the channel is absent).

        ``min_size`` (rows, cols): the loaders may decode at a reduced scale (JPEG DCT scaling)
        as long as the image stays at least this large; the pipeline only needs grid-sized RGB.
        """

    def map_rasterizer(self, grid: GridSpec, layers: tuple[str, ...]
                       ) -> Callable[[np.ndarray], np.ndarray] | None:
        """A function global_from_ego -> <np.uint8: n_layers, H, W> (0/1), or None without maps."""


def read_frame_bytes(path: str) -> bytes:
    """A per-frame file's bytes; FrameError (the build skips and counts it) naming the file if it
    cannot be read."""
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError as e:
        raise FrameError(f"{path}: cannot read: {e.strerror or e}") from None


class SweepsOnlyReader:
    """A :class:`SceneReader` of LiDAR sweeps alone: no cameras, no map (scans plus poses,
    KITTI sequences)."""

    def __init__(self, info: SceneInfo, sweeps: list[LidarSweep]):
        self.info = info
        self._sweeps = sweeps

    def sweeps(self) -> list[LidarSweep]:
        return list(self._sweeps)

    def camera_images(self, channel: str, min_size: tuple[int, int] | None = None
                      ) -> list[CameraImage]:
        return []

    def map_rasterizer(self, grid: GridSpec, layers: tuple[str, ...]
                       ) -> Callable[[np.ndarray], np.ndarray] | None:
        return None


class Source(Protocol):
    """A dataset on disk. Implementations are frozen dataclasses (picklable configs)."""

    name: str

    def scenes(self) -> list[SceneInfo]:
        ...

    def open_scene(self, info: SceneInfo) -> SceneReader:
        ...


def jpeg_reduction(height: int, width: int, min_size: tuple[int, int] | None) -> int:
    """Largest JPEG decode reduction in (1, 2, 4, 8) that keeps a height x width image at least
    ``min_size`` (rows, cols); 1 when a size is unknown (0) or no minimum is asked."""
    if not min_size or not height or not width:
        return 1
    for factor in (8, 4, 2):
        if height // factor >= min_size[0] and width // factor >= min_size[1]:
            return factor
    return 1


def decode_rgb(image: str | bytes, reduce: int, where: str) -> np.ndarray:
    """<np.uint8: h, w, 3> RGB of an image file (a path) or of encoded bytes (JPEG, PNG),
    decoded by OpenCV at 1/``reduce`` scale (1, 2, 4 or 8; JPEG DCT scaling).

    :raises FrameError: ``"<where>: image is missing or cannot be decoded"``.
    """
    import cv2

    flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}[reduce]
    if isinstance(image, str):
        bgr = cv2.imread(image, flag)
    else:
        bgr = cv2.imdecode(np.frombuffer(image, np.uint8), flag)
    if bgr is None:
        raise FrameError(f"{where}: image is missing or cannot be decoded")
    # the channel swap as OpenCV's copy, the same bytes as ``bgr[:, :, ::-1]`` copied, ~40x faster
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def hash_split(scene_name: str, fractions: tuple[float, float] = (0.7, 0.85)) -> str:
    """Deterministic split of a scene no official split lists (simulated or a user's own).

    ``u = int(sha256(name)[:8], 16) / 2**32``; train if u < 0.7, val if u < 0.85, else test.
    The same name always lands in the same split, whatever other scenes exist.
    """
    u = int(hashlib.sha256(scene_name.encode()).hexdigest()[:8], 16) / 2 ** 32
    if u < fractions[0]:
        return "train"
    if u < fractions[1]:
        return "val"
    return "test"


@dataclass(frozen=True)
class SweepLimits:
    """What a sweep of one format can hold; anything else means a damaged or foreign file.

    :param max_range_m: largest plausible |x|, |y|, |z| of a return in the sensor frame (well
        beyond the sensor's rated range: a return further away cannot come from it).
    :param intensity: (low, high) of the format's intensity values (row 3).
    :param rings: beam count where the format stores a ring index (row ``ring_row``), else None.
    :param ring_row: the row holding the ring index.
    """

    max_range_m: float
    intensity: tuple[float, float]
    rings: int | None = None
    ring_row: int = 4


def check_sweep(points: np.ndarray, path: str, limits: SweepLimits) -> None:
    """Raise :class:`FrameError` (reason ``"implausible"``, the message naming ``path`` and the
    first failed check) unless the sweep could have come from the sensor.

    :param points: <np.float32: k, n> rows x, y, z, intensity[, ...] in the sensor frame.

    Checks: intensity (and ring) values are finite, and x, y, z are finite for at least one
    return (single non-finite returns are dropped and counted later; a sweep with none left is
    damaged); every finite |x|, |y|, |z| <= ``max_range_m``; intensity within the format's range;
    the ring index a whole number in [0, rings). A file of random bytes fails them with
    overwhelming probability (half of all random float32 values exceed 1e19).

    Under a build's clock its time is the stage ``plausibility`` (:mod:`ogmbench.data.stages`).
    """
    with stage("plausibility"):
        pts = np.asarray(points)
        # One compiled pass over the values says "plausible" for almost every sweep; the NumPy
        # checks, which name the first failed check, run only where it does not.
        if not _surely_plausible(pts, limits):
            _check_sweep(pts, path, limits)


def _surely_plausible(pts: np.ndarray, limits: SweepLimits) -> bool:
    """True only where :func:`_check_sweep` passes ``pts`` (False may still pass: then it
    decides). Each limit is compared at its float32 and its float64 value, the stricter
    of the two, so the answer holds whichever precision NumPy compares in."""
    if pts.ndim != 2 or pts.shape[0] < 4 or pts.dtype not in (np.float32, np.float64) \
            or not pts.dtype.isnative:
        return False
    if pts.shape[1] == 0:
        return True

    def both(value: float, pick) -> float:
        return float(pick(float(value), float(np.float32(value))))

    rings = limits.rings if limits.rings is not None and pts.shape[0] > limits.ring_row else -1
    return bool(_plausible_kernel(pts, both(limits.max_range_m, min), both(limits.intensity[0], max),
                                  both(limits.intensity[1], min), rings, limits.ring_row))


@nb.njit(cache=True, nogil=True)
def _plausible_kernel(pts, max_range, lo, hi, rings, ring_row):  # pragma: no cover - numba
    """The checks of :func:`_check_sweep` in one pass: some coordinate finite, every finite
    ``|x|, |y|, |z| <= max_range``; intensity finite in ``[lo, hi]``; where ``rings >= 0``
    the ring row finite, whole and in ``[0, rings)``.

    :param pts: <np.float: k >= 4, n>. :return: whether every check holds.
    """
    n = pts.shape[1]
    any_finite = False
    for j in range(n):
        for r in range(3):
            v = np.float64(pts[r, j])
            if np.isfinite(v):
                any_finite = True
                if abs(v) > max_range:
                    return False
        q = np.float64(pts[3, j])
        if not np.isfinite(q) or q < lo or q > hi:
            return False
        if rings >= 0:
            g = np.float64(pts[ring_row, j])
            if not np.isfinite(g) or g < 0.0 or g >= rings or g != np.floor(g):
                return False
    return any_finite


def _check_sweep(points: np.ndarray, path: str, limits: SweepLimits) -> None:
    """:func:`check_sweep`'s checks in NumPy, raising for the first that fails."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[0] < 4:
        raise FrameError(f"{path}: implausible sweep: expected rows x, y, z, intensity, got "
                         f"shape {pts.shape}", reason="implausible")
    n = pts.shape[1]
    if n == 0:
        return
    xyz = pts[:3]
    finite = np.isfinite(xyz)
    if not finite.any():
        raise FrameError(f"{path}: implausible sweep: no finite coordinate in {n} points",
                         reason="implausible")
    far = np.abs(np.where(finite, xyz, 0)).max()
    if far > limits.max_range_m:
        raise FrameError(f"{path}: implausible sweep: a return {float(far):.3g} m from the "
                         f"sensor (this format's limit is {limits.max_range_m:g} m)",
                         reason="implausible")
    inten = pts[3]
    lo, hi = limits.intensity
    bad = ~np.isfinite(inten) | (inten < lo) | (inten > hi)
    if bad.any():
        raise FrameError(f"{path}: implausible sweep: {int(bad.sum())} of {n} intensities "
                         f"outside [{lo:g}, {hi:g}] (e.g. {float(inten[bad][0]):.3g})",
                         reason="implausible")
    if limits.rings is not None and pts.shape[0] > limits.ring_row:
        ring = pts[limits.ring_row]
        bad = ~np.isfinite(ring) | (ring < 0) | (ring >= limits.rings) | (ring != np.round(ring))
        if bad.any():
            raise FrameError(f"{path}: implausible sweep: {int(bad.sum())} of {n} ring indices "
                             f"are not whole numbers in [0, {limits.rings}) "
                             f"(e.g. {float(ring[bad][0]):.3g})", reason="implausible")
