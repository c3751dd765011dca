"""LOPR: Latent Occupancy PRediction (VAE-GAN latents + stochastic transformer).

The model arrives with its own issue; this package is importable so the layout is fixed.
"""
