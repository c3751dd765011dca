"""LOPR training as the authors train it: a differentiated free-running rollout, KL averaged
over z_stoch's dimensions, prior z in the deterministic stage, modality masking, several
cameras and map layers, the autoencoder's NLL and adversarial terms, one preprocessing path."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from torch.distributions import Laplace, Normal, kl_divergence

from ogmbench.data.store import OgmStore
from ogmbench.grid import GridSpec
from lopr import losses
from lopr.autoencoder import Decoder, Encoder
from lopr.config import CPU, PAPER, AutoencoderConfig, LoprConfig, PredictorConfig, replace
from lopr.data import FrameData
from lopr.forecaster import LoprAll
from lopr.latents import encode_store, load_latents
from lopr.modules import (AutoencoderModule, PredictorModule, mask_prob, teacher_forcing_prob)
from lopr.predictor import LoprPredictor
from lopr.preprocess import as_images

SMALL = PredictorConfig(d_embed=32, d_ff=32, z_stoch=8, dropout=0.0)
ALL = dataclasses.replace(SMALL, inputs=("ogm", "camera", "map"))
TINY_AE = AutoencoderConfig(base_channels=4, channel_mults=(1, 2, 2, 2), blocks=1,
                            attn_resolutions=(8,), disc_channels=4, disc_layers=2)


def _model(cfg=SMALL):
    model = LoprPredictor(cfg)
    torch.nn.init.normal_(model.head.weight, std=0.1)   # else the output copies the input
    return model.eval()


def _past(b=2, p=5, cameras=1, layers=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"ogm": torch.randn(b, p, 64, 4, 4, generator=g),
            "camera": torch.randn(b, p, cameras, 16, 4, 4, generator=g),
            "map": torch.randn(b, p, layers, 16, 4, 4, generator=g)}


# -- free-running rollout ----------------------------------------------------------------------

def test_loss_at_frame_t_has_gradient_through_prediction_at_t_minus_1():
    torch.manual_seed(0)
    model = _model().train()
    past, z = _past(), torch.randn(2, SMALL.z_stoch)

    def run(detach: bool):
        fed = []

        def feed(step, pred):
            pred.retain_grad()
            fed.append(pred)
            return pred.detach() if detach else pred
        roll = model.rollout(past, 6, z, feed=feed)
        t = 4
        (roll[:, t] ** 2).sum().backward()          # a loss at predicted frame t only
        return fed[t - 1].grad                       # d loss / d prediction at t - 1

    grad = run(detach=False)
    assert grad is not None and grad.abs().sum() > 0
    model.zero_grad()
    # the oracle that the test can fail: with the feedback detached there is no such gradient
    grad_detached = run(detach=True)
    assert grad_detached is None or grad_detached.abs().sum() == 0


def test_training_step_is_free_running_with_loss_on_every_frame():
    """Free-running training (teacher_forcing 0) differs from teacher-forced training; the
    loss is the MSE of the free rollout over every predicted frame."""
    torch.manual_seed(0)
    cfg = replace(PAPER, predictor_training={"det_steps": 0, "teacher_forcing": 0.0})
    predictor = _model().train()
    module = PredictorModule(cfg, predictor)
    past, future = _past(), torch.randn(2, 7, 64, 4, 4)
    torch.manual_seed(1)
    loss = module.training_step({"past": past, "future": future}, 0)
    torch.manual_seed(1)   # same z draw
    mean, logvar = predictor.posterior_params(torch.cat([past["ogm"], future], 1))
    z = mean + torch.randn_like(mean) * torch.exp(0.5 * logvar)
    free = predictor.rollout(past, 7, z)
    forced = predictor(past, future, z)
    beta = cfg.predictor_training.beta_low
    expected = ((free - future) ** 2).mean() + beta * losses.posterior_kl(mean, logvar)
    assert torch.allclose(loss, expected, atol=1e-5)
    assert not torch.allclose(((forced - future) ** 2).mean(), ((free - future) ** 2).mean())


def test_teacher_forcing_warm_up_ends_free_running_in_presets():
    for preset in (PAPER, CPU):
        t = preset.predictor_training
        total = t.det_steps + t.low_steps + t.high_steps
        assert teacher_forcing_prob(total - 1, t) == 0.0
    t = dataclasses.replace(PAPER.predictor_training, teacher_forcing=0.8, teacher_forcing_steps=10)
    assert teacher_forcing_prob(0, t) == pytest.approx(0.8)
    assert teacher_forcing_prob(5, t) == pytest.approx(0.4)
    assert teacher_forcing_prob(10, t) == 0.0


def test_feeding_ground_truth_equals_teacher_forcing():
    torch.manual_seed(0)
    model = _model()
    past, z = _past(), torch.randn(2, SMALL.z_stoch)
    future = torch.randn(2, 6, 64, 4, 4)
    with torch.no_grad():
        fed = model.rollout(past, 6, z, feed=lambda s, pred: future[:, s:s + 1])
        forced = model(past, future, z)
    assert torch.allclose(fed, forced, atol=1e-5)


# -- stochastic latent -------------------------------------------------------------------------

def test_posterior_kl_is_mean_over_dimensions():
    g = torch.Generator().manual_seed(0)
    mean, logvar = torch.randn(5, 64, generator=g), torch.randn(5, 64, generator=g)
    oracle = kl_divergence(Normal(mean, torch.exp(0.5 * logvar)), Normal(0.0, 1.0)).mean()
    assert torch.allclose(losses.posterior_kl(mean, logvar), oracle, atol=1e-5)
    # doubling the number of dimensions with the same per-dim KL leaves it unchanged
    assert torch.allclose(losses.posterior_kl(torch.cat([mean, mean], 1),
                                              torch.cat([logvar, logvar], 1)), oracle, atol=1e-5)


def test_deterministic_stage_draws_nonzero_z_from_the_prior():
    torch.manual_seed(0)
    cfg = replace(PAPER, predictor_training={"det_steps": 100})
    predictor = _model().train()
    module = PredictorModule(cfg, predictor)
    seen = []
    original = predictor.rollout

    def spy(past, horizon, z, **kw):
        seen.append(z.detach().clone())
        return original(past, horizon, z, **kw)
    predictor.rollout = spy
    predictor.posterior_params = lambda *a: pytest.fail("posterior used in deterministic stage")
    batch = {"past": _past(b=64), "future": torch.randn(64, 3, 64, 4, 4)}
    module.training_step(batch, 0)
    module.training_step(batch, 1)
    z0, z1 = seen
    assert z0.abs().min() > 0 and not torch.equal(z0, z1)
    assert abs(float(z0.mean())) < 0.1 and abs(float(z0.std()) - 1.0) < 0.1   # N(0, I)


def test_validation_reports_prior_samples_and_best_of_k(tmp_path):
    torch.manual_seed(0)
    from lopr.autoencoder import VAE
    vae = VAE(TINY_AE).eval()
    cfg = replace(PAPER, predictor_training={"val_samples": 3})
    module = PredictorModule(cfg, _model(), ogm_vae=vae, probe={
        "past": {"ogm": _past()["ogm"]}, "future": torch.randn(2, 4, 64, 4, 4),
        "truth": torch.rand(2, 4, 32, 32)})
    scores = module.probe_scores()
    assert set(scores) >= {"IS_zero", "IS_prior", "IS_best_of_3", "rollout_mse_prior",
                           "rollout_mse_best_of_3"}
    assert scores["IS_best_of_3"] <= scores["IS_prior"] + 1e-6   # sample 1 is among the 3
    assert scores["rollout_mse_best_of_3"] <= scores["rollout_mse_prior"] + 1e-6


# -- modality masking --------------------------------------------------------------------------

def test_masked_modality_changes_nothing_downstream():
    torch.manual_seed(0)
    model = _model(ALL)
    past, z = _past(cameras=2), torch.randn(2, ALL.z_stoch)
    pad = model.scene_padding(past, masked={"camera"})
    changed = {**past, "camera": past["camera"] + 5.0 * torch.randn_like(past["camera"])}
    with torch.no_grad():
        a = model.rollout(past, 4, z, padding=pad)
        b = model.rollout(changed, 4, z, padding=model.scene_padding(changed, masked={"camera"}))
        ref = model.rollout_reference(changed, 4, z, padding=pad)
        unmasked_a, unmasked_b = model.rollout(past, 4, z), model.rollout(changed, 4, z)
    assert torch.allclose(a, b, atol=1e-5)             # the masked camera is not seen
    assert torch.allclose(b, ref, atol=1e-4)           # cached rollout honours the mask too
    assert not torch.allclose(unmasked_a, unmasked_b)  # unmasked, it is seen
    past_map = {**past, "map": past["map"] + 1.0}
    with torch.no_grad():
        c = model.rollout(past_map, 4, z, padding=model.scene_padding(past_map, masked={"camera"}))
    assert not torch.allclose(a, c)                    # the unmasked map still is


def test_random_masking_drops_conditioning_tokens_only_at_its_rate():
    model = _model(ALL)
    past = _past(b=200)
    pad = model.scene_padding(past, drop_prob=0.3, generator=torch.Generator().manual_seed(0))
    n_ogm = 5 * 4
    assert pad.shape == (200, n_ogm + 5 * 4 + 5 * 3 * 4)
    assert not pad[:, :n_ogm].any()
    assert abs(float(pad[:, n_ogm:].float().mean()) - 0.3) < 0.02
    assert model.scene_padding(past, drop_prob=0.0) is None


def test_mask_schedule_anneals_from_one_to_point_one_then_stops():
    t = PAPER.predictor_training
    assert mask_prob(0, t) == pytest.approx(1.0)
    assert mask_prob(t.mask_steps - 1, t) == pytest.approx(0.1)
    assert 0.1 < mask_prob(t.mask_steps // 2, t) < 1.0
    assert mask_prob(t.mask_steps, t) == 0.0
    total = t.det_steps + t.low_steps + t.high_steps
    assert t.mask_steps < total


# -- several cameras, map layers, one preprocessing --------------------------------------------

def _multi_camera_store(path, cameras=3, layers=3, frames=30, hw=32):
    rng = np.random.default_rng(0)
    store = OgmStore.create(path, source="synthetic-test", grid=GridSpec(hw, hw, 1.0))
    for i, split in enumerate(("train", "val")):
        ts = 10**9 * (i + 1) + np.arange(frames, dtype=np.int64) * 100_000
        store.write_scene(f"s{i}", ogm=rng.integers(0, 256, (frames, hw, hw), dtype=np.uint8),
                          timestamp_us=ts, ego_pose=np.tile(np.eye(4), (frames, 1, 1)),
                          split=split,
                          camera=rng.integers(0, 256, (frames, cameras, 3, hw, hw), dtype=np.uint8),
                          map=rng.integers(0, 256, (frames, layers, hw, hw), dtype=np.uint8))
    return store


def test_shapes_with_several_cameras_and_map_layers(tmp_path):
    torch.manual_seed(0)
    store = _multi_camera_store(tmp_path / "s.zarr", cameras=3, layers=3)
    model = LoprAll(grid=store.grid, ogm_autoencoder=dataclasses.asdict(TINY_AE),
                    camera_autoencoder=dataclasses.asdict(dataclasses.replace(
                        TINY_AE, in_channels=3, latent_channels=16)),
                    map_autoencoder=dataclasses.asdict(dataclasses.replace(
                        TINY_AE, in_channels=1, latent_channels=16)),
                    predictor=dataclasses.asdict(ALL)).eval()
    torch.nn.init.normal_(model.predictor.head.weight, std=0.1)
    scene = store.scene("s0")
    batch = {"ogm": torch.from_numpy(np.asarray(scene.ogm[:5], np.float32)[None] / 255.0),
             "camera": torch.from_numpy(np.asarray(scene.camera[:5])[None]),
             "map": torch.from_numpy(np.asarray(scene.map[:5])[None])}
    past = model.encode_past(batch)
    assert past["ogm"].shape == (1, 5, 64, 4, 4)
    assert past["camera"].shape == (1, 5, 3, 16, 4, 4)     # every camera
    assert past["map"].shape == (1, 5, 3, 16, 4, 4)        # a latent per map layer
    torch.manual_seed(1)
    pred = model.predict(batch, 4, 2)
    assert pred.shape == (1, 2, 4, 32, 32)
    other = {**batch, "camera": batch["camera"].clone()}
    other["camera"][:, :, 2] = 255 - other["camera"][:, :, 2]   # change the third camera only
    torch.manual_seed(1)
    assert not torch.allclose(model.predict(other, 4, 2), pred)   # it reaches the prediction

    # the latent cache encodes the same inputs (one preprocessing module)
    vaes = {m: model.autoencoders[m] for m in ("ogm", "camera", "map")}
    root = encode_store(store, vaes, "f" * 64, log=lambda *_: None)
    lat = load_latents(root, ["s0"])["s0"]
    assert lat["camera"].shape == (30, 3, 16, 4, 4) and lat["map"].shape == (30, 3, 16, 4, 4)
    for m in ("ogm", "camera", "map"):
        cached = model.predictor.normalize(m, torch.from_numpy(lat[m][:5]))[None]
        assert torch.allclose(cached, past[m], atol=1e-4), m


def test_preprocess_divides_resizes_and_keeps_items():
    cam = np.full((2, 4, 3, 32, 32), 255, np.uint8)
    cam[:, 1] = 0
    x = as_images("camera", cam, 16)
    assert x.shape == (2, 4, 3, 16, 16) and x.dtype == torch.float32
    assert float(x[:, 0].min()) == 1.0 and float(x[:, 1].max()) == 0.0
    ogm = np.random.default_rng(0).random((3, 8, 8)).astype(np.float32)
    out = as_images("ogm", ogm, 4)
    assert out.shape == (3, 1, 1, 4, 4)
    # area resize = mean over 2 x 2 blocks (oracle)
    assert np.allclose(out[:, 0, 0].numpy(), ogm.reshape(3, 4, 2, 4, 2).mean(axis=(2, 4)),
                       atol=1e-6)
    assert as_images("map", np.zeros((2, 3, 4, 4), np.uint8), 4).shape == (2, 3, 1, 4, 4)


def test_frame_data_uses_the_same_preprocessing(tmp_path):
    store = _multi_camera_store(tmp_path / "s.zarr", cameras=2, layers=3, hw=32)
    data = FrameData(store, "train", ("ogm", "camera", "map"), {"ogm": 32, "camera": 16,
                                                                  "map": 16})
    batch = data[[0, 3]]
    assert batch["ogm"].shape == (2, 1, 32, 32) and batch["camera"].shape == (2, 3, 16, 16)
    assert batch["map"].shape == (2, 1, 16, 16)
    raw = np.asarray(store.scene("s0").ogm[[0, 3]])
    assert torch.allclose(batch["ogm"][:, 0], torch.from_numpy(raw.astype(np.float32) / 255.0))
    cams = as_images("camera", np.asarray(store.scene("s0").camera[[0, 3]]), 16)
    assert any(torch.allclose(batch["camera"][0], cams[0, k]) for k in range(2))


# -- autoencoder objective and size ------------------------------------------------------------

def test_reconstruction_nll_is_laplace_nll_with_learned_scale():
    g = torch.Generator().manual_seed(0)
    rec, x = torch.rand(3, 1, 8, 8, generator=g), torch.rand(3, 1, 8, 8, generator=g)
    logvar = torch.tensor(-1.3)
    ours = losses.reconstruction_nll(rec, x, logvar)
    # oracle: -log Laplace(x; rec, b = exp(logvar)) = |x - rec| / b + log b + log 2
    log_prob = Laplace(rec, torch.exp(logvar)).log_prob(x).flatten(1).sum(1).mean()
    assert torch.allclose(ours, -log_prob - 64 * math.log(2.0), atol=1e-4)


def test_autoencoder_keeps_adversarial_and_feature_matching_terms_late():
    torch.manual_seed(0)
    cfg = LoprConfig(ogm=TINY_AE, autoencoder=dataclasses.replace(
        PAPER.autoencoder, adv_start=10, path_reg=0.0))
    module = AutoencoderModule(cfg, ["ogm"])
    x = torch.rand(2, 1, TINY_AE.input_size, TINY_AE.input_size)
    early_loss, _, early = module.generator_loss("ogm", x, it=0)
    late_loss, _, late = module.generator_loss("ogm", x, it=10**6)
    assert "g_adv" not in early and "g_adv" in late and float(late["adv_weight"]) > 0
    assert float(late["fm"]) > 0
    late_loss.backward()
    assert module.logvars["ogm"].grad is not None        # the log-scale is learned


def test_paper_autoencoder_matches_the_authors_size():
    """Encoder / decoder parameter counts of the authors' config (ch 128, ch_mult
    [1,1,2,2,4,4], 2 blocks, attention at 16 and 8, 3 input channels, z 64), counted by
    instantiating their Encoder/Decoder classes: 41,038,720 and 58,880,899."""
    cfg = dataclasses.replace(PAPER.ogm, in_channels=3)
    n = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert n(Encoder(cfg)) == 41_038_720
    assert n(Decoder(cfg)) == 58_880_899
