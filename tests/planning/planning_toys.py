"""Toy world models for the planner tests: linear dynamics in a tiny latent space.

They satisfy :class:`wmvae.planning.PlanningModel` and compute every sample with
element-wise operations and per-row reductions only, so each sample's outputs are bitwise
independent of what else is in the batch.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from torch import Tensor


class LinearToyModel:
    """z_{t+1} = z_t + B_t a_t on the flattened latent (N*D,), with affine action normalisation.

    Args:
        b: (N*D, A) one matrix for every step, or (T_b, N*D, A) one per step (the last one
            is reused after T_b steps).
        latent_shape: (N, D).
        action_mean, action_std: (A,) scene = normalised * std + mean (identity by default).
        action_low, action_high: bounds in scene units, (A,) or per environment action.
        novelty_fn: (M, N*D) -> (M,) reconstruction-style score; zero when None.
    """

    def __init__(
        self,
        b: Tensor,
        *,
        latent_shape: tuple[int, int],
        history: int = 1,
        action_mean: Tensor | None = None,
        action_std: Tensor | None = None,
        action_low: Tensor | float = -math.inf,
        action_high: Tensor | float = math.inf,
        novelty_fn: Callable[[Tensor], Tensor] | None = None,
        novelty_train_mean: float = 0.0,
    ) -> None:
        b = torch.as_tensor(b, dtype=torch.float32)
        self.b = b if b.ndim == 3 else b[None]
        self.latent_shape = latent_shape
        self.history = history
        self.step_action_dim = self.b.shape[-1]
        a = self.step_action_dim
        self.device = torch.device("cpu")
        self.action_mean = torch.zeros(a) if action_mean is None else torch.as_tensor(action_mean, dtype=torch.float32)
        self.action_std = torch.ones(a) if action_std is None else torch.as_tensor(action_std, dtype=torch.float32)
        low = torch.as_tensor(action_low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(action_high, dtype=torch.float32).reshape(-1)
        self.action_low = low.expand(a).clone() if low.numel() == 1 else low
        self.action_high = high.expand(a).clone() if high.numel() == 1 else high
        self.novelty_fn = novelty_fn
        self.novelty_train_mean = novelty_train_mean
        self.rollout_calls = 0
        self.novelty_calls = 0
        self.rollout_rows: list[int] = []

    def rollout(self, z_history: Tensor, actions: Tensor) -> Tensor:
        """(B, H, N, D), normalised (B, T, A) -> (B, T, N, D)."""
        self.rollout_calls += 1
        self.rollout_rows.append(actions.shape[0])
        n, d = self.latent_shape
        z = z_history[:, -1].reshape(-1, n * d)
        scene = self.denormalize_actions(actions)
        out = []
        for t in range(actions.shape[1]):
            bt = self.b[min(t, self.b.shape[0] - 1)]
            z = z + (bt[None] * scene[:, t, None, :]).sum(-1)
            out.append(z)
        return torch.stack(out, dim=1).reshape(actions.shape[0], actions.shape[1], n, d)

    def novelty(self, z: Tensor) -> Tensor:
        """(B, T, N, D) -> (B, T)."""
        self.novelty_calls += 1
        lead = z.shape[:-2]
        flat = z.reshape(-1, z.shape[-2] * z.shape[-1])
        if self.novelty_fn is None:
            return flat.new_zeros(flat.shape[0]).reshape(lead)
        return self.novelty_fn(flat).reshape(lead)

    def normalize_actions(self, a: Tensor) -> Tensor:
        return (a - self.action_mean) / self.action_std

    def denormalize_actions(self, a: Tensor) -> Tensor:
        return a * self.action_std + self.action_mean


class FusedToyModel(LinearToyModel):
    """The same toy with a fused ``rollout_with_novelty``."""

    fused_calls = 0

    def rollout_with_novelty(self, z_history: Tensor, actions: Tensor) -> tuple[Tensor, Tensor]:
        self.fused_calls += 1
        z = self.rollout(z_history, actions)
        return z, self.novelty(z)


def nearest_neighbour_novelty(points: Tensor) -> Callable[[Tensor], Tensor]:
    """A memory 'autoencoder' fitted on ``points`` (M, K): it reconstructs z as the nearest
    training latent, so L_r = MSE(nearest point, z), zero on the training data."""
    points = torch.as_tensor(points, dtype=torch.float32)

    def score(z: Tensor) -> Tensor:
        return (z[:, None, :] - points[None]).square().mean(-1).amin(-1)

    return score


def upper_arc(count: int = 200) -> Tensor:
    """(count, 2) points on the upper half circle from (0, 0) over (1, 1) to (2, 0)."""
    theta = torch.linspace(0.0, math.pi, count)
    return torch.stack([1.0 + torch.cos(theta), torch.sin(theta)], dim=1)


def slot_toy(**kwargs) -> LinearToyModel:
    """Three steps, each action moves its own pair of latent numbers (slot t, bounds +-1.5): the
    optimal sequence is unique, the goal's slots themselves. ``kwargs`` go to :class:`LinearToyModel`."""
    b = torch.zeros(3, 6, 2)
    for t in range(3):
        b[t, 2 * t : 2 * t + 2] = torch.eye(2)
    return LinearToyModel(b, latent_shape=(3, 2), action_low=-1.5, action_high=1.5, **kwargs)
