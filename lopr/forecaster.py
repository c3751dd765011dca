"""LOPR forecasters: ``lopr-det``, ``lopr`` (stochastic, OGM only), ``lopr-all`` (stochastic,
OGM + camera + map of the past frames).

predict: encode the past frames with the pretrained VAE encoders (posterior means, inputs made
by ``lopr.preprocess``: every camera, one image per map layer) -> normalise -> predictor rollout in latent space (z_stoch = 0 for lopr-det, K draws from N(0, I) otherwise,
the K samples batched as B*K sequences) -> pretrained OGM decoder -> occupancy probabilities.

The frame, the fill, the ego-speed samples and the sharpening are not LOPR's: every model gets
them alike from its checkpoint's protocol fields (``ogmbench.models.frames``). The shipped
checkpoints (the ``cpu-mc`` recipes, ours) forecast in the last past ego frame, with the
sharpness line ``ogmbench calibrate`` chose on val.

A forecaster checkpoint holds every weight it needs (autoencoders + predictor + latent
normalisation) and its constructor config; ``ogmbench evaluate --checkpoint`` loads it.
"""
from __future__ import annotations

import dataclasses

import torch
import torch.nn as nn
import torch.nn.functional as F

from ogmbench.config_loader import from_dict
from lopr.autoencoder import VAE
from lopr.config import PAPER, AutoencoderConfig, PredictorConfig, latent_shapes
from lopr.predictor import LoprPredictor
from lopr.preprocess import encode_means


def _cfg(cls, value, default):
    return default if value is None else from_dict(cls, value, cls.__name__)


class _LoprBase(nn.Module):
    """Shared body of the three registered forecasters (see the module docstring).

    :param grid: the store's GridSpec (recorded; the autoencoders fix the input size).
    :param ogm_autoencoder, camera_autoencoder, map_autoencoder: AutoencoderConfig fields.
    :param predictor: PredictorConfig fields.
    :param decode_batch: frames per decoder call in predict. Small batches in channels-last
        layout keep the 48-channel activations in cache; see docs/lopr.md ("Latency").
    """

    name = "lopr-base"
    stochastic = True
    inputs: tuple[str, ...] = ("ogm",)

    def __init__(self, grid=None, ogm_autoencoder=None, camera_autoencoder=None,
                 map_autoencoder=None, predictor=None, decode_batch: int = 16):
        super().__init__()
        self.grid = grid
        self.decode_batch = decode_batch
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
        return frames.reshape(n, t, *frames.shape[-2:]).clamp(0.0, 1.0)

    @torch.no_grad()
    def predict(self, batch: dict[str, torch.Tensor], horizon: int,
                num_samples: int = 1) -> torch.Tensor:
        """:param batch: ``ogm`` <float32: B, P, H, W> (+ ``camera``, ``map`` of past frames).
        :return: <float32: B, K, horizon, H, W>, K = num_samples (1 for lopr-det)."""
        b, _, h, w = batch["ogm"].shape
        k = num_samples if self.stochastic else 1
        past = self.encode_past(batch)
        scene = self.predictor.encode_scene(past)
        past = {m: v.repeat_interleave(k, dim=0) for m, v in past.items()}   # (B*K, P, ...)
        scene = scene.repeat_interleave(k, dim=0)
        z_dim = self.predictor.cfg.z_stoch
        device = batch["ogm"].device
        z = (torch.randn(b * k, z_dim, device=device) if self.stochastic
             else torch.zeros(b * k, z_dim, device=device))
        future = self.predictor.rollout(past, horizon, z, scene_emb=scene)   # (B*K, F, c, 4, 4)
        return self.decode_ogm(future, (h, w)).reshape(b, k, horizon, h, w).float()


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
    # trained with camera and map latents of each past frame's own (lopr.data.LastPastFrameWindows)
    protocol_defaults = {"map_frame": "ego"}
