"""Trainable modules of the world model: transition model, novelty VAE, image decoder."""

from wmvae.models.decoder import ImageDecoder
from wmvae.models.predictor import TransitionModel
from wmvae.models.vae import FCNoveltyVAE, NoveltyVAE, VAEBase, build_vae

__all__ = ["FCNoveltyVAE", "ImageDecoder", "NoveltyVAE", "TransitionModel", "VAEBase", "build_vae"]
