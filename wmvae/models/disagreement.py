"""The predictor's own uncertainty: the disagreement of S rollouts with its dropout on.

Monte Carlo dropout reads a network trained with dropout as an ensemble of its sub-networks.
Here each of the S draws is ONE sub-network for the whole batch: every dropout mask is drawn
for one row and shared by all rows of the call (:class:`SharedMaskDropout`), and the
attention-weight dropout is off. So a trajectory's score is a function of its start and its
actions alone, whatever else is in the batch, and every candidate of a plan is judged by the
same S sub-networks (common random numbers: differences between candidates are not mask noise).
The masks are seeded per call (:data:`DROPOUT_SEED`): the same inputs score the same.

Shapes: ``B`` trajectories, ``T`` steps, ``H`` history, ``N`` patches, ``D`` channels, ``A`` actions.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from wmvae.models.predictor import Attention, TransitionModel

DROPOUT_SEED = 0
"""Seed of the masks of every disagreement call."""


class SharedMaskDropout(nn.Module):
    """Inverted dropout with one mask per call, (1, ...) broadcast over the batch dimension."""

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = float(p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = torch.empty((1, *x.shape[1:]), device=x.device, dtype=x.dtype).bernoulli_(1.0 - self.p)
        return x * keep / (1.0 - self.p)


def has_dropout(transition: TransitionModel) -> bool:
    """True when some dropout of the predictor is > 0 (the disagreement is then not zero)."""
    return any(isinstance(m, nn.Dropout) and m.p > 0 for m in transition.modules())


def dropout_predictor(transition: TransitionModel) -> TransitionModel:
    """A float32 copy of ``transition`` in training mode, its dropouts shared-mask, attention
    dropout off, no gradients: the net :func:`disagreement` draws from. The original is untouched."""
    net = copy.deepcopy(transition).float().train()
    net.requires_grad_(False)
    for parent in list(net.modules()):
        if isinstance(parent, Attention):
            parent.dropout = 0.0
        for name, child in list(parent.named_children()):
            if isinstance(child, nn.Dropout):
                setattr(parent, name, SharedMaskDropout(child.p))
    return net


@torch.no_grad()
def disagreement(
    net: TransitionModel, samples: int, z_history: torch.Tensor, actions: torch.Tensor, past_actions: torch.Tensor | None = None,
    *, seed: int = DROPOUT_SEED,
) -> torch.Tensor:
    """(B, H, N, D), (B, T, A) [, (B, H-1, A)] -> (B, T): the unbiased variance of ``samples``
    rollouts of ``net`` (a :func:`dropout_predictor`) per element, averaged over patches and
    channels, with the masks of ``seed``. Welford's update keeps one draw in memory at a time."""
    if samples < 2:
        raise ValueError(f"dropout samples must be >= 2 (a variance over samples), got {samples}")
    z_history, actions = z_history.float(), actions.float()
    past = past_actions.float() if past_actions is not None else None
    dev = z_history.device
    mean = m2 = None
    with torch.random.fork_rng(devices=[dev.index or 0] if dev.type == "cuda" else []):
        torch.manual_seed(seed)
        for i in range(1, samples + 1):
            draw = net.rollout(z_history, actions, past).float()  # (B, T, N, D)
            if mean is None:
                mean, m2 = draw, torch.zeros_like(draw)
                continue
            delta = draw - mean
            mean = mean + delta / i
            m2 = m2 + delta * (draw - mean)
    return (m2 / (samples - 1)).mean(dim=(-2, -1))
