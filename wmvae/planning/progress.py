"""What every planner's per-problem state records between iterations: the best plan so far,
the iteration count and why it stopped (:class:`PlanProgress`), and the set-up every planner
shares: a problem's action bounds and its initial mean (:func:`action_bounds`,
:func:`initial_mean`)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from wmvae.planning.problem import STOP_CANCELLED, PlanProblem

if TYPE_CHECKING:
    from wmvae.planning.protocol import PlanningModel


def action_bounds(model: "PlanningModel", problem: PlanProblem, device: torch.device) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(low, high) in scene units and (low, high) normalised, each (A,), of one model-step action:
    the problem's override or the model's, tiled ``frameskip`` times; unbounded without either."""
    a = int(model.step_action_dim)
    low = problem.action_low if problem.action_low is not None else getattr(model, "action_low", None)
    high = problem.action_high if problem.action_high is not None else getattr(model, "action_high", None)
    if low is None or high is None:
        low, high = torch.full((a,), -math.inf), torch.full((a,), math.inf)
    out = []
    for name, b in (("action_low", low), ("action_high", high)):
        b = torch.as_tensor(b, dtype=torch.float32).reshape(-1).to(device)
        if b.numel() == 0 or a % b.numel() != 0:
            raise ValueError(f"{name} must have A = {a} entries or a divisor of A, got {b.numel()}")
        # Per environment action (action_dim,): one model step is frameskip of them.
        out.append(b.repeat(a // b.numel()))
    low, high = out
    if bool(torch.isnan(low).any() | torch.isnan(high).any()) or bool((low > high).any()):
        raise ValueError("action bounds must be ordered (low <= high) and not NaN")
    with torch.no_grad():
        # Per-dimension monotone normalisation (the facade z-scores): bounds map to bounds.
        nl = model.normalize_actions(low).to(device, torch.float32)
        nh = model.normalize_actions(high).to(device, torch.float32)
    return low, high, torch.minimum(nl, nh), torch.maximum(nl, nh)


def initial_mean(problem: PlanProblem, width: int, device: torch.device) -> Tensor:
    """(T, A) the warm start, padded after its end (or truncated) with the prior mean 0."""
    mean = torch.zeros(problem.horizon, width, device=device)
    if problem.warm_start is not None:
        warm = problem.warm_start[: problem.horizon].to(device)
        mean[: warm.shape[0]] = warm
    return mean


def scene_units(model: "PlanningModel", actions: Tensor, low: Tensor, high: Tensor) -> Tensor:
    """(..., A) normalised actions -> scene units, clamped to [low, high] (A,)."""
    with torch.no_grad():
        return torch.minimum(torch.maximum(model.denormalize_actions(actions), low), high)


def initial_elites(problem: PlanProblem, width: int, device: torch.device) -> Tensor | None:
    """(E, T, A) the warm elites, padded after their end (or truncated) with the prior mean 0; None without."""
    if problem.warm_elites is None:
        return None
    elites = torch.zeros(problem.warm_elites.shape[0], problem.horizon, width, device=device)
    warm = problem.warm_elites[:, : problem.horizon].to(device)
    elites[:, : warm.shape[1]] = warm
    return elites


def initial_sequences(problem: PlanProblem, count: int, width: int, low: Tensor, high: Tensor, device: torch.device) -> Tensor:
    """(count, T, A) start sequences of a restarting planner (gd, lm), normalised, within the
    normalised bounds ``low`` / ``high`` (A,): sequence 0 is the warm start (or the prior mean 0),
    the next ones the problem's ``warm_elites`` if it has any, the others the warm start plus
    ``init_std`` Gaussian noise from the problem's own seed."""
    mean = initial_mean(problem, width, device)
    generator = torch.Generator(device="cpu").manual_seed(problem.seed)
    noise = torch.randn(count, problem.horizon, width, generator=generator).to(device) * problem.init_std
    noise[0] = 0.0
    sequences = mean + noise
    elites = initial_elites(problem, width, device)
    if elites is not None:
        sequences[1 : 1 + elites.shape[0]] = elites
    return torch.minimum(torch.maximum(sequences, low), high)


@dataclass(eq=False)
class PlanProgress:
    """The common part of a planner state; actions are normalised, tensors on the planner's device."""

    problem: PlanProblem
    iteration: int = 0
    """Iterations run so far."""
    done: bool = False
    stop_reason: str = ""
    best_cost: float = math.inf
    """Lowest eq. 4 cost evaluated so far (float64)."""
    best_goal_cost: float = math.inf
    best_novelty_cost: float = 0.0
    best_actions: Tensor | None = None
    """(T, A) the lowest-cost trajectory evaluated so far."""
    best_latents: Tensor | None = field(default=None, repr=False)
    """(T, N, D) its predicted latents."""
    best_novelty: Tensor | None = None
    """(T,) its raw per-step L_r (filled at result time when w = 0)."""
    stale: int = 0
    """Iterations in a row without an improvement above ``min_improvement``."""
    cost_history: list[float] = field(default_factory=list)
    """Best cost of each iteration."""
    _t_start: float = field(default_factory=time.perf_counter, repr=False)
    _t_end: float | None = field(default=None, repr=False)

    @property
    def horizon(self) -> int:
        return self.problem.horizon

    def cancel(self) -> None:
        """Stop planning this problem; ``result()`` then returns the best trajectory so far."""
        if not self.done:
            self._finish(STOP_CANCELLED)

    def _scene_actions(self, model: "PlanningModel", low: Tensor, high: Tensor) -> Tensor:
        """(T, A) the best trajectory in scene units within [low, high]; fills ``best_novelty``.

        With w = 0 the cost never needed the novelty, so it is computed once here for the
        returned trajectory alone (the same whatever was batched alongside)."""
        with torch.no_grad():
            if self.best_novelty is None:
                self.best_novelty = step_novelty(model, self.problem.z_start, self.best_actions, self.best_latents)
            return scene_units(model, self.best_actions, low, high)

    def offer(self, total: Tensor, goal: Tensor, x: Tensor, z: Tensor, novelty: Tensor | None) -> None:
        """Keep the lowest-cost of ``k`` evaluated sequences if it beats the best so far: eq. 4
        costs ``total`` and goal costs ``goal`` (k,), normalised actions ``x`` (k, T, A), their
        predicted latents ``z`` (k, T, N, D) and per-step novelty (k, T) or None (w = 0)."""
        i = int(torch.argmin(total))
        if float(total[i]) < self.best_cost or self.best_actions is None:
            self.best_cost, self.best_goal_cost = float(total[i]), float(goal[i])
            self.best_novelty_cost = self.best_cost - self.best_goal_cost
            self.best_actions, self.best_latents = x[i].clone(), z[i].clone()
            self.best_novelty = novelty[i].clone() if novelty is not None else None

    def _finish(self, reason: str) -> None:
        self.done = True
        self.stop_reason = reason
        self._t_end = time.perf_counter()


@dataclass(eq=False)
class RestartProgress(PlanProgress):
    """The state of a planner that refines a few sequences (restarts), picked from seed candidates
    when it starts (gd, lm)."""

    actions: Tensor = field(kw_only=True)
    """(R, T, A) the current sequences, normalised; before seeding, the (seed_samples, T, A) candidates."""
    seeded: bool = True
    """False until the candidates of ``seed_samples`` have been scored and the restarts picked."""


def step_novelty(model: "PlanningModel", z_start: Tensor, actions: Tensor, latents: Tensor) -> Tensor:
    """(T,) the model's per-step novelty of one trajectory: the VAE's score of its predicted
    latents (T, N, D), or, for a model whose ``novelty_source`` needs the actions (dropout
    disagreement), the score of rolling the normalised actions (T, A) out from z_start (H, N, D)."""
    if getattr(model, "novelty_source", "vae") == "vae":
        return model.novelty(latents[None])[0]
    history = z_start.to(device=actions.device, dtype=torch.float32)[None]
    return model.rollout_with_novelty(history, actions[None])[1][0]
