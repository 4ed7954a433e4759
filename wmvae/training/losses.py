"""The training losses of the three stages (the VAE's own loss is ``wmvae.models.vae.VAEBase.loss``)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def normalise_images(images_u8: torch.Tensor, device: torch.device) -> torch.Tensor:
    """uint8 (B, 3, S, S) -> float (B, 3, S, S) with mean 0.5 and std 0.5 (DINO-WM's normalisation)."""
    return (images_u8.to(device, torch.float32) / 255.0 - 0.5) / 0.5


def transition_loss(transition: torch.nn.Module, z: torch.Tensor, actions: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """One-step teacher forcing: z (B, H, N, D), normalised actions (B, H, A), targets (B, H, N, D).

    The predictor's output is already cut to the D visual channels (the action channels are
    not predicted); the target is detached, as the encoder is frozen.
    """
    return F.mse_loss(transition(z, actions).float(), target.detach().float())


def rollout_loss(
    transition: torch.nn.Module, z_history: torch.Tensor, past_actions: torch.Tensor, actions: torch.Tensor, target: torch.Tensor
) -> torch.Tensor:
    """Open-loop K-step loss: history (B, H, N, D), past actions (B, H-1, A), actions (B, K, A),
    targets (B, K, N, D). Gradients flow through the fed-back predictions, so the model learns
    to correct the drift of its own rollouts, which is what the planner scores."""
    return F.mse_loss(transition.rollout(z_history, actions, past_actions).float(), target.detach().float())


def decoder_loss(decoder: torch.nn.Module, z: torch.Tensor, images_u8: torch.Tensor) -> torch.Tensor:
    """Pixel MSE of decoding detached latents (B, N, D) against uint8 frames (B, 3, S, S)."""
    target = normalise_images(images_u8, z.device)
    return F.mse_loss(decoder(z.detach()).float(), target)
