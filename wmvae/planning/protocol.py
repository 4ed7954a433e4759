"""What the planner needs from a world model: a small structural protocol.

:class:`wmvae.world_model.WorldModel` satisfies it, and so does any toy model in the tests.
The planner never imports the facade; it only calls these verbs.

Shapes: ``B`` batch, ``T`` steps, ``H`` history frames, ``N`` patches, ``D`` latent
channels, ``A`` numbers in one model-step action (``frameskip * action_dim``).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch
from torch import Tensor


@runtime_checkable
class PlanningModel(Protocol):
    """The world-model surface the CEM planner uses.

    Optional extras, used when present (looked up with ``hasattr``):

    - ``rollout_with_novelty(z_history, actions) -> (z_pred, novelty)``: a fused
      :meth:`rollout` + :meth:`novelty`, same shapes as the two calls;
    - ``novelty_train_mean: float``: the mean novelty score on the training latents, used
      when a problem asks for normalised novelty.
    """

    history: int
    """H: latent frames of history the predictor sees."""
    step_action_dim: int
    """A: numbers in one normalised model-step action."""
    latent_shape: tuple[int, int]
    """(N, D) of one latent."""
    device: torch.device
    action_low: Tensor
    """Lower action bound in scene units: (A,), or (action_dim,) per environment action
    (the planner tiles it ``frameskip`` times)."""
    action_high: Tensor
    """Upper action bound in scene units, shaped like ``action_low``."""

    def rollout(self, z_history: Tensor, actions: Tensor) -> Tensor:
        """(B, H, N, D) latent history + normalised actions (B, T, A) -> predicted (B, T, N, D) (eq. 2)."""
        ...

    def novelty(self, z: Tensor) -> Tensor:
        """Per-latent reconstruction MSE L_r (eq. 3): (B, T, N, D) -> (B, T)."""
        ...

    def normalize_actions(self, a: Tensor) -> Tensor:
        """Scene units -> normalised, (..., A)."""
        ...

    def denormalize_actions(self, a: Tensor) -> Tensor:
        """Normalised -> scene units, (..., A)."""
        ...
