"""The forecasting protocol every model gets: the frame it forecasts in, the fill, the ego-speed
samples and the calibration, as declared options (:class:`ForecastProtocol`) applied around
any forecaster by one wrapper (:class:`ProtocolForecaster`).

Two named protocols (:data:`PROTOCOLS`):

- ``"paper"``: every frame in its own ego frame, one speed, no calibration (the LOPR paper's:
  a model sees no pose and must learn the ego's motion from the grids alone);
- ``"compensated"``: the model forecasts in the last past ego frame, where the static world
  stands still. Its past grids are resampled into that frame by the past poses (``ego_pose``,
  past only), and each returned frame t is resampled into the ego frame extrapolated to t by
  constant velocity (``ogmbench.models.ego_motion``); the cells that come into view take the
  grid's edge value. Sample k of K moves the ego ``speed_scales[k % n]`` times as far (a prior
  over the ego's speed, spread evenly when K < n: :func:`sample_speeds`; a deterministic model
  then gives K samples and is scored best of K).

Calibration (``sharpness``, ``sharpness_end``, ``sharpness_frames``): a per-frame logit
temperature of the returned probabilities (:func:`sharpen`), chosen on val by
``ogmbench calibrate`` and applied in the model's own frame, before the move into the future
ego frames. The fields are plain constructor-config keys of a checkpoint: :func:`split_config`
takes them out of a config, so every checkpoint declares its protocol the same way.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch

from ogmbench.errors import OgmbenchError
from ogmbench.grid import GridSpec
from ogmbench.models.ego_motion import FILLS, MOTION_MODELS, future_poses, invert_poses, warp_frames

FRAMES = ("ego", "last_past")
FRAME_PERIOD_S = 0.1  # the windows are 10 Hz
# the compensated protocol's prior of ego speeds: 10 scales from 0.5x to 1.3x the extrapolated
# speed (LOPR's choice on val; the ego more often slows down than speeds up in 3 s)
SPEED_PRIOR = tuple(round(0.5 + 0.8 * i / 9, 4) for i in range(10))


class ProtocolError(OgmbenchError, ValueError):
    """A protocol field out of its range, or a protocol a model cannot take (re-raised by the
    registry as a ForecasterError)."""


@dataclass(frozen=True)
class ForecastProtocol:
    """How a forecaster's grids are framed, filled, sampled and calibrated (module docstring).

    :param frame: ``"ego"`` (each frame in its own ego frame) or ``"last_past"``.
    :param fill: ``ego_motion.FILLS``: what cells coming into view hold (``last_past`` only).
    :param ego_motion: ``ego_motion.MOTION_MODELS``: the extrapolation of the past poses.
    :param speed_scales: sample k moves the ego ``speed_scales[k % n]`` times as far.
    :param map_frame: the frame of the past map rasters a ``last_past`` model reads:
        ``"last_past"`` (resampled as the grids are) or ``"ego"`` (each past frame's own, as
        LOPR's shipped ``lopr-all`` was trained).
    :param sharpness: logit temperature of frame 1 (1: none).
    :param sharpness_end: with it set, frame t's temperature rises linearly from ``sharpness``
        at t = 1 to ``sharpness_end`` at t = ``sharpness_frames`` and is held after.
    """

    frame: str = "ego"
    fill: str = "edge"
    ego_motion: str = "cv"
    speed_scales: tuple[float, ...] = (1.0,)
    map_frame: str = "last_past"
    sharpness: float = 1.0
    sharpness_end: float | None = None
    sharpness_frames: int = 30

    def __post_init__(self) -> None:
        try:
            scales = tuple(float(v) for v in self.speed_scales)
            for name in ("sharpness", "sharpness_frames"):
                float(getattr(self, name))
            if self.sharpness_end is not None:
                float(self.sharpness_end)
        except (TypeError, ValueError):
            raise ProtocolError(f"speed_scales must be a list of numbers and sharpness, "
                                f"sharpness_end, sharpness_frames numbers; got "
                                f"{self.speed_scales!r}, {self.sharpness!r}, "
                                f"{self.sharpness_end!r}, {self.sharpness_frames!r}") from None
        object.__setattr__(self, "speed_scales", scales)
        if self.frame not in FRAMES or self.map_frame not in FRAMES:
            raise ProtocolError(f"frame and map_frame must be one of {FRAMES}, got "
                                f"{self.frame!r}, {self.map_frame!r}")
        if self.fill not in FILLS or self.ego_motion not in MOTION_MODELS:
            raise ProtocolError(f"fill must be one of {FILLS} and ego_motion one of "
                                f"{MOTION_MODELS}, got {self.fill!r}, {self.ego_motion!r}")
        if not self.speed_scales or not all(v > 0 for v in self.speed_scales):
            raise ProtocolError(f"speed_scales must be positive numbers, got {self.speed_scales}")
        if self.frame == "ego" and self.speed_scales != (1.0,):
            raise ProtocolError("speed_scales need frame='last_past' (an ego-frame forecast is "
                                "not moved by the ego's speed)")
        if not (self.sharpness > 0 and (self.sharpness_end is None or self.sharpness_end > 0)
                and self.sharpness_frames >= 1):
            raise ProtocolError(f"sharpness and sharpness_end must be > 0 and sharpness_frames "
                                f">= 1, got {self.sharpness}, {self.sharpness_end}, "
                                f"{self.sharpness_frames}")

    # -- what the leaderboard says of a row ------------------------------------------------------
    @property
    def calibration(self) -> str:
        """``"none"``, ``"constant"`` (one temperature) or ``"line"`` (rising per frame)."""
        if self.sharpness_end is not None and self.sharpness_end != self.sharpness:
            return "line"
        return "none" if self.sharpness == 1.0 else "constant"

    @property
    def name(self) -> str:
        """``"paper"`` (every frame in its own ego frame) or ``"compensated"`` (the last past
        frame, constant velocity, edge fill) by the frame set-up, else ``"custom"``; the
        speeds, the map frame and the calibration are columns of their own."""
        if self.frame == "ego":
            return "paper"
        compensated = PROTOCOLS["compensated"]
        if (self.fill, self.ego_motion) == (compensated.fill, compensated.ego_motion):
            return "compensated"
        return "custom"

    def samples_vary(self, model_stochastic: bool) -> str:
        """What the K samples of a row vary: ``"z"``, ``"ego speed"``, ``"z + ego speed"`` or
        ``"-"`` (one sample)."""
        speeds = len(self.speed_scales) > 1
        if model_stochastic:
            return "z + ego speed" if speeds else "z"
        return "ego speed" if speeds else "-"

    def to_config(self) -> dict:
        """The fields as checkpoint-config keys, those at their defaults left out."""
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value != f.default:
                out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    def with_calibration(self, sharpness: float, sharpness_end: float | None,
                         sharpness_frames: int) -> "ForecastProtocol":
        """This protocol with another sharpness line (``ogmbench calibrate``'s choice)."""
        return dataclasses.replace(self, sharpness=float(sharpness),
                                   sharpness_end=None if sharpness_end is None
                                   else float(sharpness_end),
                                   sharpness_frames=int(sharpness_frames))


PROTOCOLS = {
    "paper": ForecastProtocol(),
    "compensated": ForecastProtocol(frame="last_past", fill="edge", ego_motion="cv",
                                    speed_scales=SPEED_PRIOR),
}
PROTOCOL_KEYS = tuple(f.name for f in fields(ForecastProtocol))


def split_config(config: dict, model_keys=()) -> tuple[dict, ForecastProtocol]:
    """(the model's own constructor keywords, the protocol) of a checkpoint config.

    :param model_keys: the model constructor's own keywords: a protocol field's name that is
        also one of them (cv-warp's ``fill``) stays the model's.
    :raises ProtocolError: a protocol field out of range.
    """
    taken = [k for k in config if k in PROTOCOL_KEYS and k not in model_keys]
    own = {k: v for k, v in config.items() if k not in taken}
    return own, ForecastProtocol(**{k: config[k] for k in taken})


# --------------------------------------------------------------------------------------------
# Calibration
# --------------------------------------------------------------------------------------------

def sharpen(p: torch.Tensor, sharpness) -> torch.Tensor:
    """sigmoid(sharpness * logit(p)), p clipped to [1e-4, 1 - 1e-4] first; ``p`` itself when
    sharpness is 1.

    A model unsure of a cell returns a value between 0 and 1, below IS's occupied threshold
    (0.85). Sharpness > 1 pushes each cell away from 0.5 without moving the 0.5 boundary:
    symmetric (sharpen(1 - p) = 1 - sharpen(p)) and order-preserving.

    :param p: <float: ..., T, H, W> probabilities.
    :param sharpness: a float, or <float: T> one per frame (:func:`sharpness_schedule`).
    """
    if not torch.is_tensor(sharpness):
        if sharpness == 1.0:
            return p
    else:
        sharpness = sharpness.to(p)[:, None, None]                     # (T, 1, 1)
    eps = 1e-4
    return torch.sigmoid(sharpness * torch.logit(p.clamp(eps, 1.0 - eps)))


def sharpness_schedule(start: float, end: float | None, frames: int, horizon: int):
    """Per-frame sharpness of predicted frames 1..horizon, <torch.float64: horizon>: ``start``
    at frame 1, linear to ``end`` at frame ``frames``, held after it; ``start`` alone (a float)
    when ``end`` is None. Blur grows along a rollout, so a later frame may want more."""
    if end is None or end == start:
        return float(start)
    t = torch.arange(horizon, dtype=torch.float64)
    return start + (end - start) * torch.clamp(t / max(1, frames - 1), max=1.0)


# --------------------------------------------------------------------------------------------
# The frame path
# --------------------------------------------------------------------------------------------

def past_in_last_past_frame(ogm: np.ndarray, ego_pose: np.ndarray, grid: GridSpec,
                            fill: str) -> np.ndarray:
    """A batch's past grids, each resampled into its window's last past ego frame.

    :param ogm: <np.float32: B, P, H, W>, or map layers <np.float32: B, P, L, H, W>.
    :param ego_pose: <np.float: B, P, 3> the past poses in the last past frame.
    :return: an array of ``ogm``'s shape and dtype (frame P-1 unchanged).
    """
    src = np.asarray(ogm)
    out = np.empty_like(src)
    poses = np.asarray(ego_pose, np.float64)
    for i in range(len(src)):
        last_from_past = invert_poses(poses[i])   # where frame P-1 sits in each past frame
        if src.ndim == 4:
            warp_frames(np.ascontiguousarray(src[i]), last_from_past, grid, out[i], fill)
            continue
        for layer in range(src.shape[2]):  # map layers: one pose per frame, for every layer
            layer_out = np.empty((src.shape[1], *src.shape[3:]), src.dtype)
            warp_frames(np.ascontiguousarray(src[i, :, layer]), last_from_past, grid,
                        layer_out, fill)
            out[i, :, layer] = layer_out
    return out


def sample_speeds(speed_scales: tuple[float, ...], k: int) -> list[float]:
    """The speed scale of each of ``k`` samples: ``speed_scales[j % n]`` when ``k >= n``; for
    fewer samples than speeds, ``k`` of them spread evenly over the prior (centred), so that a
    small K still spans it rather than taking its first speeds only."""
    n = len(speed_scales)
    if k >= n:
        return [speed_scales[j % n] for j in range(k)]
    return [speed_scales[int((j + 0.5) * n / k)] for j in range(k)]


def future_from_last_past(frames: np.ndarray, ego_pose: np.ndarray, timestamp_us: np.ndarray,
                          grid: GridSpec, protocol: ForecastProtocol) -> np.ndarray:
    """Forecast frames in the last past frame, frame t moved into the ego frame extrapolated to
    t; sample k by its speed scale (:func:`sample_speeds`) times as far.

    :param frames: <np.float32: B, K, F, H, W>.
    :param ego_pose: <np.float: B, P, 3>; :param timestamp_us: <np.int64: B, P>.
    :return: <np.float32: B, K, F, H, W>.
    """
    b, k, f = frames.shape[:3]
    src = np.ascontiguousarray(frames, np.float32)
    out = np.empty_like(src)
    poses = np.asarray(ego_pose, np.float64)
    tau = FRAME_PERIOD_S * np.arange(1, f + 1)
    scales = sample_speeds(protocol.speed_scales, k)
    for i in range(b):
        for j in range(k):
            # tau scaled: the same arc travelled speed_scale times as fast
            target = future_poses(poses[i], timestamp_us[i], tau * scales[j],
                                  protocol.ego_motion)
            warp_frames(src[i, j], target, grid, out[i, j], protocol.fill)
    return out


class ProtocolForecaster:
    """A forecaster under a protocol: the frame path, the speed samples and the calibration
    around ``model`` (which keeps its own ``name``, weights and ``predict``).

    ``stochastic`` is True when the model is or when the protocol has several speeds (a
    deterministic model then gives K samples, one speed each); ``inputs`` add ``ego_pose``
    for ``frame="last_past"``; the model itself is given ``ego_pose`` only if it asks for it.
    Every other attribute is the model's.
    """

    def __init__(self, model: Any, protocol: ForecastProtocol, grid: GridSpec | None = None):
        if protocol.frame == "last_past" and "ego_pose" in model.inputs:
            raise ProtocolError(f"{model.name} reads the past poses and moves its forecast "
                                "itself; frame='last_past' would move it twice")
        self.model, self.protocol, self.grid = model, protocol, grid
        self.name = model.name
        moved = protocol.frame == "last_past"
        self.stochastic = bool(model.stochastic) or (moved and len(protocol.speed_scales) > 1)
        self.inputs = tuple(model.inputs) + (("ego_pose",) if moved and "ego_pose"
                                             not in model.inputs else ())

    def __getattr__(self, name: str):  # only for what this class does not define
        if name == "model":
            raise AttributeError(name)
        return getattr(self.model, name)

    def num_parameters(self) -> int | None:
        from ogmbench.models.registry import count_parameters  # the registry wraps models
        return count_parameters(self.model)

    def to(self, *args, **kwargs) -> "ProtocolForecaster":
        if hasattr(self.model, "to"):
            self.model.to(*args, **kwargs)
        return self

    def eval(self) -> "ProtocolForecaster":
        if hasattr(self.model, "eval"):
            self.model.eval()
        return self

    def _grid(self, h: int, w: int) -> GridSpec:
        grid = self.grid or GridSpec(h, w)
        return grid if grid.shape == (h, w) else GridSpec(h, w, grid.resolution)

    def model_batch(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """What the model itself is given: for ``last_past``, the past grids (and map) in the
        last past ego frame; ``ego_pose`` only if the model reads it."""
        if self.protocol.frame != "last_past":
            return batch
        grid = self._grid(*batch["ogm"].shape[-2:])
        poses = batch["ego_pose"].detach().cpu().numpy()
        out = dict(batch)
        ogm = batch["ogm"].detach().cpu().numpy().astype(np.float32, copy=False)
        out["ogm"] = torch.from_numpy(past_in_last_past_frame(ogm, poses, grid,
                                                              self.protocol.fill)
                                      ).to(batch["ogm"].device)
        if "map" in batch and self.protocol.map_frame == "last_past":
            out["map"] = torch.from_numpy(_map_in_last_past_frame(
                batch["map"].detach().cpu().numpy(), poses, grid)).to(batch["map"].device)
        if "ego_pose" not in self.model.inputs:
            out.pop("ego_pose")
        return out

    @torch.no_grad()
    def predict(self, batch: dict[str, torch.Tensor], horizon: int,
                num_samples: int = 1) -> torch.Tensor:
        """:return: <torch.float32: B, K, horizon, H, W>, K = num_samples if stochastic."""
        p = self.protocol
        pred = self.predict_in_model_frame(batch, horizon, num_samples)
        return self.finish(pred, batch, num_samples, sharpness_schedule(
            p.sharpness, p.sharpness_end, p.sharpness_frames, horizon))

    def predict_in_model_frame(self, batch: dict[str, torch.Tensor], horizon: int,
                               num_samples: int) -> torch.Tensor:
        """The model's own forecast, unsharpened, in its frame: <B, K_model, horizon, H, W>."""
        return self.model.predict(self.model_batch(batch), horizon,
                                  num_samples if self.model.stochastic else 1)

    def finish(self, pred: torch.Tensor, batch: dict[str, torch.Tensor], num_samples: int,
               sharpness) -> torch.Tensor:
        """A forecast of :meth:`predict_in_model_frame` sharpened by ``sharpness`` (a float or
        one per frame) and, for ``last_past``, moved into the future ego frames, one speed per
        sample: what :meth:`predict` returns (``ogmbench calibrate`` tries several
        ``sharpness`` on one forecast)."""
        pred = sharpen(pred, sharpness)
        p = self.protocol
        if p.frame != "last_past":
            return pred
        k = num_samples if self.stochastic else 1
        if pred.shape[1] != k:  # a deterministic model: one forecast, moved at each speed
            pred = pred[:, :1].expand(-1, k, -1, -1, -1)
        moved = future_from_last_past(pred.detach().cpu().numpy(),
                                      batch["ego_pose"].detach().cpu().numpy(),
                                      batch["timestamp_us"].detach().cpu().numpy(),
                                      self._grid(*pred.shape[-2:]), p)
        return torch.from_numpy(moved).to(pred.device)


def _map_in_last_past_frame(layers: np.ndarray, ego_pose: np.ndarray, grid: GridSpec
                            ) -> np.ndarray:
    """<np.uint8: B, P, L, H, W> map rasters resampled into the last past frame (bilinear,
    rounded; cells from outside a frame's grid hold the nearest edge cell, as the grids do)."""
    moved = past_in_last_past_frame(layers.astype(np.float32), ego_pose, grid, "edge")
    return np.clip(np.rint(moved), 0, 255).astype(np.uint8)


def apply_protocol(model: Any, protocol: ForecastProtocol, grid: GridSpec | None = None) -> Any:
    """``model`` itself under the paper protocol (nothing to do), else wrapped."""
    if protocol == ForecastProtocol():
        return model
    return ProtocolForecaster(model, protocol, grid)


def protocol_of(model: Any) -> ForecastProtocol:
    """The protocol a (possibly wrapped) forecaster runs under."""
    return getattr(model, "protocol", None) if isinstance(model, ProtocolForecaster) \
        else ForecastProtocol()


# --------------------------------------------------------------------------------------------
# Training in the last past frame (trainers only: the future poses are labels here)
# --------------------------------------------------------------------------------------------

def frames_into_last_past(frames: np.ndarray, global_from_ego: np.ndarray,
                          global_from_last: np.ndarray, grid: GridSpec, fill: str
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Frames of one window resampled into its last past ego frame by their TRUE poses, and the
    cells of that frame each of them sees.

    :param frames: <np.float32: n, H, W> probabilities.
    :param global_from_ego: <np.float: n, 4, 4> the frames' stored ego poses.
    :param global_from_last: <np.float: 4, 4> the last past frame's.
    :return: (<np.float32: n, H, W> resampled, <np.bool_: n, H, W> seen: all four interpolation
        neighbours inside the frame's grid; the rest holds ``fill``).
    """
    from ogmbench.models.windows import poses_in_last_frame

    rel = poses_in_last_frame(np.concatenate([np.asarray(global_from_ego, np.float64),
                                              np.asarray(global_from_last, np.float64)[None]]))
    # frame i sits at rel[i] in the last past frame, so the last past frame sits at inv(rel[i])
    last_from_frames = invert_poses(rel[:-1].astype(np.float64))
    src = np.ascontiguousarray(frames, np.float32)
    moved = warp_frames(src, last_from_frames, grid, np.empty_like(src), fill)
    ones = np.ones_like(src)
    # outside its grid the warp reads 0.5, so a cell with any neighbour outside is < 1
    seen = warp_frames(ones, last_from_frames, grid, np.empty_like(src), "unknown") > 0.999
    return moved, seen


class LastPastFrameBatches:
    """Training batches of a ``WindowDataset`` (built with ``ego_pose``) with every frame in its
    window's last past ego frame: ``past["ogm"]`` by the past poses, ``future["ogm"]`` by the
    true future poses (labels), and ``future["seen"]`` <np.bool_: B, F, H, W> the cells each
    future frame sees (a loss should skip the rest). Index it with a list of window indices,
    as the dataset itself."""

    def __init__(self, dataset, fill: str = "edge"):
        if not dataset.config.ego_pose:
            raise ProtocolError("LastPastFrameBatches needs windows read with ego_pose")
        self.dataset, self.fill = dataset, fill
        self.grid = dataset.grid

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, indices) -> dict:
        batch = self.dataset[list(indices)]
        p, f = self.dataset.config.past, self.dataset.config.future
        past = batch["past"]
        past["ogm"] = past_in_last_past_frame(past["ogm"], past["ego_pose"], self.grid, self.fill)
        future = batch["future"]
        seen = np.empty(future["ogm"].shape, np.bool_)
        for j, (scene, start) in enumerate(zip(batch["scene"], batch["start"].tolist())):
            poses = self.dataset.truth_global_from_ego(scene, start, start + p + f)
            future["ogm"][j], seen[j] = frames_into_last_past(future["ogm"][j], poses[p:],
                                                              poses[p - 1], self.grid, self.fill)
        future["seen"] = seen
        return batch


def describe_protocol(model: Any) -> dict:
    """What a results record and the leaderboard say of a forecaster's protocol: ``name``
    (paper / compensated / custom), ``frame`` (``ego``; ``last_past``; or ``own`` for a model
    that reads the past poses and moves its forecast itself, such as cv-warp), ``fill``,
    ``calibration`` (none / constant / line) with its sharpness, ``speeds`` (how many ego
    speeds the samples take) and ``samples_vary`` (z, ego speed, both or -)."""
    inner = model.model if isinstance(model, ProtocolForecaster) else model
    return describe(protocol_of(model), tuple(inner.inputs), bool(inner.stochastic),
                    getattr(inner, "fill", None))


def describe(protocol: ForecastProtocol, inputs: tuple[str, ...], stochastic: bool,
             own_fill: str | None = None) -> dict:
    """:func:`describe_protocol` of a model with these ``inputs`` and ``stochastic`` flag under
    ``protocol`` (``own_fill``: the fill of a model that moves its forecast itself)."""
    own = protocol.frame == "ego" and "ego_pose" in inputs
    moved = protocol.frame == "last_past"
    return {"name": "own" if own else protocol.name,
            "frame": "own" if own else protocol.frame,
            "fill": protocol.fill if moved else (own_fill if own else None),
            "ego_motion": protocol.ego_motion if moved else None,
            "speeds": len(protocol.speed_scales) if moved else 1,
            "samples_vary": protocol.samples_vary(stochastic),
            "calibration": protocol.calibration,
            "sharpness": protocol.sharpness, "sharpness_end": protocol.sharpness_end}
