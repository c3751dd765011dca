"""The LOPR stochastic sequence predictor (paper section 3.2), in latent space.

Notation: B batch, P past frames, T frames in a sequence, Q = k*k quadrant tokens per frame,
D token length of a modality (OGM: 64 x 2 x 2 = 256), d = d_embed.

- each latent (c, 4, 4) is cut into k x k spatial quadrants -> Q tokens of c * (4/k)**2;
  camera and map latents come as ``items`` per frame (one per camera, one per map layer),
  <B, P, items, c, 4, 4>, and give P * items * Q tokens;
- scene encoder: a full-attention transformer over the past tokens of every input modality
  -> scene_emb, (B, S, d); conditioning tokens can be masked out (a key-padding mask, also
  applied where the decoder reads scene_emb, so a masked token changes nothing downstream);
- posterior q(z_stoch | z_0:T): a full-attention transformer over all OGM tokens (past and
  future) with a summary token -> mean, logvar (B, z_stoch);
- decoder: a causal transformer over OGM tokens with memory [scene_emb, z_stoch]; the outputs
  at frame t predict frame t + 1 (a token sees its own and earlier frames only), as a residual
  on frame t's latent (ours: starts as the last-frame predictor);
- rollout: autoregressive and differentiable; a ``feed`` function picks the frame fed back at
  each step (the prediction for free-running training, or a mix with the ground truth for a
  scheduled-sampling warm-up);
- positions: sinusoidal encoding of the token index t*Q + q, computed for any length, so a
  model trained on 15 future frames rolls out to 30.

Latents are normalised per channel (buffers ``shift_*``/``scale_*``, set from the training
latents) before tokenisation.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from lopr.config import PAPER, PredictorConfig, latent_shapes as _latent_shapes

CONDITIONING = ("camera", "map")


def split_tokens(z: torch.Tensor, k: int) -> torch.Tensor:
    """(B, T, c, h, w) -> (B, T, k*k, c * h/k * w/k): quadrant q = row * k + col."""
    b, t, c, h, w = z.shape
    z = z.reshape(b, t, c, k, h // k, k, w // k).permute(0, 1, 3, 5, 2, 4, 6)
    return z.reshape(b, t, k * k, c * (h // k) * (w // k))


def merge_tokens(tokens: torch.Tensor, c: int, h: int, w: int, k: int) -> torch.Tensor:
    """Exact inverse of :func:`split_tokens`: (B, T, k*k, D) -> (B, T, c, h, w)."""
    b, t = tokens.shape[:2]
    z = tokens.reshape(b, t, k, k, c, h // k, w // k).permute(0, 1, 4, 2, 5, 3, 6)
    return z.reshape(b, t, c, h, w)


def sinusoidal_encoding(length: int, d: int, device=None) -> torch.Tensor:
    """Vaswani et al. positional encoding, (length, d), for any length."""
    pos = torch.arange(length, dtype=torch.float32, device=device)[:, None]
    freq = torch.exp(torch.arange(0, d, 2, dtype=torch.float32, device=device)
                     * (-math.log(10000.0) / d))
    pe = torch.zeros(length, d, device=device)
    pe[:, 0::2] = torch.sin(pos * freq)
    pe[:, 1::2] = torch.cos(pos * freq)
    return pe


def frame_causal_mask(frames: int, q: int, device=None) -> torch.Tensor:
    """(frames*q, frames*q) bool, True = may NOT attend: token i hides every token of a later
    frame than its own."""
    frame = torch.arange(frames * q, device=device) // q
    return frame[None, :] > frame[:, None]


def _encoder(cfg: PredictorConfig, layers: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(cfg.d_embed, cfg.n_heads, cfg.d_ff, cfg.dropout,
                                       batch_first=True, norm_first=True)
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


def _paper_shapes() -> dict[str, tuple[int, int, int]]:
    return _latent_shapes({"ogm": PAPER.ogm, "camera": PAPER.camera, "map": PAPER.map})


def _split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    """(B, n, d) -> (B, heads, n, d / heads)."""
    b, n, d = x.shape
    return x.view(b, n, heads, d // heads).transpose(1, 2)


def _project_kv(mha: nn.MultiheadAttention, x: torch.Tensor):
    """Keys and values of ``x`` (B, n, d) with ``mha``'s input projection, heads split."""
    d = x.shape[-1]
    w, b = mha.in_proj_weight, mha.in_proj_bias
    return (_split_heads(F.linear(x, w[d:2 * d], b[d:2 * d]), mha.num_heads),
            _split_heads(F.linear(x, w[2 * d:], b[2 * d:]), mha.num_heads))


def _attend(mha: nn.MultiheadAttention, x, k, v, allow, training: bool):
    """``mha(x, ., .)`` given projected keys and values; ``allow`` (bool, True = may attend)
    broadcasts to (B, heads, n, n_keys)."""
    d = x.shape[-1]
    w, b = mha.in_proj_weight, mha.in_proj_bias
    q = _split_heads(F.linear(x, w[:d], b[:d]), mha.num_heads)
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=allow,
                                         dropout_p=mha.dropout if training else 0.0)
    bsz, heads, n, hd = out.shape
    return mha.out_proj(out.transpose(1, 2).reshape(bsz, n, heads * hd))


class LoprPredictor(nn.Module):
    """:param latent_shapes: {modality: (c, h, w)} of the autoencoders' latents (default: the
        paper preset's); see ``lopr.config.latent_shapes``."""

    def __init__(self, cfg: PredictorConfig = PredictorConfig(),
                 latent_shapes: dict[str, tuple[int, int, int]] | None = None):
        super().__init__()
        self.cfg = cfg
        shapes = dict(latent_shapes or _paper_shapes())
        if "ogm" not in shapes or any(m not in shapes for m in cfg.inputs):
            raise ValueError(f"latent shapes {sorted(shapes)} do not cover ogm and {cfg.inputs}")
        self.latent_shapes = {m: tuple(v) for m, v in shapes.items()}
        k = cfg.quadrants
        self.q = k * k
        self.channels = {m: v[0] for m, v in self.latent_shapes.items()}
        dims = {m: c * (h // k) * (w // k) for m, (c, h, w) in self.latent_shapes.items()}
        d = cfg.d_embed
        # scene encoder: past tokens of each modality -> scene_emb
        self.scene_embed = nn.ModuleDict({m: nn.Linear(dims[m], d) for m in cfg.inputs})
        self.modality = nn.Parameter(torch.zeros(len(cfg.inputs), d))
        self.scene_encoder = _encoder(cfg, cfg.n_enc)
        # posterior network: all OGM tokens + a summary token -> (mean, logvar) of z_stoch
        self.post_embed = nn.Linear(dims["ogm"], d)
        self.post_token = nn.Parameter(torch.zeros(1, 1, d))
        self.posterior = _encoder(cfg, cfg.n_enc)
        self.post_head = nn.Linear(d, 2 * cfg.z_stoch)
        # causal decoder over OGM tokens, memory [scene_emb, z_stoch]
        self.z_embed = nn.Linear(cfg.z_stoch, d)
        if cfg.z_to_tokens:  # z on every token's input too, starting at zero
            self.z_tokens = nn.Linear(cfg.z_stoch, d)
            nn.init.zeros_(self.z_tokens.weight)
            nn.init.zeros_(self.z_tokens.bias)
        self.dec_embed = nn.Linear(dims["ogm"], d)
        layer = nn.TransformerDecoderLayer(d, cfg.n_heads, cfg.d_ff, cfg.dropout,
                                           batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(layer, cfg.n_dec)
        self.norm_out = nn.LayerNorm(d)
        self.head = nn.Linear(d, dims["ogm"])
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        for m, c in self.channels.items():  # per-channel latent normalisation
            self.register_buffer(f"shift_{m}", torch.zeros(c))
            self.register_buffer(f"scale_{m}", torch.ones(c))

    # -- latents <-> tokens -------------------------------------------------------------------
    def normalize(self, m: str, z):  # (..., c, h, w) raw -> normalised per channel
        return (z - getattr(self, f"shift_{m}")[:, None, None]) / getattr(self, f"scale_{m}")[:, None, None]

    def denormalize(self, m: str, z):
        return z * getattr(self, f"scale_{m}")[:, None, None] + getattr(self, f"shift_{m}")[:, None, None]

    def tokens(self, z):  # (B, T, c, h, w) or (B, T, items, c, h, w) -> (B, T*items*Q, D)
        if z.dim() == 6:
            z = z.flatten(1, 2)
        return split_tokens(z, self.cfg.quadrants).flatten(1, 2)

    def latents(self, tokens, frames: int):  # (B, T*Q, D) -> (B, T, c, h, w) of the OGM
        c, h, w = self.latent_shapes["ogm"]
        return merge_tokens(tokens.reshape(tokens.shape[0], frames, self.q, -1), c, h, w,
                            self.cfg.quadrants)

    # -- modality masking ---------------------------------------------------------------------
    def _token_counts(self, past: dict[str, torch.Tensor]) -> list[int]:
        return [self.tokens(past[m][:1]).shape[1] for m in self.cfg.inputs]

    def scene_padding(self, past: dict[str, torch.Tensor], drop_prob: float = 0.0,
                      masked=(), generator: torch.Generator | None = None):
        """Key-padding mask of the scene tokens, <bool: B, S> (True = masked), or None.

        Each conditioning (camera, map) token is dropped with ``drop_prob`` on its own (as the
        authors do); every token of the modalities in ``masked`` is dropped. OGM tokens never
        are, so no query is left without keys.
        """
        if drop_prob <= 0 and not masked:
            return None
        b, device = len(past["ogm"]), past["ogm"].device
        parts = []
        for m, n in zip(self.cfg.inputs, self._token_counts(past)):
            if m == "ogm":
                parts.append(torch.zeros(b, n, dtype=torch.bool, device=device))
            elif m in masked:
                parts.append(torch.ones(b, n, dtype=torch.bool, device=device))
            else:
                u = torch.rand(b, n, generator=generator, device=None if generator else device)
                parts.append(u.to(device) < drop_prob)
        return torch.cat(parts, dim=1)

    @staticmethod
    def _memory_padding(padding, b: int, device):
        """Scene padding plus the (never masked) z_stoch token, <bool: B, S+1>, or None."""
        if padding is None:
            return None
        return torch.cat([padding, torch.zeros(b, 1, dtype=torch.bool, device=device)], dim=1)

    def _pe(self, n: int, like):
        return sinusoidal_encoding(n, self.cfg.d_embed, like.device).to(like.dtype)

    # -- the three networks -------------------------------------------------------------------
    def encode_scene(self, past: dict[str, torch.Tensor], padding=None) -> torch.Tensor:
        """past["ogm"] (B, P, c, 4, 4), past[camera|map] (B, P, items, c_m, 4, 4) normalised
        latents -> scene_emb (B, S, d); ``padding`` <bool: B, S> from :meth:`scene_padding`."""
        parts = []
        for i, m in enumerate(self.cfg.inputs):
            x = self.scene_embed[m](self.tokens(past[m]))            # (B, P*items*Q, d)
            parts.append(x + self._pe(x.shape[1], x) + self.modality[i])
        return self.scene_encoder(torch.cat(parts, dim=1), src_key_padding_mask=padding)

    def posterior_params(self, ogm: torch.Tensor):
        """ogm (B, T, c, 4, 4), past and future -> mean, logvar (B, z_stoch)."""
        x = self.post_embed(self.tokens(ogm))                        # (B, T*Q, d)
        x = x + self._pe(x.shape[1], x)
        x = torch.cat([self.post_token.expand(len(x), -1, -1), x], dim=1)
        mean, logvar = self.post_head(self.posterior(x)[:, 0]).chunk(2, dim=-1)
        return mean, logvar.clamp(-10.0, 10.0)

    @torch.no_grad()
    def init_z_tokens(self, std: float, generator: torch.Generator | None = None) -> None:
        """z_tokens weights ~ N(0, std^2 / z_stoch), bias 0: for z ~ N(0, I) each token's z
        input then has std ``std`` per dimension (it starts at 0, where z changes nothing)."""
        if not self.cfg.z_to_tokens:
            raise ValueError("init_z_tokens: this predictor has no z_tokens (z_to_tokens off)")
        w = self.z_tokens.weight
        w.copy_(torch.randn(w.shape, generator=generator) * std / self.cfg.z_stoch ** 0.5)
        self.z_tokens.bias.zero_()

    def _token_input(self, ogm: torch.Tensor, z: torch.Tensor, start: int = 0):
        """Decoder input of the OGM frames ``ogm`` (B, T, c, h, w), the first at frame
        ``start``: embedding + position (+ z with ``z_to_tokens``) -> (B, T*Q, d)."""
        x = self.dec_embed(self.tokens(ogm))
        x = x + self._pe(start * self.q + x.shape[1], x)[start * self.q:]
        if self.cfg.z_to_tokens:
            x = x + self.z_tokens(z)[:, None]
        return x

    def decode(self, ogm: torch.Tensor, scene_emb: torch.Tensor, z: torch.Tensor,
               padding=None):
        """ogm (B, T, c, 4, 4) frames 0..T-1 -> predictions of frames 1..T, (B, T, c, 4, 4)."""
        frames = ogm.shape[1]
        x = self._token_input(ogm, z)                                 # (B, T*Q, d)
        memory = torch.cat([scene_emb, self.z_embed(z)[:, None]], dim=1)  # (B, S+1, d)
        mask = frame_causal_mask(frames, self.q, x.device)
        h = self.decoder(x, memory, tgt_mask=mask,
                         memory_key_padding_mask=self._memory_padding(padding, len(x), x.device))
        # residual: each token predicts its change from the same quadrant one frame earlier
        # (the head starts at zero, so an untrained model repeats the last frame)
        return ogm + self.latents(self.head(self.norm_out(h)), frames)

    # -- use ----------------------------------------------------------------------------------
    def forward(self, past: dict[str, torch.Tensor], future: torch.Tensor, z: torch.Tensor,
                padding=None):
        """Teacher-forced: past["ogm"] (B, P, c, 4, 4), future (B, F, c, 4, 4) normalised, z
        (B, z_stoch) -> predicted future (B, F, c, 4, 4)."""
        p, f = past["ogm"].shape[1], future.shape[1]
        seq = torch.cat([past["ogm"], future[:, :-1]], dim=1)         # frames 0..P+F-2
        return self.decode(seq, self.encode_scene(past, padding), z, padding)[:, p - 1:p - 1 + f]

    def rollout(self, past: dict[str, torch.Tensor], horizon: int, z: torch.Tensor,
                scene_emb: torch.Tensor | None = None, padding=None, feed=None):
        """Autoregressive: past (see :meth:`encode_scene`), z (B, z_stoch) -> predicted
        frames (B, horizon, c, 4, 4), differentiable through every step.

        :param feed: ``feed(step, prediction)`` -> the frame fed back as input for step + 1
            (default: the prediction itself, free-running); scheduled sampling mixes in the
            ground truth here. The next prediction is a residual on the frame fed back.

        Incremental: each new frame's Q tokens attend to the cached layer inputs of the earlier
        frames (equal to re-running :meth:`decode` on the whole sequence, since earlier tokens
        never see later ones; see ``rollout_reference``), so a step costs O(T), not O(T^2).
        """
        scene_emb = self.encode_scene(past, padding) if scene_emb is None else scene_emb
        memory = torch.cat([scene_emb, self.z_embed(z)[:, None]], dim=1)
        mem_pad = self._memory_padding(padding, len(memory), memory.device)
        # cross-attention keys and values of the memory, projected once per rollout
        mem_kv = [_project_kv(layer.multihead_attn, memory) for layer in self.decoder.layers]
        mem_allow = None if mem_pad is None else ~mem_pad[:, None, None, :]   # (B, 1, 1, S+1)
        seq = past["ogm"]
        p, q = seq.shape[1], self.q
        x = self._token_input(seq, z)
        cache = [None] * len(self.decoder.layers)
        h = self._decode_cached(x, mem_kv, cache, frames=p, memory_allow=mem_allow)
        last, fed = seq[:, -1:], seq
        limit = self.cfg.context_frames
        outs, windowed = [], None
        for step in range(horizon):
            if windowed is None:
                nxt = last + self.latents(self.head(self.norm_out(h[:, -q:])), 1)  # (B,1,c,4,4)
            else:
                nxt = windowed
            outs.append(nxt)
            if step == horizon - 1:
                break
            last = nxt if feed is None else feed(step, nxt)
            fed = torch.cat([fed, last], dim=1)
            if limit is not None and fed.shape[1] > limit:
                # past the trained context: re-run the decoder on the last `limit` frames
                windowed = self.decode(fed[:, -limit:], scene_emb, z, padding)[:, -1:]
                continue
            x = self._token_input(last, z, start=p + step)          # frame p + step
            h = self._decode_cached(x, mem_kv, cache, frames=1, memory_allow=mem_allow)
        return torch.cat(outs, dim=1)

    def _decode_cached(self, x, mem_kv: list, cache: list, frames: int, memory_allow=None):
        """Decoder layers (norm_first) on new tokens x (B, n, d) of ``frames`` frames.

        ``cache[i]`` holds layer i's projected self-attention keys and values of all earlier
        tokens, (B, heads, n_prev, d/heads) each, and is extended with x's; ``mem_kv[i]`` the
        projected memory. The same arithmetic as ``nn.TransformerDecoderLayer`` (see
        ``rollout_reference``), without re-projecting the past at every step.
        """
        new_mask = frame_causal_mask(frames, self.q, x.device)           # True = hidden
        for i, layer in enumerate(self.decoder.layers):
            xn = layer.norm1(x)
            k, v = _project_kv(layer.self_attn, xn)
            if cache[i] is not None:
                k, v = torch.cat([cache[i][0], k], dim=2), torch.cat([cache[i][1], v], dim=2)
            cache[i] = (k, v)
            n_prev = k.shape[2] - x.shape[1]
            allow = ~torch.cat([torch.zeros(x.shape[1], n_prev, dtype=torch.bool,
                                            device=x.device), new_mask], dim=1)
            x = x + layer.dropout1(_attend(layer.self_attn, xn, k, v, allow, self.training))
            x = x + layer.dropout2(_attend(layer.multihead_attn, layer.norm2(x), *mem_kv[i],
                                           memory_allow, self.training))
            x = x + layer._ff_block(layer.norm3(x))
        return x

    def rollout_reference(self, past: dict[str, torch.Tensor], horizon: int, z: torch.Tensor,
                          padding=None):
        """Rollout by re-running the full causal decoder each step (slow; for tests)."""
        scene_emb = self.encode_scene(past, padding)
        seq = past["ogm"]
        limit = self.cfg.context_frames or None
        for _ in range(horizon):
            nxt = self.decode(seq[:, -limit:] if limit else seq, scene_emb, z, padding)[:, -1:]
            seq = torch.cat([seq, nxt], dim=1)
        return seq[:, past["ogm"].shape[1]:]
