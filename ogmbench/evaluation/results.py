"""The results of one evaluation run as a type: written by the evaluator, read by attribute.

``Results.to_json`` / ``Results.from_json`` are the only way results reach a file and come back;
the leaderboard, the figures and the demo read fields by attribute (``run.metrics.best_of_k
.IS["IS_5->30"].mean``), never through string key paths. Reading validates the file: a missing
field or a value of the wrong type is a ``ResultsFormatError`` naming the file and the field
(e.g. ``r.json: metrics.best_of_k.IS.IS_5->30.mean is not a number ('abc')``).

Format version 3 (this one) added the agent metrics (``Summary.agents``, ``Protocol
.agent_metrics``; None when the store has no ground-truth boxes). Version 2 files are read as they
are, without agent metrics. Version 2 had added the missing-class rates, the per-class parts per
horizon under one key, and scene-bootstrap standard errors; files of version 1 are refused with
one line asking to re-run ``ogmbench evaluate`` (their standard errors were per-window and not
comparable).
The JSON layout is documented in ``docs/evaluation.md`` ("Results JSON").
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from ogmbench.errors import OgmbenchError
from ogmbench.outputs import write_atomic

RESULTS_FORMAT = "ogmbench-results"
RESULTS_FORMAT_VERSION = 3
READABLE_VERSIONS = (2, 3)  # 2: no agent metrics
IS_CLASSES = ("occupied", "occluded", "free")  # = ogmbench.evaluation.metrics.CLASS_NAMES
AGENT_METRICS = ("moving_recall", "recall_static", "recall_slow", "recall_fast",
                 "agent_cell_recall", "static_cell_recall")  # = ogmbench.evaluation.agent_metrics.AGENT_METRICS


class ResultsFormatError(OgmbenchError, ValueError):
    """A results file that is not ogmbench results of the format this version reads."""


# --------------------------------------------------------------------------------------------
# Field checks: one line naming the file and the dotted field
# --------------------------------------------------------------------------------------------

class _Reader:
    """Typed access to a parsed JSON dict that names the file and field in every error."""

    def __init__(self, data: Any, where: str, source: str):
        self.data, self.where, self.source = data, where, source
        if not isinstance(data, dict):
            self.fail(f"{where or 'the file'} is not an object")

    def fail(self, message: str):
        raise ResultsFormatError(f"{self.source}: {message}")

    def _path(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def raw(self, key: str) -> Any:
        if key not in self.data:
            self.fail(f"{self._path(key)} is missing")
        return self.data[key]

    def sub(self, key: str) -> "_Reader":
        return _Reader(self.raw(key), self._path(key), self.source)

    def number(self, key: str, optional: bool = False) -> float | None:
        value = self.raw(key)
        if value is None and optional:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            self.fail(f"{self._path(key)} is not a number ({value!r})")
        return float(value)

    def integer(self, key: str, optional: bool = False) -> int | None:
        value = self.raw(key)
        if value is None and optional:
            return None
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(f"{self._path(key)} is not an integer ({value!r})")
        return value

    def text(self, key: str, optional: bool = False) -> str | None:
        value = self.raw(key)
        if value is None and optional:
            return None
        if not isinstance(value, str):
            self.fail(f"{self._path(key)} is not a string ({value!r})")
        return value

    def flag(self, key: str) -> bool:
        value = self.raw(key)
        if not isinstance(value, bool):
            self.fail(f"{self._path(key)} is not true/false ({value!r})")
        return value

    def numbers(self, key: str, optional: bool = False) -> list[float] | None:
        value = self.raw(key)
        if value is None and optional:
            return None
        if not isinstance(value, list) or not all(
                v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)) for v in value):
            self.fail(f"{self._path(key)} is not a list of numbers")
        return [None if v is None else float(v) for v in value]

    def strings(self, key: str) -> list[str]:
        value = self.raw(key)
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            self.fail(f"{self._path(key)} is not a list of strings")
        return list(value)

    def mapping(self, key: str, optional: bool = False) -> dict | None:
        value = self.raw(key)
        if value is None and optional:
            return None
        if not isinstance(value, dict):
            self.fail(f"{self._path(key)} is not an object")
        return value


# --------------------------------------------------------------------------------------------
# The parts
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Stat:
    """A mean over windows with its standard errors.

    :param se: scene-level (block) bootstrap standard error (None with fewer than 2 scenes).
    :param se_iid: std / sqrt(n) treating windows as independent (too small: windows overlap).
    :param n: windows counted (finite values).
    :param scenes: scenes those windows come from.
    """

    mean: float | None
    se: float | None
    se_iid: float | None
    n: int
    scenes: int

    @classmethod
    def read(cls, r: _Reader) -> "Stat":
        return cls(mean=r.number("mean", optional=True), se=r.number("se", optional=True),
                   se_iid=r.number("se_iid", optional=True), n=r.integer("n"),
                   scenes=r.integer("scenes"))


@dataclass(frozen=True)
class AccStat(Stat):
    """Acc at one future frame; windows whose truth has no occupied cell are ``left_out``."""

    left_out: int = 0
    frame: int = 0

    @classmethod
    def read(cls, r: _Reader) -> "AccStat":
        base = Stat.read(r)
        return cls(**asdict(base), left_out=r.integer("left_out"), frame=r.integer("frame"))


@dataclass(frozen=True)
class Curve:
    """Mean IS per future frame with its bootstrap standard error."""

    frame: list[int]
    seconds: list[float]
    mean: list[float]
    se: list[float] | None

    @classmethod
    def read(cls, r: _Reader) -> "Curve":
        frames = r.numbers("frame")
        return cls(frame=[int(f) for f in frames], seconds=r.numbers("seconds"),
                   mean=r.numbers("mean"), se=r.numbers("se", optional=True))


@dataclass(frozen=True)
class AgentSummary:
    """Agent metrics of one selection (definitions in ``docs/evaluation.md``, "Agent metrics").

    :param horizons: ``{metric: {"5->15": Stat, "5->30": Stat}}``: per window the metric pooled
        over future frames 1..h (agents kept / agents scored; cells recalled / truth cells),
        then the mean over windows (windows with nothing to score left out).
    :param per_frame: ``{metric: [mean over windows per future frame]}`` (None: nothing scored).
    :param scored: agent-frames scored over frames 1..F of all windows, per speed group
        (``static``, ``slow``, ``fast``), and the moving ones (``moving`` = slow + fast).
    """

    horizons: dict[str, dict[str, Stat]]
    per_frame: dict[str, list[float | None]]
    scored: dict[str, int]

    @classmethod
    def read(cls, r: _Reader) -> "AgentSummary":
        hr, pr, sr = r.sub("horizons"), r.sub("per_frame"), r.sub("scored")
        return cls(horizons={m: {k: Stat.read(hr.sub(m).sub(k)) for k in hr.sub(m).data}
                             for m in AGENT_METRICS},
                   per_frame={m: pr.numbers(m) for m in AGENT_METRICS},
                   scored={g: sr.integer(g) for g in ("static", "slow", "fast", "moving")})


@dataclass(frozen=True)
class Summary:
    """Scores of one selection of samples (best-of-K or the mean over samples).

    :param IS: ``{"IS_5->15": Stat, ...}``, mean IS over future frames 1..h.
    :param IS_parts: ``{class: {"IS_5->15": Stat, ...}}``, the per-class parts (they add up to IS).
    :param missing_class_rate: ``{class: {"IS_5->15": rate}}``: the fraction of predicted frames
        1..h (over all windows) in which no cell has that class.
    :param missing_class_per_frame: ``{class: [rate per future frame]}``.
    """

    IS: dict[str, Stat]
    Acc: AccStat
    IS_parts: dict[str, dict[str, Stat]]
    missing_class_rate: dict[str, dict[str, float]]
    IS_per_frame: Curve
    IS_parts_per_frame: dict[str, list[float]]
    missing_class_per_frame: dict[str, list[float]]
    agents: AgentSummary | None = None

    @classmethod
    def read(cls, r: _Reader) -> "Summary":
        is_r = r.sub("IS")
        parts_r, missing_r = r.sub("IS_parts"), r.sub("missing_class_rate")
        ppf_r, mpf_r = r.sub("IS_parts_per_frame"), r.sub("missing_class_per_frame")
        keys = list(is_r.data)
        return cls(
            IS={k: Stat.read(is_r.sub(k)) for k in keys},
            Acc=AccStat.read(r.sub("Acc")),
            IS_parts={c: {k: Stat.read(parts_r.sub(c).sub(k)) for k in keys} for c in IS_CLASSES},
            missing_class_rate={c: {k: missing_r.sub(c).number(k) for k in keys}
                                for c in IS_CLASSES},
            IS_per_frame=Curve.read(r.sub("IS_per_frame")),
            IS_parts_per_frame={c: ppf_r.numbers(c) for c in IS_CLASSES},
            missing_class_per_frame={c: mpf_r.numbers(c) for c in IS_CLASSES},
            agents=(AgentSummary.read(r.sub("agents")) if r.data.get("agents") is not None
                    else None))


@dataclass(frozen=True)
class Metrics:
    best_of_k: Summary
    sample_mean: Summary

    def select(self, selection: str) -> Summary:
        if selection not in ("best_of_k", "sample_mean"):
            raise ValueError(f"selection must be best_of_k or sample_mean, got {selection!r}")
        return getattr(self, selection)


@dataclass(frozen=True)
class ModelInfo:
    name: str
    stochastic: bool
    inputs: list[str]
    parameters: int | None
    config: dict
    checkpoint: str | None
    checkpoint_sha256: str | None
    # the frame, fill, speeds and calibration it ran under (ogmbench.models.frames
    # .describe_protocol); None in results written before the protocol was recorded
    forecast_protocol: dict | None = None

    @classmethod
    def read(cls, r: _Reader) -> "ModelInfo":
        return cls(name=r.text("name"), stochastic=r.flag("stochastic"), inputs=r.strings("inputs"),
                   parameters=r.integer("parameters", optional=True), config=r.mapping("config"),
                   checkpoint=r.text("checkpoint", optional=True),
                   checkpoint_sha256=r.text("checkpoint_sha256", optional=True),
                   forecast_protocol=r.mapping("forecast_protocol", optional=True)
                   if "forecast_protocol" in r.data else None)


@dataclass(frozen=True)
class StoreInfo:
    path: str
    attrs: dict
    grid: dict
    scenes: list[str]

    @classmethod
    def read(cls, r: _Reader) -> "StoreInfo":
        return cls(path=r.text("path"), attrs=r.mapping("attrs"), grid=r.mapping("grid"),
                   scenes=r.strings("scenes"))


@dataclass(frozen=True)
class Protocol:
    past: int
    future: int
    stride: int
    is_horizons: list[int]
    acc_frame: int
    samples_requested: int
    K: int
    selection: str
    occupied_threshold: float
    free_threshold: float
    empty_class_rule: str
    max_windows: int | None
    batch_size: int
    seed: int
    bootstrap_resamples: int
    agent_metrics: dict | None = None   # thresholds of the agent metrics; None: not computed

    @classmethod
    def read(cls, r: _Reader) -> "Protocol":
        ints = ("past", "future", "stride", "acc_frame", "samples_requested", "K", "batch_size",
                "seed", "bootstrap_resamples")
        return cls(**{k: r.integer(k) for k in ints},
                   is_horizons=[int(h) for h in r.numbers("is_horizons")],
                   selection=r.text("selection"),
                   occupied_threshold=r.number("occupied_threshold"),
                   free_threshold=r.number("free_threshold"),
                   empty_class_rule=r.text("empty_class_rule"),
                   max_windows=r.integer("max_windows", optional=True),
                   agent_metrics=(r.mapping("agent_metrics", optional=True)
                                  if "agent_metrics" in r.data else None))


@dataclass(frozen=True)
class WindowsInfo:
    count: int
    scenes: int
    sha256: str
    acc_counted: int
    acc_left_out: int

    @classmethod
    def read(cls, r: _Reader) -> "WindowsInfo":
        return cls(count=r.integer("count"), scenes=r.integer("scenes"), sha256=r.text("sha256"),
                   acc_counted=r.integer("acc_counted"), acc_left_out=r.integer("acc_left_out"))


@dataclass(frozen=True)
class Latency:
    """``predict`` wall time of a batch divided by its windows, ms (first batch left out)."""

    median: float
    p90: float
    batches_timed: int
    first_batch_excluded: bool
    batch_size: int
    device: str
    note: str = "predict() wall time of a batch divided by its windows"

    @classmethod
    def read(cls, r: _Reader) -> "Latency":
        return cls(median=r.number("median"), p90=r.number("p90"),
                   batches_timed=r.integer("batches_timed"),
                   first_batch_excluded=r.flag("first_batch_excluded"),
                   batch_size=r.integer("batch_size"), device=r.text("device"), note=r.text("note"))


@dataclass(frozen=True)
class Timing:
    total_s: float
    predict_s: float
    metric_s: float
    windows_per_s: float | None

    @classmethod
    def read(cls, r: _Reader) -> "Timing":
        return cls(total_s=r.number("total_s"), predict_s=r.number("predict_s"),
                   metric_s=r.number("metric_s"),
                   windows_per_s=r.number("windows_per_s", optional=True))


# --------------------------------------------------------------------------------------------
# The whole run
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Results:
    """One evaluation run (see ``docs/evaluation.md``, "Results JSON", for every field).

    ``per_window`` holds per-window lists (``scene``, ``start``, ``best_sample``,
    ``IS_5->15_best``, ..., ``sample_scores``); ``machine`` and ``command`` record where and how
    the run was made.
    """

    created: str
    label: str
    model: ModelInfo
    store: StoreInfo
    split: str
    protocol: Protocol
    windows: WindowsInfo
    metrics: Metrics
    latency_ms_per_window: Latency
    timing: Timing
    per_window: dict
    ogmbench_version: str
    machine: dict
    command: list[str] | None = None
    # displacement errors of the model's motion field (ogmbench.models.motion.DisplacementErrors
    # .summary()); None for a model without one or a store without boxes
    motion: dict | None = None
    # a shard's run (``ogmbench.evaluation.shards``): which shard, and the scored arrays a merge needs;
    # None for a whole run
    shard: dict | None = None
    format: str = RESULTS_FORMAT
    format_version: int = RESULTS_FORMAT_VERSION
    source: str | None = field(default=None, compare=False)  # file it was read from

    @property
    def is_keys(self) -> list[str]:
        """``IS_P->h`` names of the run's horizons, in order."""
        return list(self.metrics.best_of_k.IS)

    def to_dict(self) -> dict:
        """Plain JSON-ready dict; NaN/inf become None (strict JSON has no NaN)."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "source"}
        return _finite(_plain(out))

    def to_json(self, path: str | Path) -> Path:
        """Write as JSON atomically (a crash never leaves half a file)."""
        path = Path(path)
        if path.is_dir():
            raise ResultsFormatError(f"{path}: is a folder; give a results file name")
        return write_atomic(path, json.dumps(self.to_dict(), indent=1, allow_nan=False))

    @classmethod
    def from_dict(cls, data: Any, source: str = "results") -> "Results":
        """Check and convert a parsed results JSON.

        :raises ResultsFormatError: one line naming ``source`` and the field at fault.
        """
        r = _Reader(data, "", source)
        if data.get("format") != RESULTS_FORMAT:
            r.fail(f"not an ogmbench results file (no 'format': {RESULTS_FORMAT!r})")
        version = data.get("format_version")
        if version not in READABLE_VERSIONS:
            import ogmbench
            r.fail(f"results format version {version!r}; this ogmbench {ogmbench.__version__} "
                   f"reads versions {', '.join(map(str, READABLE_VERSIONS))} "
                   "(re-run `ogmbench evaluate`)")
        metrics = r.sub("metrics")
        command = r.raw("command")
        if command is not None and not (isinstance(command, list)
                                        and all(isinstance(c, str) for c in command)):
            r.fail("command is not a list of strings")
        return cls(created=r.text("created"), label=r.text("label"),
                   model=ModelInfo.read(r.sub("model")), store=StoreInfo.read(r.sub("store")),
                   split=r.text("split"), protocol=Protocol.read(r.sub("protocol")),
                   windows=WindowsInfo.read(r.sub("windows")),
                   metrics=Metrics(best_of_k=Summary.read(metrics.sub("best_of_k")),
                                   sample_mean=Summary.read(metrics.sub("sample_mean"))),
                   latency_ms_per_window=Latency.read(r.sub("latency_ms_per_window")),
                   timing=Timing.read(r.sub("timing")), per_window=r.mapping("per_window"),
                   ogmbench_version=r.text("ogmbench_version"), machine=r.mapping("machine"),
                   command=command, motion=_motion(r, data),
                   shard=r.mapping("shard") if data.get("shard") is not None else None,
                   format_version=version, source=source)

    @classmethod
    def from_json(cls, path: str | Path) -> "Results":
        """Read and check a results file (see ``from_dict``)."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise ResultsFormatError(f"{path}: results file not found") from None
        except IsADirectoryError:
            raise ResultsFormatError(f"{path}: is a folder, not a results file") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ResultsFormatError(f"{path}: not a JSON results file ({type(exc).__name__})") \
                from None
        return cls.from_dict(data, str(path))


def _motion(r: _Reader, data: dict) -> dict | None:
    """The optional ``motion`` block: None, or an object with the model's and zero motion's
    mean and median per speed group (numbers or null)."""
    if data.get("motion") is None:
        return None
    m = r.sub("motion")
    m.number("horizon_s")
    for side in ("model", "zero_motion"):
        groups = m.sub(side)
        for name in ("static", "slow", "fast"):
            g = groups.sub(name)
            g.number("mean", optional=True)
            g.number("median", optional=True)
    return dict(data["motion"])


def _plain(value: Any) -> Any:
    if hasattr(value, "__dataclass_fields__"):
        return {f.name: _plain(getattr(value, f.name)) for f in fields(value)}
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value
