"""LOPR losses, kept out of the models' ``forward``.

Autoencoder (section 3.1), in the authors' normalisation (per image sums, mean over the batch):
a Laplace NLL with a learned log-scale on L1 + a weight-free perceptual term (discriminator
feature matching, replacing LPIPS whose ImageNet weights cannot be downloaded here), KL to
N(0, I) summed over latent elements, a non-saturating adversarial loss with the authors'
adaptive weight, R1 on the discriminator and StyleGAN2's path-length penalty on the decoder.
Predictor (section 3.2): MSE in latent space plus beta * KL of the posterior over z_stoch to
N(0, I), averaged over z_stoch's dimensions (authors: variational_split_transformer_prediction.py:203).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def kl_normal(mean, logvar, mean2=None, logvar2=None):
    """KL( N(mean, exp(logvar)) || N(mean2, exp(logvar2)) ), elementwise; N(0, I) by default.

    Zero exactly when the two distributions are the same.
    """
    if mean2 is None:
        mean2 = torch.zeros_like(mean)
    if logvar2 is None:
        logvar2 = torch.zeros_like(logvar)
    return 0.5 * (logvar2 - logvar + (torch.exp(logvar) + (mean - mean2) ** 2)
                  * torch.exp(-logvar2) - 1.0)


def vae_kl(mean, logvar):
    """KL of q(z|x) to N(0, I), summed over the latent elements of an image, mean over the batch
    (mean, logvar <B, c, h, w>) -> scalar."""
    return kl_normal(mean, logvar).flatten(1).sum(1).mean()


def reconstruction_nll(rec, x, logvar, perceptual=None):
    """Laplace NLL with one learned log-scale: per image ``sum_pixels (|x - rec| + perceptual)
    / exp(logvar) + logvar``, mean over the batch (rec, x <B, C, H, W>; perceptual a scalar or
    <B> added to every pixel's error, as LPIPS is in the authors' loss)."""
    err = (rec - x).abs().flatten(1)                                  # (B, C*H*W)
    if perceptual is not None:
        err = err + torch.as_tensor(perceptual).reshape(-1, 1)
    return (err / torch.exp(logvar) + logvar).sum(1).mean()


def adaptive_weight(nll, adv, last_layer: torch.Tensor, max_weight: float = 1e4):
    """||d nll / d last_layer|| / ||d adv / d last_layer|| (detached), the authors' balance of
    the adversarial against the reconstruction gradient at the decoder's last layer."""
    (g_nll,) = torch.autograd.grad(nll, last_layer, retain_graph=True)
    (g_adv,) = torch.autograd.grad(adv, last_layer, retain_graph=True)
    return (g_nll.norm() / (g_adv.norm() + 1e-4)).clamp(0.0, max_weight).detach()


def generator_adversarial(fake_outputs):
    """Non-saturating G loss: mean over scales of softplus(-D(G(z)))."""
    return sum(F.softplus(-logits).mean() for logits, _ in fake_outputs) / len(fake_outputs)


def discriminator_adversarial(real_outputs, fake_outputs):
    """Non-saturating D loss: softplus(-D(x)) + softplus(D(G(z))), mean over scales."""
    loss = sum(F.softplus(-r).mean() + F.softplus(f).mean()
               for (r, _), (f, _) in zip(real_outputs, fake_outputs))
    return loss / len(real_outputs)


def feature_matching(real_outputs, fake_outputs):
    """L1 between discriminator features of the input and its reconstruction (pix2pixHD),
    averaged over layers and scales; the real features are constants."""
    terms = [F.l1_loss(f, r.detach())
             for (_, rf), (_, ff) in zip(real_outputs, fake_outputs) for r, f in zip(rf, ff)]
    return sum(terms) / len(terms)


def r1_penalty(real_logits_sum, real_input):
    """||grad_x sum D(x)||^2, mean over the batch (the input must require grad)."""
    (grad,) = torch.autograd.grad(real_logits_sum, real_input, create_graph=True)
    return grad.pow(2).flatten(1).sum(1).mean()


def path_length_penalty(decoder, z, mean_path: torch.Tensor, decay: float = 0.01):
    """StyleGAN2 path-length regulariser on ``decoder`` at latents ``z``.

    :param mean_path: running mean of the path lengths, a buffer updated in place.
    :return: (penalty, path lengths).
    """
    z = z.detach().requires_grad_(True)
    out = decoder(z)
    noise = torch.randn_like(out) / math.sqrt(out[0].numel())
    (grad,) = torch.autograd.grad((out * noise).sum(), z, create_graph=True)
    lengths = grad.pow(2).flatten(1).sum(1).sqrt()
    with torch.no_grad():
        mean_path.lerp_(lengths.mean(), decay) if mean_path.item() > 0 else \
            mean_path.copy_(lengths.mean())
    return (lengths - mean_path).pow(2).mean(), lengths


def latent_mse(pred, target):
    """MSE in (normalised) latent space."""
    return F.mse_loss(pred, target)


def best_of_many_mse(pred, target, samples: int):
    """Best-of-many latent MSE (ours, after Bhattacharyya et al., CVPR 2018): per window the
    MSE of its closest of ``samples`` predictions, averaged over windows.

    pred <B * samples, ...> (window b's samples at rows b * samples ... b * samples + samples - 1),
    target <B, ...> -> scalar. Only the closest sample gets a gradient, so the samples need not
    agree on the mean of the futures: the loss the best-of-K evaluation scores, not its average.
    """
    per_sample = per_sample_mse(pred, target, samples)
    return per_sample.view(len(target), samples).min(dim=1).values.mean()


def per_sample_mse(pred, target, samples: int):
    """pred <B * samples, ...>, target <B, ...> -> <B * samples>: each sample's latent MSE to
    its window's target (window b: rows b * samples ... b * samples + samples - 1)."""
    return (pred - target.repeat_interleave(samples, dim=0)).pow(2).flatten(1).mean(1)


def seen_l1(probs, truth, seen, classes: tuple[float, float] | None = None):
    """Per-sample mean |probs - truth| over the cells a frame sees (ours, for
    ``PredictorTraining.decoded_weight``).

    probs, truth <B, F, H, W> probabilities; seen <bool: B, F, H, W> -> <B>. A sample that sees
    no cell scores 0. Under L1 the best constant for a cell is the median of its futures, not
    their mean: a wall that stays in most futures is predicted at 1, not faded.

    :param classes: (occupied_from, free_below): instead, the mean over the IS classes of the
        truth (occupied ``truth >= occupied_from``, free ``truth < free_below``, occluded
        otherwise) of each class's mean error, over the classes the sample's seen cells hold.
        IS sums its three classes with equal weight, however few cells a class has.
    """
    if classes is None:
        masks = [seen]
    else:
        occupied, free = truth >= classes[0], truth < classes[1]
        masks = [seen & occupied, seen & free, seen & ~occupied & ~free]
    err = (probs - truth).abs().flatten(1)
    total = torch.zeros(len(probs), dtype=probs.dtype, device=probs.device)
    present = torch.zeros_like(total)               # classes with a seen cell, per sample
    for mask in masks:
        weight = mask.to(probs.dtype).flatten(1)
        cells = weight.sum(1)
        total = total + (err * weight).sum(1) / cells.clamp_min(1.0)
        present = present + (cells > 0).to(probs.dtype)
    return total / present.clamp_min(1.0)


def posterior_kl(mean, logvar):
    """KL of q(z_stoch | z_0:T) to N(0, I), averaged over z_stoch's dimensions and the batch
    (mean, logvar <B, z_stoch>) -> scalar (the authors' reduction; a sum would weigh it
    z_stoch times more at the same beta)."""
    return kl_normal(mean, logvar).mean()
