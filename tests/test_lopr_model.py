"""LOPR unit tests: tokens, causal mask, z_stoch, KL, long rollouts, configs, checkpoints."""
from __future__ import annotations

import dataclasses
import json

import pytest
from hypothesis import given, settings, strategies as st
import torch

from ogmbench.grid import GridSpec
from ogmbench.models.registry import create_forecaster, load_forecaster, save_checkpoint
from lopr.autoencoder import VAE, MultiScaleDiscriminator
from lopr.config import CPU, PAPER, PRESETS, AutoencoderConfig, LoprConfig, PredictorConfig
from lopr.forecaster import Lopr, LoprDeterministic
from lopr.losses import kl_normal, posterior_kl, vae_kl
from lopr.modules import beta_schedule
from lopr.predictor import LoprPredictor, frame_causal_mask, merge_tokens, split_tokens
from lopr.train import load_config

SMALL = PredictorConfig(d_embed=32, d_ff=32, z_stoch=8, dropout=0.0)
TINY_AE = AutoencoderConfig(base_channels=4, channel_mults=(1, 2, 2, 2), blocks=1,
                            attn_resolutions=(8,), disc_channels=4)


def _model(cfg=SMALL):
    """A predictor whose zero-initialised output head is randomised (else every output is the
    residual copy of the input and nothing downstream of the transformer can be seen)."""
    model = LoprPredictor(cfg)
    torch.nn.init.normal_(model.head.weight, std=0.1)
    return model.eval()


def _past(b=2, p=5, cameras=1, layers=3, seed=0):
    """Normalised past latents in the paper's shapes: ogm (B, P, 64, 4, 4), camera
    (B, P, cameras, 16, 4, 4), map (B, P, layers, 16, 4, 4)."""
    g = torch.Generator().manual_seed(seed)
    return {"ogm": torch.randn(b, p, 64, 4, 4, generator=g),
            "camera": torch.randn(b, p, cameras, 16, 4, 4, generator=g),
            "map": torch.randn(b, p, layers, 16, 4, 4, generator=g)}


def test_token_split_merge_exact_inverse():
    z = torch.randn(3, 7, 64, 4, 4)
    tok = split_tokens(z, 2)
    assert tok.shape == (3, 7, 4, 256)            # 4 quadrant tokens of 256 per frame
    assert torch.equal(merge_tokens(tok, 64, 4, 4, 2), z)
    # token q is quadrant (q // 2, q % 2) of the 4 x 4 latent, all channels
    assert torch.equal(tok[0, 0, 1].reshape(64, 2, 2), z[0, 0, :, 0:2, 2:4])
    assert torch.equal(tok[0, 0, 2].reshape(64, 2, 2), z[0, 0, :, 2:4, 0:2])
    t = torch.randn(2, 5, 4, 64)
    assert torch.equal(split_tokens(merge_tokens(t, 16, 4, 4, 2), 2), t)


def test_causal_mask_hides_future_tokens():
    mask = frame_causal_mask(3, 4)
    assert mask.shape == (12, 12)
    assert not mask[5, 4:8].any() and mask[5, 8:].all() and not mask[5, :4].any()
    torch.manual_seed(0)
    model = _model()
    past = _past()
    seq = torch.randn(2, 8, 64, 4, 4)
    z = torch.randn(2, 8)
    scene = model.encode_scene(past)
    out = model.decode(seq, scene, z)
    changed = seq.clone()
    changed[:, 5] += 3.0                          # change frame 5 only
    out2 = model.decode(changed, scene, z)
    assert torch.allclose(out[:, :5], out2[:, :5], atol=1e-6)   # earlier outputs unchanged
    assert not torch.allclose(out[:, 5:], out2[:, 5:])          # later ones see it


def test_z_stoch_changes_rollouts_and_seed_reproduces():
    torch.manual_seed(0)
    model = _model()
    past = _past()
    future = torch.randn(2, 15, 64, 4, 4)
    with torch.no_grad():
        mean, logvar = model.posterior_params(torch.cat([past["ogm"], future], 1))

        def draw(seed):
            g = torch.Generator().manual_seed(seed)
            z = mean + torch.randn(mean.shape, generator=g) * torch.exp(0.5 * logvar)
            return model.rollout(past, 10, z)

        a, b, a2 = draw(1), draw(2), draw(1)
    assert not torch.allclose(a, b, atol=1e-4)
    assert torch.equal(a, a2)


def test_forecaster_samples_differ_and_seed_reproduces():
    grid = GridSpec(32, 32, 1.0)
    ae = dataclasses.asdict(TINY_AE)
    model = Lopr(grid=grid, ogm_autoencoder=ae, predictor=dataclasses.asdict(SMALL)).eval()
    torch.nn.init.normal_(model.predictor.head.weight, std=0.1)
    batch = {"ogm": torch.rand(2, 5, 32, 32)}
    torch.manual_seed(3)
    p1 = model.predict(batch, 6, 3)
    torch.manual_seed(3)
    p2 = model.predict(batch, 6, 3)
    assert p1.shape == (2, 3, 6, 32, 32) and p1.dtype == torch.float32
    assert torch.equal(p1, p2)
    assert not torch.allclose(p1[:, 0], p1[:, 1])
    det = LoprDeterministic(grid=grid, ogm_autoencoder=ae, predictor=dataclasses.asdict(SMALL))
    assert det.eval().predict(batch, 4, 10).shape == (2, 1, 4, 32, 32)


def test_kl_zero_for_identical_distributions():
    mean, logvar = torch.randn(4, 64), torch.randn(4, 64)
    assert torch.allclose(kl_normal(mean, logvar, mean, logvar), torch.zeros(4, 64), atol=1e-6)
    assert float(posterior_kl(torch.zeros(3, 8), torch.zeros(3, 8))) == 0.0
    assert float(vae_kl(torch.zeros(2, 4, 4, 4), torch.zeros(2, 4, 4, 4))) == 0.0
    assert float(posterior_kl(mean, logvar)) > 0.0


def test_rollout_30_frames_from_model_trained_on_15():
    torch.manual_seed(0)
    model = _model().train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    past, future = _past(), torch.randn(2, 15, 64, 4, 4)
    z = torch.zeros(2, SMALL.z_stoch)
    for _ in range(3):                              # trained on 15 future frames
        loss = torch.nn.functional.mse_loss(model(past, future, z), future)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        roll = model.rollout(past, 30, z)
    assert roll.shape == (2, 30, 64, 4, 4) and torch.isfinite(roll).all()
    # the first frames of a 30-frame rollout are those of a 15-frame one (autoregressive)
    with torch.no_grad():
        short = model.rollout(past, 15, z)
    assert torch.allclose(roll[:, :15], short, atol=1e-5)


def test_incremental_rollout_equals_full_recompute():
    torch.manual_seed(0)
    for cfg in (SMALL, dataclasses.replace(SMALL, n_dec=2, inputs=("ogm", "camera", "map"))):
        model = _model(cfg)
        past, z = _past(), torch.randn(2, cfg.z_stoch)
        with torch.no_grad():
            fast, slow = model.rollout(past, 12, z), model.rollout_reference(past, 12, z)
        assert torch.allclose(fast, slow, atol=1e-4), (fast - slow).abs().max()


def test_z_to_tokens_starts_as_the_plain_predictor_and_then_depends_on_z():
    """z_to_tokens: a plain predictor's weights loaded into one with it (its zero-initialised
    z_tokens left out) give the same rollout; once z_tokens is non-zero the rollout depends on
    z, and the cached rollout still equals the full recompute."""
    torch.manual_seed(0)
    plain = _model(SMALL)
    with_z = LoprPredictor(dataclasses.replace(SMALL, z_to_tokens=True)).eval()
    missing, unexpected = with_z.load_state_dict(plain.state_dict(), strict=False)
    assert sorted(missing) == ["z_tokens.bias", "z_tokens.weight"] and not unexpected
    past, z = _past(), torch.randn(2, SMALL.z_stoch)
    with torch.no_grad():
        assert torch.allclose(with_z.rollout(past, 6, z), plain.rollout(past, 6, z), atol=1e-6)
        with_z.z_tokens.weight.normal_()
        fast, slow = with_z.rollout(past, 6, z), with_z.rollout_reference(past, 6, z)
        other = with_z.rollout(past, 6, torch.randn(2, SMALL.z_stoch))
    assert torch.allclose(fast, slow, atol=1e-4), (fast - slow).abs().max()
    assert not torch.allclose(fast, other, atol=1e-3)


def test_rollout_past_the_trained_context_slides_its_window():
    """Past ``context_frames`` input frames the rollout predicts from the last ones at the
    trained positions: the same as a full recompute on that window, identical to an unlimited
    rollout until the window is reached, different after."""
    torch.manual_seed(0)
    past = _past()                                   # 5 frames
    limited = _model(dataclasses.replace(SMALL, context_frames=7))
    unlimited = LoprPredictor(dataclasses.replace(SMALL, context_frames=None)).eval()
    unlimited.load_state_dict(limited.state_dict())
    z = torch.randn(2, SMALL.z_stoch)
    with torch.no_grad():
        fast, slow = limited.rollout(past, 8, z), limited.rollout_reference(past, 8, z)
        free = unlimited.rollout(past, 8, z)
    assert torch.allclose(fast, slow, atol=1e-4), (fast - slow).abs().max()
    # predictions 1-3 come from <= 7 input frames (5 past + 2 fed back): no window yet
    assert torch.allclose(fast[:, :3], free[:, :3], atol=1e-5)
    assert not torch.allclose(fast[:, 3:], free[:, 3:], atol=1e-4)


def test_untrained_predictor_repeats_last_frame():
    model = LoprPredictor(SMALL).eval()
    past = _past()
    with torch.no_grad():
        roll = model.rollout(past, 4, torch.randn(2, SMALL.z_stoch))
    assert torch.equal(roll, past["ogm"][:, -1:].expand(-1, 4, -1, -1, -1))


def test_teacher_forcing_matches_rollout_on_own_predictions():
    torch.manual_seed(0)
    model = _model()
    past, z = _past(), torch.randn(2, SMALL.z_stoch)
    with torch.no_grad():
        roll = model.rollout(past, 5, z)
        tf = model(past, roll, z)                   # fed its own rollout, predicts it again
    assert torch.allclose(tf, roll, atol=1e-5)


def test_conditioned_scene_uses_camera_and_map():
    torch.manual_seed(0)
    cfg = dataclasses.replace(SMALL, inputs=("ogm", "camera", "map"))
    model = _model(cfg)
    past = _past()
    z = torch.zeros(2, cfg.z_stoch)
    with torch.no_grad():
        a = model.rollout(past, 3, z)
        past["map"] = past["map"] + 1.0
        b = model.rollout(past, 3, z)
    assert not torch.allclose(a, b)


def test_autoencoder_shapes_paper_and_cpu():
    for cfg in (CPU.ogm, CPU.camera, CPU.map):
        vae = VAE(cfg)
        size = cfg.input_size                     # OGM 128; cpu camera/map 64
        x = torch.rand(2, cfg.in_channels, size, size)
        logits, mean, logvar = vae(x)
        assert logits.shape == x.shape and mean.shape == (2, *cfg.latent_shape)
        out = MultiScaleDiscriminator(cfg)(x)
        assert len(out) == cfg.disc_scales
    assert PAPER.ogm.latent_channels == 64 and PAPER.camera.latent_channels == 16
    assert CPU.ogm.latent_shape == (8, 16, 16) and CPU.ogm.patch == 4


def test_space_to_depth_autoencoder_reads_every_cell_and_writes_every_cell():
    """patch > 1: a change in any one input cell of a p x p block reaches the latent, and every
    output cell of a block gets its own logit (no cell is a copy of its neighbour)."""
    torch.manual_seed(0)
    cfg = CPU.ogm
    vae = VAE(cfg).eval()
    x = torch.rand(1, 1, 128, 128)
    with torch.no_grad():
        base = vae.encode(x)[0]
        for r, c in [(76, 12), (77, 13), (79, 15)]:          # three cells of one 4 x 4 block
            x2 = x.clone()
            x2[0, 0, r, c] += 0.5
            assert not torch.allclose(vae.encode(x2)[0], base)
        logits = vae.decode_logits(base)[0, 0]
    block = logits[76:80, 12:16].flatten()
    assert len(torch.unique(block)) == 16


def test_registered_default_buildable_predictor_under_4m():
    """Default (paper) architecture through the registry; predictor under the paper's 4 M."""
    for name, stochastic in (("lopr", True), ("lopr-det", False), ("lopr-all", True)):
        model = create_forecaster(name)
        assert model.stochastic is stochastic
        groups = model.parameter_groups()
        assert groups["predictor"] < 4_000_000
        assert "ogm-autoencoder" in groups
    assert model.inputs == ("ogm", "camera", "map")
    assert {"camera-autoencoder", "map-autoencoder"} <= set(groups)


def test_checkpoint_roundtrip(tmp_path):
    grid = GridSpec(32, 32, 1.0)
    ae = dataclasses.asdict(TINY_AE)
    config = {"ogm_autoencoder": ae, "predictor": dataclasses.asdict(SMALL)}
    model = Lopr(grid=grid, **config)
    save_checkpoint(tmp_path / "m.safetensors", model, grid, config=json.loads(json.dumps(config)))
    loaded, _ = load_forecaster("lopr", grid=grid, checkpoint=tmp_path / "m.safetensors")
    for (k, v), (k2, v2) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)


def test_decode_ogm_batched_channels_last_equals_plain_decoder():
    """predict's decoder path (channels-last, ``decode_batch`` frames a call) gives the plain
    contiguous one-call decode of every frame."""
    grid = GridSpec(32, 32, 1.0)
    model = LoprDeterministic(grid=grid, ogm_autoencoder=dataclasses.asdict(TINY_AE),
                              predictor=dataclasses.asdict(SMALL), decode_batch=3).eval()
    ae = model.autoencoders["ogm"]
    z = torch.randn(2, 5, *ae.cfg.latent_shape, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        got = model.decode_ogm(z, (32, 32))
        plain = VAE(ae.cfg).eval()
        plain.load_state_dict({k: v.contiguous() for k, v in ae.state_dict().items()})
        want = plain.decode(model.predictor.denormalize("ogm", z).flatten(0, 1))[:, 0]
    assert got.shape == (2, 5, 32, 32)
    torch.testing.assert_close(got, want.reshape(2, 5, 32, 32).clamp(0, 1), atol=1e-5, rtol=1e-4)


def test_config_presets_and_files(tmp_path):
    assert set(PRESETS) == {"paper", "cpu", "cpu-horizon30", "cpu-mc", "cpu-mc-bom", "cpu-mc-dec",
                            "cpu-mc-dec-cb"}
    cb = PRESETS["cpu-mc-dec-cb"]  # the shipped lopr-all's stage: cpu-mc-dec, class-balanced
    assert dataclasses.replace(cb.predictor_training, decoded_weight=8.0,
                               decoded_class_balanced=False) == PRESETS["cpu-mc-dec"].predictor_training
    assert cb.predictor_training.decoded_class_balanced and cb.predictor_init == "lopr-predictor-mc"
    dec = PRESETS["cpu-mc-dec"]  # cpu-mc-bom, plus the decoded-frame L1 and the seen-only probe
    assert dec.predictor == PRESETS["cpu-mc-bom"].predictor and dec.ogm == CPU.ogm
    assert dataclasses.replace(dec.predictor_training, decoded_weight=0.0, probe_seen_only=False,
                               low_steps=240) == PRESETS["cpu-mc-bom"].predictor_training
    assert dec.predictor_training.decoded_weight > 0 and dec.predictor_training.probe_seen_only
    assert LoprConfig.from_dict(json.loads(json.dumps(dec.to_dict()))) == dec
    bom = PRESETS["cpu-mc-bom"]  # cpu-mc's lopr-all trained on from its checkpoint
    assert (bom.ogm, bom.frame) == (CPU.ogm, "last_past") and bom.predictor.z_to_tokens
    assert bom.predictor == dataclasses.replace(CPU.predictor, z_to_tokens=True)
    assert bom.predictor_training.z_tokens_init_std > 0
    assert bom.predictor_init == "lopr-predictor-mc" and bom.predictor_training.train_samples == 4
    assert not bom.predictor_training.unconditioned and bom.predictor_training.det_steps == 0
    assert LoprConfig.from_dict(json.loads(json.dumps(bom.to_dict()))) == bom
    mc = PRESETS["cpu-mc"]  # the cpu architecture, trained in the last past frame
    assert (mc.ogm, mc.predictor) == (CPU.ogm, CPU.predictor) and mc.frame == "last_past"
    assert mc.predictor_training.future == 30 and mc.predictor_init is None
    assert len(mc.speed_scales) == 10 and min(mc.speed_scales) == 0.5 and max(mc.speed_scales) == 1.3
    assert mc.forecaster_options()["frame"] == "last_past" and CPU.forecaster_options() == {}
    assert mc.forecaster_options()["map_frame"] == "ego"   # conditioning stays each frame's own
    assert LoprConfig.from_dict(json.loads(json.dumps(mc.to_dict()))) == mc
    with pytest.raises(ValueError, match="frame must be one of"):
        LoprConfig.from_dict({"frame": "world"})
    h30 = PRESETS["cpu-horizon30"]  # the cpu recipe's second predictor stage: only training
    assert (h30.ogm, h30.predictor) == (CPU.ogm, CPU.predictor)   # changes, same architecture
    assert h30.predictor_training.future == 30 and h30.predictor_init == "lopr-predictor"
    assert PAPER.predictor.d_embed == 256 and PAPER.predictor.n_enc == 2
    assert PAPER.predictor_training.beta_low == 1e-4 and PAPER.predictor_training.beta_high == 1e-3
    assert PAPER.autoencoder.kl_beta == 50.0 and PAPER.autoencoder.r1_weight == 10.0
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"preset": "cpu", "predictor": {"d_embed": 64}}))
    cfg = load_config(str(path))
    assert cfg.predictor.d_embed == 64 and cfg.autoencoder == CPU.autoencoder
    assert LoprConfig.from_dict(CPU.to_dict()) == CPU
    path.write_text(json.dumps({"predictor": {"nope": 1}}))
    with pytest.raises(ValueError):
        load_config(str(path))


def test_beta_schedule_three_stages():
    t = PAPER.predictor_training
    assert beta_schedule(0, t) == ("deterministic", 0.0)
    assert beta_schedule(t.det_steps, t) == ("low", 1e-4)
    stage, beta = beta_schedule(t.det_steps + t.low_steps + t.ramp_steps // 2, t)
    assert stage == "high" and 1e-4 < beta < 1e-3
    assert beta_schedule(10**9, t) == ("high", 1e-3)


def test_token_similarity_is_one_for_identical_tokens_and_zero_for_orthogonal_ones():
    from rollout_collapse import token_similarity

    c, h, w, k = 4, 4, 4, 2                                  # 4 tokens of 16 values
    same = merge_tokens(torch.ones(1, 1, k * k, 16), c, h, w, k)
    assert torch.allclose(token_similarity(same, k), torch.ones(1))
    ortho = merge_tokens(torch.eye(16)[:k * k][None, None], c, h, w, k)
    assert torch.allclose(token_similarity(ortho, k), torch.zeros(1), atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(p=st.lists(st.floats(0.0, 1.0), min_size=2, max_size=20),
       a=st.floats(0.25, 8.0))
def test_sharpen_is_symmetric_order_preserving_and_keeps_the_half(p, a):
    from ogmbench.models.frames import sharpen
    x = torch.tensor(p, dtype=torch.float64)
    y = sharpen(x, a)
    assert torch.allclose(sharpen(1.0 - x, a), 1.0 - y, atol=1e-9)
    order = torch.argsort(x)
    assert (torch.diff(y[order]) >= -1e-12).all()
    assert torch.allclose(sharpen(torch.tensor([0.5], dtype=torch.float64), a),
                          torch.tensor([0.5], dtype=torch.float64))
    inner = (x > 1e-4) & (x < 1 - 1e-4) & (x != 0.5)
    if a > 1:  # pushed away from 0.5, never past the clip
        assert ((y[inner] - 0.5).abs() >= (x[inner] - 0.5).abs() - 1e-12).all()
    assert torch.equal(sharpen(x, 1.0), x)


def test_sharpness_is_applied_to_predictions_and_must_be_positive():
    grid = GridSpec(32, 32, 1.0)
    small = {"ogm_autoencoder": {"base_channels": 4, "latent_size": 4, "channel_mults": [1, 2, 2, 2],
                                 "blocks": 1, "full_res_blocks": False, "attn_resolutions": [],
                                 "mid_attention": False, "disc_channels": 4},
             "predictor": {"d_embed": 16, "d_ff": 16, "z_stoch": 4, "quadrants": 2, "n_heads": 2}}
    plain = create_forecaster("lopr-det", grid=grid, **small)
    sharp = create_forecaster("lopr-det", grid=grid, sharpness=3.0, **small)
    sharp.load_state_dict(plain.state_dict())
    batch = {"ogm": torch.rand(2, 5, 32, 32)}
    from ogmbench.models.frames import sharpen
    assert torch.allclose(sharp.predict(batch, 3), sharpen(plain.predict(batch, 3), 3.0))
    with pytest.raises(ValueError, match="sharpness"):
        create_forecaster("lopr-det", grid=grid, sharpness=0.0, **small)


def test_best_of_many_mse_is_the_closest_samples_mse_and_only_it_gets_a_gradient():
    """Brute force: per window, the minimum over its samples of the sample's MSE."""
    import torch

    from lopr.losses import best_of_many_mse
    g = torch.Generator().manual_seed(3)
    target = torch.randn(3, 4, 2, 2, generator=g)
    pred = torch.randn(3 * 5, 4, 2, 2, generator=g, requires_grad=True)
    loss = best_of_many_mse(pred, target, 5)
    brute = []
    for b in range(3):
        brute.append(min(float(((pred[b * 5 + k] - target[b]) ** 2).mean()) for k in range(5)))
    assert float(loss) == pytest.approx(sum(brute) / 3, rel=1e-6)
    loss.backward()
    touched = (pred.grad.flatten(1).abs().sum(1) > 0).view(3, 5).sum(1)
    assert touched.tolist() == [1, 1, 1]
    same = best_of_many_mse(target.repeat_interleave(2, 0), target, 2)
    assert float(same) == 0.0


@settings(max_examples=40, deadline=None)
@given(b=st.integers(1, 3), f=st.integers(1, 3), seed=st.integers(0, 10_000))
def test_seen_l1_is_the_mean_error_over_the_seen_cells_of_each_sample(b, f, seed):
    """Brute force over the cells; a sample that sees nothing scores 0."""
    import numpy as np

    from lopr.losses import seen_l1
    rng = np.random.default_rng(seed)
    probs, truth = rng.random((b, f, 4, 5)), rng.random((b, f, 4, 5))
    seen = rng.random((b, f, 4, 5)) < 0.6
    seen[0] = False
    got = seen_l1(torch.from_numpy(probs), torch.from_numpy(truth), torch.from_numpy(seen))
    balanced = seen_l1(torch.from_numpy(probs), torch.from_numpy(truth), torch.from_numpy(seen),
                       classes=(0.85, 0.2))
    for i in range(b):
        cells = [j for j in range(seen[i].size) if seen[i].flat[j]]
        err = {j: abs(probs[i].flat[j] - truth[i].flat[j]) for j in cells}
        assert float(got[i]) == pytest.approx(sum(err.values()) / len(cells) if cells else 0.0)
        by_class = {}   # the truth's IS class of each seen cell
        for j in cells:
            c = "occupied" if truth[i].flat[j] >= 0.85 else "free" if truth[i].flat[j] < 0.2 \
                else "occluded"
            by_class.setdefault(c, []).append(err[j])
        means = [sum(v) / len(v) for v in by_class.values()]
        assert float(balanced[i]) == pytest.approx(sum(means) / len(means) if means else 0.0)


@pytest.mark.parametrize("balanced", [False, True], ids=["per-cell", "class-balanced"])
def test_best_of_many_with_decoded_frames_equals_brute_force_over_every_sample(balanced):
    """PredictorModule._best_of_many_step with decoded_weight w: the closest sample is chosen
    without a gradient, then decoded again with one. Brute force decodes every sample with
    its gradient and takes each window's minimum of latent MSE + w * seen L1: the same loss
    and the same gradients."""
    from lopr.config import replace
    from lopr.losses import seen_l1
    from lopr.modules import PredictorModule
    vae = VAE(dataclasses.replace(TINY_AE, latent_channels=8, latent_size=4)).eval()
    cfg = replace(PAPER, frame="last_past", predictor=dataclasses.asdict(
        dataclasses.replace(SMALL, quadrants=2)), predictor_training={
        "train_samples": 3, "decoded_weight": 2.0, "decoded_frames": 2, "future": 4,
        "decoded_class_balanced": balanced})
    predictor = LoprPredictor(cfg.predictor, {"ogm": (8, 4, 4)})
    torch.nn.init.normal_(predictor.head.weight, std=0.3)
    predictor.eval()
    g = torch.Generator().manual_seed(0)
    b, k, hw = 2, 3, vae.decode(torch.zeros(1, 8, 4, 4)).shape[-2:]
    batch = {"past": {"ogm": torch.randn(b, 5, 8, 4, 4, generator=g)},
             "future": torch.randn(b, 4, 8, 4, 4, generator=g),
             "truth": torch.rand(b, 4, *hw, generator=g),
             "seen": torch.rand(b, 4, *hw, generator=g) < 0.7}
    module = PredictorModule(cfg, predictor, ogm_vae=vae)
    module.log_dict = lambda *a, **kw: None      # no trainer here
    torch.manual_seed(5)
    loss = module._best_of_many_step(batch, None, 0.0, 0.0)
    loss.backward()
    grads = [p.grad.clone() for p in predictor.parameters() if p.grad is not None]
    predictor.zero_grad()
    torch.manual_seed(5)        # the same draws, in the same order: z, then the frames
    z = torch.randn(b * k, cfg.predictor.z_stoch)
    frames = torch.randperm(4)[:2].sort().values
    rep = lambda v: v.repeat_interleave(k, dim=0)   # noqa: E731
    pred = predictor.rollout({"ogm": rep(batch["past"]["ogm"])}, 4, z)
    mse = (pred - rep(batch["future"])).pow(2).flatten(1).mean(1)
    probs = vae.decode(predictor.denormalize("ogm", pred[:, frames]).flatten(0, 1))[:, 0]
    l1 = seen_l1(probs.view(b * k, 2, *hw), rep(batch["truth"][:, frames]),
                 rep(batch["seen"][:, frames]), (0.85, 0.2) if balanced else None)
    brute = (mse + 2.0 * l1).view(b, k).min(dim=1).values.mean()
    brute.backward()
    assert float(loss) == pytest.approx(float(brute), rel=1e-5)
    want = [p.grad for p in predictor.parameters() if p.grad is not None]
    assert len(want) == len(grads) > 0
    for got, ref in zip(grads, want):
        torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-4)
    assert all(not p.requires_grad for p in vae.parameters())   # the decoder stays frozen


def test_predictor_training_refuses_bad_train_samples_and_no_variant():
    from lopr.config import PredictorTraining, replace
    from ogmbench.config_loader import ConfigError
    with pytest.raises(ConfigError, match="train_samples"):
        PredictorTraining(train_samples=0)
    with pytest.raises(ConfigError, match="decoded_weight is a best-of-many term"):
        PredictorTraining(decoded_weight=1.0)
    with pytest.raises(ConfigError, match="decoded_frames"):
        PredictorTraining(decoded_frames=0)
    with pytest.raises(ConfigError, match="last_past"):
        replace(PAPER, predictor_training={"probe_seen_only": True})
    with pytest.raises(ConfigError, match="no predictor"):
        PredictorTraining(conditioned=False, unconditioned=False)


def test_init_z_tokens_gives_each_token_input_the_asked_std():
    from lopr.predictor import LoprPredictor
    cfg = dataclasses.replace(CPU.predictor, z_to_tokens=True)
    predictor = LoprPredictor(cfg, {"ogm": (8, 16, 16)})
    z = torch.randn(4000, cfg.z_stoch, generator=torch.Generator().manual_seed(1))
    assert float(predictor.z_tokens(z).abs().max()) == 0.0   # starts as a no-op
    predictor.init_z_tokens(0.2, torch.Generator().manual_seed(0))
    assert float(predictor.z_tokens(z).std()) == pytest.approx(0.2, rel=0.05)
    with pytest.raises(ValueError, match="z_to_tokens"):
        LoprPredictor(CPU.predictor, {"ogm": (8, 16, 16)}).init_z_tokens(0.2)


def test_sharpness_schedule_is_linear_then_held_and_sharpens_each_frame_by_its_own():
    from ogmbench.models.frames import sharpen, sharpness_schedule
    assert sharpness_schedule(3.0, None, 30, 30) == 3.0 and sharpness_schedule(3.0, 3.0, 30, 5) == 3.0
    a = sharpness_schedule(2.0, 8.0, 4, 6)
    assert torch.allclose(a, torch.tensor([2.0, 4.0, 6.0, 8.0, 8.0, 8.0], dtype=torch.float64))
    p = torch.rand(2, 3, 6, 5, 7, generator=torch.Generator().manual_seed(0))   # (B, K, T, H, W)
    per_frame = torch.stack([sharpen(p[:, :, t], float(a[t])) for t in range(6)], dim=2)
    torch.testing.assert_close(sharpen(p, a), per_frame)
