"""Where a build's time goes: wall seconds per stage of a scene, always measured, merged per run.

:func:`~ogmbench.data.build.build_scene` runs each scene under a :class:`StageClock`; the code of
a stage marks itself with ``with stage("ground"):`` (:func:`stage`), wherever it lives (the
plausibility checks inside each source's reader, the segmenter and the ray cast inside
:func:`~ogmbench.data.occupancy.sweep_measurement`), so no function signature carries a clock.
Outside a clock (tests, ``bench ground``) :func:`stage` is a no-op.

Stages are exclusive: a stage entered inside another (``plausibility`` inside ``read``) pauses
the outer one, so the seconds of all stages add up to at most the scene's wall time; the rest
(listing the frames, the memory check, the uint8 encoding's bookkeeping) is ``other`` in
:class:`StageProfile`. The cost is two ``time.perf_counter`` calls per stage entered, about
ten stages per sweep: microseconds against milliseconds of work.

``ogmbench build-grids --profile`` prints :meth:`StageProfile.table` of the run.
"""
from __future__ import annotations

import contextvars
import time
from dataclasses import dataclass

#: The stages of one scene, in pipeline order (docs/build.md, "What one scene goes through").
STAGES = (
    "open",          # the source opens the scene: devkit import and tables in a fresh worker, sweep list
    "read",          # a sweep's points from disk (or a TFRecord's range images, decoded)
    "plausibility",  # check_sweep: could the sensor have produced these values?
    "select",        # drop non-finite, close and ego-body returns; sensor -> ego frame
    "ground",        # ground segmentation in the sensor frame
    "ray cast",      # the inverse sensor model: one measurement grid
    "fusion",        # warp, decay, combine; the fused probabilities as uint8 for emitted frames
    "camera",        # each channel's nearest image decoded and resized to the grid
    "map",           # the map layers rasterized once per scene, sampled per frame
    "boxes",         # the ground-truth boxes of emitted sweeps, their points, packed for the store
    "write",         # the Zarr arrays of the scene, compressed and written
)

_ACTIVE: contextvars.ContextVar["StageClock | None"] = contextvars.ContextVar(
    "ogmbench_stage_clock", default=None)


class _Stage:
    """``with clock.stage(name):`` (a class, not a generator: entered thousands of times)."""

    __slots__ = ("clock", "name")

    def __init__(self, clock: "StageClock", name: str):
        self.clock = clock
        self.name = name

    def __enter__(self) -> None:
        self.clock.enter(self.name)

    def __exit__(self, *exc) -> None:
        self.clock.leave()


class _NoStage:
    __slots__ = ()

    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc) -> None:
        return None


_NO_STAGE = _NoStage()


class StageClock:
    """Exclusive wall seconds per stage (:data:`STAGES`) of one scene's build.

    ``seconds[name]`` grows by the time spent in ``name`` and not in a stage entered inside it.
    """

    __slots__ = ("seconds", "_stack", "_mark")

    def __init__(self) -> None:
        self.seconds: dict[str, float] = dict.fromkeys(STAGES, 0.0)
        self._stack: list[str] = []
        self._mark = 0.0

    def enter(self, name: str) -> None:
        if name not in self.seconds:
            raise ValueError(f"unknown build stage {name!r} (one of {', '.join(STAGES)})")
        now = time.perf_counter()
        if self._stack:  # the outer stage pauses
            self.seconds[self._stack[-1]] += now - self._mark
        self._stack.append(name)
        self._mark = now

    def leave(self) -> None:
        now = time.perf_counter()
        self.seconds[self._stack.pop()] += now - self._mark
        self._mark = now  # the outer stage, if any, resumes now

    def stage(self, name: str) -> _Stage:
        """Context manager: the block's time counts for ``name``."""
        return _Stage(self, name)

    def active(self) -> "_Activation":
        """Context manager: :func:`stage` calls in the block (at any depth) count on this clock."""
        return _Activation(self)


class _Activation:
    __slots__ = ("clock", "_token")

    def __init__(self, clock: StageClock):
        self.clock = clock
        self._token = None

    def __enter__(self) -> StageClock:
        self._token = _ACTIVE.set(self.clock)
        return self.clock

    def __exit__(self, *exc) -> None:
        _ACTIVE.reset(self._token)


def stage(name: str) -> _Stage | _NoStage:
    """``with stage("ground"):`` counts the block on the active :class:`StageClock`, if any."""
    clock = _ACTIVE.get()
    return _NO_STAGE if clock is None else _Stage(clock, name)


@dataclass(frozen=True)
class StageRow:
    """One line of a :class:`StageProfile`: a stage's seconds summed over scenes (and workers),
    and its share of the workers' total."""

    stage: str
    seconds: float
    share: float


@dataclass(frozen=True)
class StageProfile:
    """Per-stage time of a build run.

    :param rows: one per stage of :data:`STAGES`, in that order, then ``other`` (the scenes' wall
        time in no stage).
    :param scene_seconds: the scenes' wall time summed (what the worker processes spent in
        :func:`~ogmbench.data.build.build_scene`); every row's seconds add up to it.
    :param wall_seconds: the run's wall time (listing scenes, preparing the store, the pool).
    :param scenes, frames, sweeps: what the built scenes held.
    """

    rows: tuple[StageRow, ...]
    scene_seconds: float
    wall_seconds: float
    scenes: int
    frames: int
    sweeps: int

    def seconds(self, name: str) -> float:
        """Seconds of one stage (or ``other``)."""
        return next(r.seconds for r in self.rows if r.stage == name)

    def table(self) -> str:
        """The profile as text: stage, seconds, share, milliseconds per frame."""
        per = max(self.frames, 1)
        lines = [f"{'stage':<13} {'seconds':>9} {'share':>7} {'ms/frame':>9}"]
        for r in self.rows:
            lines.append(f"{r.stage:<13} {r.seconds:>9.3f} {100 * r.share:>6.1f}% "
                         f"{1e3 * r.seconds / per:>9.2f}")
        lines.append(f"{'scenes total':<13} {self.scene_seconds:>9.3f} {100.0:>6.1f}% "
                     f"{1e3 * self.scene_seconds / per:>9.2f}")
        lines.append(f"{self.scenes} scenes, {self.frames} frames, {self.sweeps} sweeps; "
                     f"run wall time {self.wall_seconds:.3f} s (seconds above are summed over "
                     "the worker processes)")
        return "\n".join(lines)


def stage_profile(stage_seconds: list[dict[str, float]], scene_seconds: list[float],
                  wall_seconds: float, frames: int = 0, sweeps: int = 0) -> StageProfile:
    """Merge the per-scene stage seconds of a run into one :class:`StageProfile`.

    :param stage_seconds: one ``{stage: seconds}`` per built scene (``StageClock.seconds``).
    :param scene_seconds: the wall time of each of those scenes.
    """
    total = {name: 0.0 for name in STAGES}
    for seconds in stage_seconds:
        for name, value in seconds.items():
            total[name] = total.get(name, 0.0) + value
    scene_total = float(sum(scene_seconds))
    # the remainder is never negative: the stages are exclusive and inside the scene's clock
    total["other"] = max(scene_total - sum(total.values()), 0.0)
    share = scene_total if scene_total > 0 else 1.0
    rows = tuple(StageRow(name, value, value / share) for name, value in total.items())
    return StageProfile(rows, scene_total, float(wall_seconds), len(scene_seconds), frames, sweeps)
