"""The planning contracts: what a planner needs from a world model (:class:`PlanningModel`)
and what the engine, MPC and the benchmarks need from a planner (:class:`Planner`).

:class:`wmvae.world_model.WorldModel` satisfies the first, and so does any toy model in the
tests; the planner never imports the facade, it only calls these verbs.
:class:`wmvae.planning.CEMPlanner` satisfies the second.

Shapes: ``B`` batch, ``T`` steps, ``H`` history frames, ``N`` patches, ``D`` latent
channels, ``A`` numbers in one model-step action (``frameskip * action_dim``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol, Sequence, runtime_checkable

import torch
from torch import Tensor

if TYPE_CHECKING:
    from wmvae.planning.problem import Plan, PlanProblem


@runtime_checkable
class PlanningModel(Protocol):
    """The world-model surface the CEM planner uses.

    Optional extras, used when present (looked up with ``hasattr``):

    - ``rollout_with_novelty(z_history, actions) -> (z_pred, novelty)``: a fused
      :meth:`rollout` + :meth:`novelty`, same shapes as the two calls;
    - ``novelty_train_mean: float``: the mean novelty score on the training latents, used
      when a problem asks for normalised novelty (``dropout_train_mean`` with the dropout
      source; :func:`wmvae.planning.problem.novelty_unit`);
    - ``novelty_source: str``: 'vae' (the default) when ``novelty`` of the predicted latents is
      the score; any other source (the dropout disagreement) needs the actions, so the
      planners read it from ``rollout_with_novelty`` alone.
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


class PlannerState(Protocol):
    """One problem being planned, between the planner's steps."""

    problem: "PlanProblem"
    done: bool
    """True once it stopped (iteration limit, convergence or :meth:`cancel`)."""
    iteration: int
    """Iterations run so far."""

    @property
    def next_step_rows(self) -> int:
        """Rollouts of one trajectory that its next step costs (a back-propagated one counts
        1 + :data:`wmvae.planning.cem.BACKWARD_COST`)."""
        ...

    def cancel(self) -> None:
        """Stop planning it; :meth:`result` then returns the best plan so far."""
        ...

    def result(self) -> "Plan":
        """The best plan so far (at least one step must have run)."""
        ...


@runtime_checkable
class Planner(Protocol):
    """A batched, steppable planner over one :class:`PlanningModel`.

    The server's engine calls :meth:`start` for each admitted problem and then :meth:`step`
    over every unfinished state of the model, one iteration at a time, so that requests
    arriving mid-plan join the next world-model batch; :meth:`plan` runs problems to the end.
    """

    @staticmethod
    def plan_rows(samples: int, topk: int, iterations: int, options: Any, parameters: int = 1) -> int:
        """Rollouts of one trajectory that a plan of these settings costs in all (as :attr:`PlannerState.next_step_rows`);
        ``parameters`` is T * A, the numbers of one action sequence (a finite-difference Jacobian costs that many)."""
        ...

    @staticmethod
    def widest_step(samples: int, options: Any, parameters: int = 1) -> int:
        """The most trajectories one step of such a plan rolls out (what admission and the memory estimate count)."""
        ...

    def start(self, problem: "PlanProblem") -> PlannerState:
        """Validate ``problem`` against the model and set up its state (no model call); ValueError names the field."""
        ...

    def step(self, states: Sequence[PlannerState]) -> None:
        """Advance every unfinished state by one iteration, batched over the model."""
        ...

    def plan(self, problems: Sequence["PlanProblem"]) -> list["Plan"]:
        """Plan every problem to completion."""
        ...
