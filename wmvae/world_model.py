"""The world-model facade: the only object planners, the server and the sim runner talk to.

Verbs (shapes: B batch, T steps, H history, N patches, D channels, A model-step action):

- ``encode(images)``: uint8 (B, H_img, W_img, 3) -> (B, N, D)                      eq. 1
- ``rollout(z_history, actions)``: (B, H, N, D), normalised (B, T, A) -> (B, T, N, D)   eq. 2
- ``novelty(z)``: (B, [T,] N, D) -> (B, [T])  reconstruction MSE of the VAE          eq. 3
- ``decode(z)``: (B, [T,] N, D) -> uint8 (B, [T,] S, S, 3)  for visualisation only
"""

from __future__ import annotations

import logging

import numpy as np
import torch
from torch import nn

from wmvae import encoders
from wmvae.config import WorldModelConfig
from wmvae.models.decoder import ImageDecoder, to_uint8_images
from wmvae.models.predictor import TransitionModel
from wmvae.models.vae import NoveltyVAE

log = logging.getLogger(__name__)


def encoder_from_config(config: WorldModelConfig, device: torch.device | str | None = None, weights: str | None = None):
    """Load the frozen encoder that ``config`` names (``weights`` overrides config.encoder.weights)."""
    enc = config.encoder
    return encoders.load(enc.name, weights=weights or enc.weights, image_size=enc.image_size, seed=enc.seed, device=device)


class WorldModel(nn.Module):
    """Frozen encoder + transition model + novelty VAE + image decoder.

    Build a fresh one with :meth:`build`; load a trained one with
    :func:`wmvae.checkpoint.load_checkpoint`.
    """

    def __init__(self, config: WorldModelConfig, encoder: nn.Module) -> None:
        super().__init__()
        latent_shape = (int(encoder.num_patches), int(encoder.embed_dim))
        if config.latent_shape and tuple(config.latent_shape) != latent_shape:
            raise ValueError(f"config latent shape {tuple(config.latent_shape)} does not match the encoder's {latent_shape}")
        config.latent_shape = list(latent_shape)
        config.encoder_weights_source = config.encoder_weights_source or encoder.weights_source
        config.encoder_weights_sha256 = config.encoder_weights_sha256 or encoder.weights_sha256
        self.config = config
        self.encoder = encoder
        a = config.step_action_dim
        self.transition = TransitionModel(latent_shape, a, config.history, config.predictor)
        self.vae = NoveltyVAE(latent_shape, config.vae)
        self.decoder = ImageDecoder(latent_shape[1], config.encoder.image_size, config.decoder)
        mean = torch.tensor(config.action_mean or [0.0] * a, dtype=torch.float32)
        std = torch.tensor(config.action_std or [1.0] * a, dtype=torch.float32)
        if mean.shape != (a,) or std.shape != (a,):
            raise ValueError(f"action statistics must have {a} entries (frameskip x action_dim)")
        self.register_buffer("action_mean", mean, persistent=False)
        self.register_buffer("action_std", std, persistent=False)
        low = torch.tensor(config.action_low or [-np.inf] * config.action_dim, dtype=torch.float32)
        high = torch.tensor(config.action_high or [np.inf] * config.action_dim, dtype=torch.float32)
        self.register_buffer("action_low", low, persistent=False)
        self.register_buffer("action_high", high, persistent=False)

    @classmethod
    def build(cls, config: WorldModelConfig, device: torch.device | str | None = None, encoder: nn.Module | None = None) -> "WorldModel":
        """A new, untrained world model on ``device`` (its encoder loaded as the config says)."""
        encoder = encoder if encoder is not None else encoder_from_config(config, device)
        return cls(config, encoder).to(device or "cpu")

    # --- properties the planner and the server rely on -------------------------------------
    @property
    def history(self) -> int:
        return self.config.history

    @property
    def latent_shape(self) -> tuple[int, int]:
        n, d = self.config.latent_shape
        return (n, d)

    @property
    def step_action_dim(self) -> int:
        return self.config.step_action_dim

    @property
    def novelty_train_mean(self) -> float:
        return float(self.config.novelty_train_mean)

    @property
    def device(self) -> torch.device:
        return self.action_mean.device

    def set_action_stats(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Store the training split's model-step action statistics (A,) in the model and its config."""
        self.action_mean.copy_(mean)
        self.action_std.copy_(std.clamp_min(1e-6))
        self.config.action_mean = [float(v) for v in self.action_mean]
        self.config.action_std = [float(v) for v in self.action_std]

    def set_action_bounds(self, low: list[float], high: list[float]) -> None:
        """Store the scene's bounds of one environment action (action_dim,) in scene units."""
        self.action_low.copy_(torch.as_tensor(low, dtype=torch.float32))
        self.action_high.copy_(torch.as_tensor(high, dtype=torch.float32))
        self.config.action_low = [float(v) for v in low]
        self.config.action_high = [float(v) for v in high]

    # --- the verbs ----------------------------------------------------------------------------
    @torch.no_grad()
    def encode(self, images: np.ndarray | torch.Tensor) -> torch.Tensor:
        """uint8 images (B, H_img, W_img, 3), any size -> latents (B, N, D) float32 (eq. 1)."""
        return self.encoder.encode_images(images).float()

    @torch.no_grad()
    def encode_normalized(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised float images (B, 3, S, S) -> latents (B, N, D)."""
        return self.encoder.patch_tokens(x).float()

    def rollout(self, z_history: torch.Tensor, actions: torch.Tensor, past_actions: torch.Tensor | None = None) -> torch.Tensor:
        """(B, H, N, D) latent history + normalised actions (B, T, A) -> predicted (B, T, N, D) (eq. 2)."""
        return self.transition.rollout(z_history, actions, past_actions)

    def novelty(self, z: torch.Tensor) -> torch.Tensor:
        """VAE reconstruction MSE per latent (eq. 3): (B, N, D) -> (B,), (B, T, N, D) -> (B, T)."""
        return self.vae.score(z)

    @torch.no_grad()
    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Latents (B, [T,] N, D) -> uint8 images (B, [T,] S, S, 3)."""
        lead = z.shape[:-2]
        images = self.decoder(z.reshape(-1, *self.latent_shape))
        return to_uint8_images(images).reshape(*lead, *images.shape[-2:], 3)

    def normalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Scene units -> z-scored model-step actions, (..., A)."""
        return (actions - self.action_mean) / self.action_std

    def denormalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Z-scored model-step actions -> scene units, (..., A)."""
        return actions * self.action_std + self.action_mean
