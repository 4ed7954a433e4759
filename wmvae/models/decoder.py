"""Visualisation decoder: patch grid -> RGB image (VQ-VAE-style decoder, no quantisation),
as DINO-WM uses. Trained on detached latents; it never influences planning."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from wmvae.config import DecoderConfig
from wmvae.models.vae import to_grid


class ResidualBlock(nn.Module):
    def __init__(self, channels: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.ReLU(), nn.Conv2d(channels, hidden, 3, padding=1), nn.ReLU(), nn.Conv2d(hidden, channels, 1)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.net(x)


class ImageDecoder(nn.Module):
    """(B, N, D) latents -> (B, 3, S, S) images normalised to [-1, 1] (mean 0.5, std 0.5).

    The trunk upsamples the h x w grid by 2**upsamples; the result is resized to
    ``output_size`` (the encoder's image size) so any patch grid fits.
    """

    def __init__(self, latent_dim: int, output_size: int, cfg: DecoderConfig) -> None:
        super().__init__()
        self.output_size = output_size
        c = cfg.channels
        layers: list[nn.Module] = [nn.Conv2d(latent_dim, c, 3, padding=1)]
        layers += [ResidualBlock(c, cfg.residual_channels) for _ in range(cfg.residual_blocks)]
        layers.append(nn.ReLU())
        for i in range(cfg.upsamples):
            c_out = 3 if i == cfg.upsamples - 1 else max(c // 2, 16)
            layers.append(nn.ConvTranspose2d(c, c_out, 4, stride=2, padding=1))
            if i < cfg.upsamples - 1:
                layers.append(nn.ReLU())
            c = c_out
        if cfg.upsamples == 0:
            layers.append(nn.Conv2d(c, 3, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """z: (B, N, D) -> (B, 3, S, S) in normalised image units."""
        x = self.net(to_grid(z))
        if x.shape[-1] != self.output_size:
            x = F.interpolate(x, size=(self.output_size, self.output_size), mode="bilinear", align_corners=False)
        return x

    def loss(self, z: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Pixel MSE against normalised target images (B, 3, S, S); z is detached by the caller."""
        return F.mse_loss(self(z), target)


def to_uint8_images(x: torch.Tensor) -> torch.Tensor:
    """(..., 3, S, S) normalised to [-1, 1] -> uint8 (..., S, S, 3)."""
    pixels = ((x.float().clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8)
    return pixels.movedim(-3, -1)
