"""LOPR forecasters: ``lopr-det``, ``lopr`` (stochastic, OGM only), ``lopr-all`` (stochastic,
OGM + camera + map of the past frames).

predict: encode the past frames with the pretrained VAE encoders (posterior means, inputs made
by ``lopr.preprocess``: every camera, one image per map layer) -> normalise -> predictor rollout in latent space (z_stoch = 0 for lopr-det, K draws from N(0, I) otherwise,
the K samples batched as B*K sequences) -> pretrained OGM decoder -> occupancy probabilities,
sharpened by a logit temperature chosen on val (:func:`sharpen`, ``lopr.calibrate``).

With ``frame="last_past"`` (the ``cpu-mc`` recipe, ours) the past OGMs are first resampled
into the last past ego frame (``ego_pose``: the past poses), the predictor forecasts in that
frame, and each decoded future frame t is resampled into the ego frame extrapolated to t
(``ogmbench.models.ego_motion``, ``ego_motion`` model; sample k of a stochastic model moves the ego
``speed_scales[k % n]`` times as far).

A forecaster checkpoint holds every weight it needs (autoencoders + predictor + latent
normalisation) and its constructor config; ``ogmbench evaluate --checkpoint`` loads it.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ogmbench.config_loader import from_dict
from ogmbench.grid import GridSpec
from ogmbench.models.ego_motion import FILLS, MOTION_MODELS, future_poses, invert_poses, warp_frames
from ogmbench.models.registry import ForecasterError
from lopr.autoencoder import VAE
from lopr.config import FRAMES, PAPER, AutoencoderConfig, PredictorConfig, latent_shapes
from lopr.predictor import LoprPredictor
from lopr.preprocess import encode_means


def _cfg(cls, value, default):
    return default if value is None else from_dict(cls, value, cls.__name__)


def sharpen(p: torch.Tensor, sharpness) -> torch.Tensor:
    """sigmoid(sharpness * logit(p)), p clipped to [1e-4, 1 - 1e-4] first; ``p`` itself when
    sharpness is 1.

    The OGM decoder regresses occupancy under an L1 loss, so a latent the predictor is unsure
    of decodes to values between 0 and 1, below IS's occupied threshold (0.85). Sharpness > 1
    pushes each cell away from 0.5 without moving the 0.5 boundary: symmetric
    (sharpen(1 - p) = 1 - sharpen(p)) and order-preserving.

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


class _LoprBase(nn.Module):
    """Shared body of the three registered forecasters (see the module docstring).

    :param grid: the store's GridSpec (recorded; the autoencoders fix the input size).
    :param ogm_autoencoder, camera_autoencoder, map_autoencoder: AutoencoderConfig fields.
    :param predictor: PredictorConfig fields.
    :param decode_batch: frames per decoder call in predict. Small batches in channels-last
        layout keep the 48-channel activations in cache; see docs/lopr.md ("Latency").
    :param sharpness: logit temperature of the decoded probabilities, p -> :func:`sharpen`
        (p, sharpness); 1 leaves them as decoded. Chosen on val by ``lopr.calibrate`` (ours).
    :param sharpness_end, sharpness_frames: with ``sharpness_end`` set, predicted frame t is
        sharpened by ``sharpness`` at t = 1 rising linearly to ``sharpness_end`` at t =
        ``sharpness_frames`` (:func:`sharpness_schedule`; ``lopr.calibrate --schedule``).
    :param frame: ``"ego"`` (the paper's) or ``"last_past"`` (see the module docstring).
    :param fill, ego_motion, speed_scales: of ``frame="last_past"``: the fill of the cells that
        come into view, the motion model, and the speed scale of each sample.
    """

    name = "lopr-base"
    stochastic = True
    inputs: tuple[str, ...] = ("ogm",)

    def __init__(self, grid=None, ogm_autoencoder=None, camera_autoencoder=None,
                 map_autoencoder=None, predictor=None, decode_batch: int = 16,
                 sharpness: float = 1.0, frame: str = "ego", fill: str = "edge",
                 ego_motion: str = "cv", speed_scales=(1.0,), sharpness_end: float | None = None,
                 sharpness_frames: int = 30):
        super().__init__()
        if not (sharpness > 0 and (sharpness_end is None or sharpness_end > 0)
                and sharpness_frames >= 1):
            raise ForecasterError(f"{self.name}: sharpness and sharpness_end must be > 0 and "
                                  f"sharpness_frames >= 1, got {sharpness}, {sharpness_end}, "
                                  f"{sharpness_frames}")
        if frame not in FRAMES or fill not in FILLS or ego_motion not in MOTION_MODELS:
            raise ForecasterError(f"{self.name}: frame must be one of {FRAMES}, fill one of "
                                  f"{FILLS}, ego_motion one of {MOTION_MODELS}")
        if not len(speed_scales) or not all(v > 0 for v in speed_scales):
            raise ForecasterError(f"{self.name}: speed_scales must be positive numbers")
        self.frame, self.fill, self.ego_motion = frame, fill, ego_motion
        self.speed_scales = tuple(float(v) for v in speed_scales)
        self.grid = grid
        self.decode_batch = decode_batch
        self.sharpness = float(sharpness)
        self.sharpness_end = None if sharpness_end is None else float(sharpness_end)
        self.sharpness_frames = int(sharpness_frames)
        pcfg = _cfg(PredictorConfig, predictor,
                    dataclasses.replace(PAPER.predictor, inputs=self.inputs))
        if tuple(pcfg.inputs) != tuple(self.inputs):
            raise ValueError(f"{self.name}: predictor inputs {pcfg.inputs} != {self.inputs}")
        self.autoencoders = nn.ModuleDict()
        defaults = {"ogm": PAPER.ogm, "camera": PAPER.camera, "map": PAPER.map}
        given = {"ogm": ogm_autoencoder, "camera": camera_autoencoder, "map": map_autoencoder}
        for m in self.inputs:
            self.autoencoders[m] = VAE(_cfg(AutoencoderConfig, given[m], defaults[m]))
        self.predictor = LoprPredictor(
            pcfg, latent_shapes({m: ae.cfg for m, ae in self.autoencoders.items()}))
        # the OGM decoder runs on every predicted frame (K * horizon per window): channels-last
        # convolutions are the faster CPU path; loading weights copies into this layout
        self.autoencoders["ogm"].decoder.to(memory_format=torch.channels_last)
        if frame == "last_past":  # the past poses place the past frames and extrapolate the ego
            self.inputs = type(self).inputs + ("ego_pose",)

    def parameter_groups(self) -> dict[str, int]:
        """Parameters of the predictor and of each autoencoder (encoder + decoder)."""
        out = {"predictor": sum(p.numel() for p in self.predictor.parameters())}
        for m, ae in self.autoencoders.items():
            out[f"{m}-autoencoder"] = sum(p.numel() for p in ae.parameters())
        return out

    def encode_past(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Past frames -> normalised latent means: ogm (B, P, c, 4, 4), camera / map
        (B, P, items, c, 4, 4) (every camera; one latent per map layer)."""
        out = {}
        for m in self.predictor.cfg.inputs:
            b, p = batch[m].shape[:2]
            means = encode_means(self.autoencoders[m], m, batch[m].flatten(0, 1))
            means = means.reshape(b, p, *means.shape[1:])             # (B, P, items, c, 4, 4)
            out[m] = self.predictor.normalize(m, means[:, :, 0] if m == "ogm" else means)
        return out

    def decode_ogm(self, z: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
        """Normalised OGM latents (N, T, c, 4, 4) -> probabilities (N, T, H, W)."""
        n, t = z.shape[:2]
        flat = self.predictor.denormalize("ogm", z).flatten(0, 1)
        flat = flat.contiguous(memory_format=torch.channels_last)          # (N*T, c, 16, 16)
        frames = torch.cat([self.autoencoders["ogm"].decode(flat[i:i + self.decode_batch])
                            for i in range(0, len(flat), self.decode_batch)])[:, 0]
        if frames.shape[-2:] != tuple(hw):
            frames = F.interpolate(frames[:, None], size=hw, mode="bilinear")[:, 0]
        a = sharpness_schedule(self.sharpness, self.sharpness_end, self.sharpness_frames, t)
        return sharpen(frames.reshape(n, t, *frames.shape[-2:]).clamp(0.0, 1.0), a)

    @torch.no_grad()
    def predict(self, batch: dict[str, torch.Tensor], horizon: int,
                num_samples: int = 1) -> torch.Tensor:
        """:param batch: ``ogm`` <float32: B, P, H, W> (+ ``camera``, ``map`` of past frames).
        :return: <float32: B, K, horizon, H, W>, K = num_samples (1 for lopr-det)."""
        b, _, h, w = batch["ogm"].shape
        k = num_samples if self.stochastic else 1
        if self.frame == "last_past":
            batch = dict(batch, ogm=self.into_last_past_frame(batch))
        past = self.encode_past(batch)
        scene = self.predictor.encode_scene(past)
        past = {m: v.repeat_interleave(k, dim=0) for m, v in past.items()}   # (B*K, P, ...)
        scene = scene.repeat_interleave(k, dim=0)
        z_dim = self.predictor.cfg.z_stoch
        device = batch["ogm"].device
        z = (torch.randn(b * k, z_dim, device=device) if self.stochastic
             else torch.zeros(b * k, z_dim, device=device))
        future = self.predictor.rollout(past, horizon, z, scene_emb=scene)   # (B*K, F, c, 4, 4)
        probs = self.decode_ogm(future, (h, w)).reshape(b, k, horizon, h, w).float()
        return self.into_future_frames(probs, batch) if self.frame == "last_past" else probs

    def _grid(self, h: int, w: int) -> GridSpec:
        grid = self.grid or GridSpec(h, w)
        return grid if grid.shape == (h, w) else GridSpec(h, w, grid.resolution)

    def into_last_past_frame(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Past OGMs <float32: B, P, H, W>, each resampled into the last past ego frame by
        the past poses ``ego_pose`` <float32: B, P, 3> (in that frame)."""
        ogm = batch["ogm"].detach().cpu().numpy().astype(np.float32)
        poses = batch["ego_pose"].detach().cpu().numpy().astype(np.float64)
        grid, out = self._grid(*ogm.shape[-2:]), np.empty_like(ogm)
        for i in range(len(ogm)):   # the last past frame's pose is the identity: a plain copy
            warp_frames(ogm[i], invert_poses(poses[i]), grid, out[i], self.fill)
        return torch.from_numpy(out).to(batch["ogm"].device)

    def into_future_frames(self, probs: torch.Tensor, batch: dict[str, torch.Tensor]
                           ) -> torch.Tensor:
        """Forecast frames <float32: B, K, F, H, W> in the last past frame -> frame t resampled
        into the ego frame extrapolated to t (sample k: ``speed_scales[k % n]`` times as far)."""
        b, k, f, h, w = probs.shape
        src = probs.cpu().numpy()
        poses = batch["ego_pose"].detach().cpu().numpy().astype(np.float64)
        stamps = batch["timestamp_us"].detach().cpu().numpy()
        grid, out = self._grid(h, w), np.empty_like(src)
        tau = 0.1 * np.arange(1, f + 1)  # the windows are 10 Hz
        scales = self.speed_scales if self.stochastic else (1.0,)
        for i in range(b):
            for j in range(k):
                # tau scaled: the same arc travelled speed_scale times as fast
                target = future_poses(poses[i], stamps[i], tau * scales[j % len(scales)],
                                      self.ego_motion)
                warp_frames(src[i, j], target, grid, out[i, j], self.fill)
        return torch.from_numpy(out).to(probs.device)


class LoprDeterministic(_LoprBase):
    """LOPR after the deterministic stage; z_stoch = 0 (the prior's mean)."""

    name = "lopr-det"
    stochastic = False
    inputs = ("ogm",)


class Lopr(_LoprBase):
    """Stochastic LOPR on past OGMs; z_stoch ~ N(0, I) per sample."""

    name = "lopr"
    stochastic = True
    inputs = ("ogm",)


class LoprAll(_LoprBase):
    """Stochastic LOPR conditioned on past OGM, camera and map frames."""

    name = "lopr-all"
    stochastic = True
    inputs = ("ogm", "camera", "map")
