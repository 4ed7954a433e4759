"""The novelty detector: a VAE over the latent state (paper section "Novelty Detection Model").

:class:`NoveltyVAE` (``vae.kind = "conv"``, the default) sees a latent z (N, D) as a D-channel
image of h x w patches: conv stages encode it to a Gaussian latent map, transposed convs decode
it back. :class:`FCNoveltyVAE` (``"fc"``) flattens z and uses fully connected layers, as the
paper does for its ResNet backbone. Either way the novelty score of a latent is the
reconstruction MSE (eq. 3), computed from the posterior mean so that it is deterministic;
:func:`build_vae` picks the class from the config.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from wmvae.config import VAEConfig


def grid_side(num_patches: int) -> int:
    side = math.isqrt(num_patches)
    if side * side != num_patches:
        raise ValueError(f"the patch grid must be square, got N={num_patches}")
    return side


def to_grid(z: torch.Tensor) -> torch.Tensor:
    """(B, N, D) -> (B, D, h, w)."""
    b, n, d = z.shape
    side = grid_side(n)
    return z.transpose(1, 2).reshape(b, d, side, side)


def from_grid(x: torch.Tensor) -> torch.Tensor:
    """(B, D, h, w) -> (B, N, D)."""
    b, d, h, w = x.shape
    return x.reshape(b, d, h * w).transpose(1, 2)


class VAEBase(nn.Module):
    """What both VAEs share: input standardisation, the training loss and the novelty score.

    The input is standardised per channel with statistics of the training latents (buffers
    ``input_mean`` / ``input_std``, set by the trainer) so that one architecture suits any
    encoder; the reconstruction and the score are in the original latent units. Subclasses give
    :meth:`encode` (z -> posterior mean and log-variance) and :meth:`decode`.
    """

    def __init__(self, latent_shape: tuple[int, int], cfg: VAEConfig) -> None:
        super().__init__()
        self.num_patches, self.latent_dim = latent_shape
        self.cfg = cfg
        self.register_buffer("input_mean", torch.zeros(self.latent_dim))
        self.register_buffer("input_std", torch.ones(self.latent_dim))

    def encode(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    @torch.no_grad()
    def set_input_stats(self, latents: torch.Tensor) -> None:
        """Set the per-channel standardisation from training latents (..., D)."""
        flat = latents.reshape(-1, self.latent_dim).float()
        self.input_mean.copy_(flat.mean(0))
        self.input_std.copy_(flat.std(0).clamp_min(1e-6))

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Training pass with the reparameterisation trick: returns (reconstruction, mu, logvar)."""
        mu, logvar = self.encode(z)
        sample = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if self.training else mu
        return self.decode(sample), mu, logvar

    def loss(self, z: torch.Tensor) -> dict[str, torch.Tensor]:
        """Reconstruction MSE (in standardised units, so channels weigh alike) + beta * KL."""
        recon, mu, logvar = self(z)
        scale = self.input_std
        recon_loss = F.mse_loss(recon / scale, z / scale)
        kl = -0.5 * torch.mean(1 + logvar - mu.pow(2) - logvar.exp())
        return {"loss": recon_loss + self.cfg.beta * kl, "recon": recon_loss, "kl": kl}

    def score(self, z: torch.Tensor) -> torch.Tensor:
        """Novelty L_r = MSE(y, z) per latent (eq. 3). z: (B, N, D) or (B, T, N, D) -> (B,) or (B, T).

        Uses the posterior mean, so the score is deterministic.
        """
        lead = z.shape[:-2]
        flat = z.reshape(-1, self.num_patches, self.latent_dim)
        mu, _ = self.encode(flat)
        recon = self.decode(mu)
        return (recon - flat).pow(2).mean(dim=(1, 2)).reshape(lead)

    @torch.no_grad()
    def flops_per_score(self) -> int:
        """Multiply-add FLOPs (2 per MAC) of :meth:`score` on one latent: every conv, transposed
        conv and linear layer that score runs (encoder, mean and log-variance heads, decoder),
        counted by running one latent through with hooks; element-wise work is left out."""
        total = 0

        def hook(module: nn.Module, inputs: tuple[torch.Tensor, ...], output: torch.Tensor) -> None:
            nonlocal total
            if isinstance(module, nn.Linear):
                total += 2 * output.numel() * module.in_features
                return
            k = module.kernel_size[0] * module.kernel_size[1] // module.groups
            if isinstance(module, nn.ConvTranspose2d):  # every input pixel scatters into out_channels x k
                total += 2 * inputs[0].numel() * module.out_channels * k
            else:
                total += 2 * output.numel() * module.in_channels * k

        layers = [m for m in self.modules() if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear))]
        handles = [m.register_forward_hook(hook) for m in layers]
        try:
            p = next(self.parameters())
            mu, _ = self.encode(torch.zeros(1, self.num_patches, self.latent_dim, device=p.device, dtype=p.dtype))
            self.decode(mu)
        finally:
            for h in handles:
                h.remove()
        return total


class NoveltyVAE(VAEBase):
    """Conv VAE over (D, h, w) patch grids (``vae.kind = "conv"``)."""

    def __init__(self, latent_shape: tuple[int, int], cfg: VAEConfig) -> None:
        super().__init__(latent_shape, cfg)
        self.side = grid_side(self.num_patches)
        chans = list(cfg.hidden_channels)
        enc: list[nn.Module] = [nn.Conv2d(self.latent_dim, chans[0], 3, padding=1), nn.GELU()]
        for c_in, c_out in zip(chans[:-1], chans[1:]):
            enc += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.GELU()]
        self.encoder = nn.Sequential(*enc)
        self.to_mu = nn.Conv2d(chans[-1], cfg.latent_channels, 1)
        self.to_logvar = nn.Conv2d(chans[-1], cfg.latent_channels, 1)
        self.from_latent = nn.Sequential(nn.Conv2d(cfg.latent_channels, chans[-1], 1), nn.GELU())
        rev = chans[::-1]
        self.up = nn.ModuleList(nn.ConvTranspose2d(c_in, c_out, 3, stride=2, padding=1) for c_in, c_out in zip(rev[:-1], rev[1:]))
        self.out = nn.Conv2d(chans[0], self.latent_dim, 3, padding=1)
        # Grid sides after each encoder stage, so the decoder can undo odd sizes exactly.
        sides = [self.side]
        for _ in chans[1:]:
            sides.append((sides[-1] + 1) // 2)
        self._up_sides = sides[::-1][1:]

    def encode(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """z: (B, N, D) -> posterior mean and log-variance, each (B, C, h', w')."""
        x = to_grid((z - self.input_mean) / self.input_std)
        hidden = self.encoder(x)
        return self.to_mu(hidden), self.to_logvar(hidden).clamp(-30.0, 20.0)

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """latent: (B, C, h', w') -> reconstruction (B, N, D) in latent units."""
        x = self.from_latent(latent)
        for layer, side in zip(self.up, self._up_sides):
            x = F.gelu(layer(x, output_size=[side, side]))
        return from_grid(self.out(x)) * self.input_std + self.input_mean


class FCNoveltyVAE(VAEBase):
    """Fully connected VAE over the flattened latent (``vae.kind = "fc"``): the paper's novelty
    model for its ResNet backbone. ``hidden_channels`` are the hidden layers' widths,
    ``latent_channels`` the size of the Gaussian latent vector."""

    def __init__(self, latent_shape: tuple[int, int], cfg: VAEConfig) -> None:
        super().__init__(latent_shape, cfg)
        widths = [self.num_patches * self.latent_dim, *cfg.hidden_channels]
        enc: list[nn.Module] = []
        for w_in, w_out in zip(widths[:-1], widths[1:]):
            enc += [nn.Linear(w_in, w_out), nn.GELU()]
        self.encoder = nn.Sequential(*enc)
        self.to_mu = nn.Linear(widths[-1], cfg.latent_channels)
        self.to_logvar = nn.Linear(widths[-1], cfg.latent_channels)
        rev = widths[::-1]
        dec: list[nn.Module] = [nn.Linear(cfg.latent_channels, rev[0]), nn.GELU()]
        for w_in, w_out in zip(rev[:-2], rev[1:-1]):
            dec += [nn.Linear(w_in, w_out), nn.GELU()]
        dec.append(nn.Linear(rev[-2], rev[-1]))
        self.decoder = nn.Sequential(*dec)

    def encode(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """z: (B, N, D) -> posterior mean and log-variance, each (B, C)."""
        hidden = self.encoder(((z - self.input_mean) / self.input_std).flatten(1))
        return self.to_mu(hidden), self.to_logvar(hidden).clamp(-30.0, 20.0)

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """latent: (B, C) -> reconstruction (B, N, D) in latent units."""
        out = self.decoder(latent).reshape(-1, self.num_patches, self.latent_dim)
        return out * self.input_std + self.input_mean


def build_vae(latent_shape: tuple[int, int], cfg: VAEConfig) -> VAEBase:
    """The novelty VAE that ``cfg.kind`` names."""
    return FCNoveltyVAE(latent_shape, cfg) if cfg.kind == "fc" else NoveltyVAE(latent_shape, cfg)
