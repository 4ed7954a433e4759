"""Gradient descent on the action sequence through the differentiable rollout (``planner='gd'``).

Each problem optimises ``samples`` action sequences at once (restarts): sequence 0 starts at
the warm start (or the prior mean 0), the next ones at the problem's ``warm_elites`` if it has
any, the others at the warm start plus ``init_std`` Gaussian noise. Every iteration rolls all of
them out with gradients, takes the eq. 4 cost of each,
``MSE(z_T, z_goal) + w * sum_t L_r(z_t)``, and moves each sequence one Adam step down its
own gradient, then clamps it to the action bounds (projected gradient descent). The plan is
the lowest-cost sequence evaluated in any iteration, as for CEM.

Two options spend the gradient steps better (:class:`GDOptions`): ``seed_samples`` draws that
many candidates the same way and scores them once without gradients (a forward pass each,
a third of a gradient step), so that the restarts begin at the lowest-cost of them rather
than at random; ``lr_final`` anneals the step size along a cosine, so that the last steps
settle into the minimum instead of circling it at the full step size. ``novelty_gradient``
scales the novelty term's share of the descent (0: the steps follow the goal cost alone, and
eq. 4 only picks the plan among the sequences evaluated).

Batching. :meth:`GradientPlanner.step` stacks the sequences of every state into one rollout
per chunk of rows; the rows are independent, so each chunk's cost is back-propagated on its
own and a chunk's activations are freed before the next chunk runs.

Shapes: ``R`` restarts (the problem's ``samples``), ``T`` horizon, ``A`` numbers in one
model-step action, ``N`` patches, ``D`` latent channels.
"""

from __future__ import annotations

import math
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from wmvae.planning.cem import BACKWARD_COST, PlannerStats
from wmvae.planning.problem import STOP_ITERATIONS, STOP_PATIENCE, Plan, PlanProblem
from wmvae.planning.progress import RestartProgress, action_bounds, initial_sequences, scene_units
from wmvae.planning.protocol import PlanningModel
from wmvae.planning.sampling import OptionError

# Backward passes keep the activations of a chunk: a quarter of the inference chunk's rows.
BACKWARD_CHUNK_SHARE = 4


@dataclass(frozen=True)
class GDOptions:
    """Adam on the normalised actions."""

    lr: float = 0.1
    """Adam step size, in normalised action units."""
    beta1: float = 0.9
    beta2: float = 0.999
    lr_final: float = 1.0
    """Step size of the last evaluated step as a share of ``lr``, reached along a cosine; 1: constant."""
    seed_samples: int = 0
    """Candidates scored once (forward only) before the first step; the restarts start from the
    ``samples`` lowest-cost of them. 0: the restarts are drawn directly."""
    keep_elites: float = 0.0
    """Fraction of the ``topk`` reported sequences that the plan answers as its ``elites``, for
    the next MPC step's ``warm_elites`` (its restarts then start where these ended); 0: none."""
    novelty_gradient: float = 1.0
    """Share of the novelty term's gradient in each step: 1 descends eq. 4 itself; 0 descends the
    goal cost alone while eq. 4 (the term included) still picks the plan among the sequences
    evaluated, so that the steps cannot chase what lowers the VAE's score rather than what the
    scene does."""

    def __post_init__(self) -> None:
        checks = (("lr", 0.0 < self.lr <= 10.0, "in (0, 10]"), ("beta1", 0.0 <= self.beta1 < 1.0, "in [0, 1)"),
                  ("beta2", 0.0 <= self.beta2 < 1.0, "in [0, 1)"), ("lr_final", 0.0 <= self.lr_final <= 1.0, "in [0, 1]"),
                  ("seed_samples", 0 <= self.seed_samples <= 100_000, "in [0, 100000]"),
                  ("keep_elites", 0.0 <= self.keep_elites <= 1.0, "in [0, 1]"),
                  ("novelty_gradient", 0.0 <= self.novelty_gradient <= 1.0, "in [0, 1]"))
        for name, ok, wanted in checks:
            if not (math.isfinite(getattr(self, name)) and ok):
                raise OptionError(name, f"must be {wanted}, got {getattr(self, name)!r}")

    def check_samples(self, samples: int) -> None:
        """The options' rule that involves the problem's ``samples`` (the restarts)."""
        if 0 < self.seed_samples < samples:
            raise OptionError("seed_samples", f"must be 0 or at least samples = {samples} (the restarts are picked from them), got {self.seed_samples}")

    def kept_elites(self, topk: int) -> int:
        """How many of the ``topk`` reported sequences the plan answers as ``elites`` (as iCEM's rule)."""
        return int(self.keep_elites * topk)


def annealed_lr(options: GDOptions, step: int, iterations: int) -> float:
    """Adam's step size at gradient step ``step`` (1-based) of ``iterations``: ``lr`` at the first
    step, falling along a cosine to ``lr * lr_final`` at the last step whose result is evaluated
    (step ``iterations - 1``; the update after the last evaluation is never scored)."""
    if options.lr_final == 1.0:
        return options.lr
    progress = min(1.0, (step - 1) / max(1, iterations - 2))
    return options.lr * (options.lr_final + (1.0 - options.lr_final) * 0.5 * (1.0 + math.cos(math.pi * progress)))


@dataclass(eq=False)
class GDState(RestartProgress):
    """One problem between gradient steps (create with :meth:`GradientPlanner.start`)."""

    last_costs: Tensor | None = None
    """(R,) eq. 4 cost of each sequence in the last iteration."""
    last_actions: Tensor | None = None
    """(R, T, A) the sequences the last iteration evaluated (``actions`` is one step further)."""
    _planner: "GradientPlanner | None" = field(default=None, repr=False)
    _m: Tensor | None = field(default=None, repr=False)
    _v: Tensor | None = field(default=None, repr=False)
    _low: Tensor | None = field(default=None, repr=False)  # (A,) normalised bounds
    _high: Tensor | None = field(default=None, repr=False)
    _scene_low: Tensor | None = field(default=None, repr=False)
    _scene_high: Tensor | None = field(default=None, repr=False)
    _novelty_divisor: float = field(default=1.0, repr=False)

    @property
    def next_step_rows(self) -> int:
        """Rollouts of one trajectory that the next step costs: the seed candidates (forward
        only), or every restart forward and back."""
        if not self.seeded:
            return int(self.actions.shape[0])
        return self.problem.samples * (1 + BACKWARD_COST)

    def result(self) -> Plan:
        if self.best_actions is None:
            raise RuntimeError("no gradient step has run for this problem yet: call GradientPlanner.step first")
        actions = self._scene_actions(self._planner.model, self._scene_low, self._scene_high)
        k = min(self.problem.topk, self.last_costs.numel())
        order = torch.sort(self.last_costs, stable=True).indices[:k]
        end = self._t_end if self._t_end is not None else time.perf_counter()
        keep = self.problem.options.kept_elites(k) if self.last_actions is not None else 0
        elites = self.last_actions[order[:keep].to(self.last_actions.device)] if keep > 0 else None
        return Plan(
            actions=actions.float().cpu().numpy(),
            actions_normalized=self.best_actions.float().cpu().numpy(),
            total_cost=float(self.best_cost), goal_cost=float(self.best_goal_cost), novelty_cost=float(self.best_novelty_cost),
            novelty=self.best_novelty.float().cpu().numpy(), iterations=self.iteration,
            stop_reason=self.stop_reason or "running", wall_time_s=end - self._t_start, seed=self.problem.seed,
            final_mean=self.actions[0].detach().float().cpu().numpy(), final_std=np.zeros_like(self.actions[0].cpu().numpy()),
            elite_indices=order.cpu().numpy().astype(np.int64), elite_costs=self.last_costs[order].cpu().numpy().astype(np.float64),
            cost_history=list(self.cost_history), predicted_latents=self.best_latents,
            elites=None if elites is None else scene_units(self._planner.model, elites, self._scene_low, self._scene_high).float().cpu().numpy(),
            elites_normalized=None if elites is None else elites.float().cpu().numpy(),
        )


class GradientPlanner:
    """Projected Adam over action sequences through a differentiable :class:`PlanningModel`.

    The problem's ``samples`` are the restarts, ``iterations`` the gradient steps, ``topk`` how
    many of the last iteration's sequences the plan reports as elites, ``init_std`` the spread
    of the restarts; ``patience`` / ``min_improvement`` stop early as for CEM. ``chunk`` bounds
    the rows of one backward pass (the engine sets it from its memory budget).
    """

    def __init__(self, model: PlanningModel, *, device: torch.device | str | None = None, chunk: int | None = None) -> None:
        self.model = model
        self.device = torch.device(device) if device is not None else torch.device(model.device)
        self.chunk = chunk
        self.stats = PlannerStats()
        """Rows rolled out (``rows``) and back-propagated (``backward_rows``) so far."""

    def plan(self, problems: Sequence[PlanProblem]) -> list[Plan]:
        states = [self.start(p) for p in problems]
        while not all(s.done for s in states):
            self.step(states)
        return [s.result() for s in states]

    @staticmethod
    def plan_rows(samples: int, topk: int, iterations: int, options: GDOptions, parameters: int = 1) -> int:
        """Rollouts of one trajectory that a plan of these settings costs in all: its seed
        candidates, then every restart forward and back in each iteration (``parameters`` does not matter)."""
        return options.seed_samples + iterations * samples * (1 + BACKWARD_COST)

    @staticmethod
    def widest_step(samples: int, options: GDOptions, parameters: int = 1) -> int:
        """The most trajectories one step rolls out: the seed candidates or the restarts."""
        return max(int(samples), options.seed_samples)

    def start(self, problem: PlanProblem) -> GDState:
        if not isinstance(problem.options, GDOptions):
            raise ValueError(f"PlanProblem.planner {problem.planner!r} is not planned by gradient descent")
        problem.validate(self.model)
        source = getattr(self.model, "novelty_source", "vae")
        if problem.novelty_weight > 0 and source != "vae":
            raise ValueError(
                f"PlanProblem.planner 'gd' descends the VAE's novelty score only; this model scores novelty by {source!r} "
                "(plan with cem, icem or mppi, or set novelty_weight 0)"
            )
        seeds = problem.options.seed_samples
        dev, a, t = self.device, int(self.model.step_action_dim), problem.horizon
        low, high, norm_low, norm_high = action_bounds(self.model, problem, dev)
        actions = initial_sequences(problem, seeds or problem.samples, a, norm_low, norm_high, dev)
        divisor = problem.novelty_divisor(self.model)
        moments = torch.zeros(problem.samples, t, a, device=dev)
        return GDState(
            problem=problem, actions=actions, seeded=seeds == 0, _planner=self, _m=moments, _v=moments.clone(),
            _low=norm_low, _high=norm_high, _scene_low=low, _scene_high=high, _novelty_divisor=divisor, _t_start=time.perf_counter(),
        )

    def step(self, states: Sequence[GDState]) -> None:
        """One Adam step of every unfinished state; all their sequences share the rollouts.

        A state still to be seeded (``seed_samples``) instead has its candidates scored, without
        gradients, and its restarts picked; its first Adam step comes with the next call."""
        active = [s for s in states if not s.done]
        for s in active:
            if s._planner is not self:
                raise ValueError("step() got a state that this planner did not start")
        t0 = time.perf_counter()
        seeding = [s for s in active if not s.seeded]
        descending = [s for s in active if s.seeded]
        chunk = self.chunk or getattr(self.model, "inference_chunk", None)
        for group, share, with_grad in ((seeding, 1, False), (descending, BACKWARD_CHUNK_SHARE, True)):
            if not group:
                continue
            rows = [(s, r) for s in group for r in range(s.actions.shape[0])]
            costs: dict[int, list[Tensor]] = {id(s): [] for s in group}
            grads: dict[int, list[Tensor]] = {id(s): [] for s in group}
            size = max(1, (chunk or len(rows)) // share)
            for r0 in range(0, len(rows), size):
                self._chunk(group, rows[r0 : r0 + size], costs, grads, with_grad)
            self.stats.rows += len(rows)
            self.stats.backward_rows += len(rows) if with_grad else 0
            for s in group:
                if with_grad:
                    self._update(s, torch.cat(costs[id(s)]), torch.cat(grads[id(s)]))
                else:
                    self._pick_restarts(s, torch.cat(costs[id(s)]))
        if active:
            self.stats.steps += 1
            self.stats.state_iterations += len(descending)
            self.stats.step_time_s += time.perf_counter() - t0

    def _pick_restarts(self, s: GDState, costs: Tensor) -> None:
        """Keep the ``samples`` lowest-cost candidates (ties: the earlier) as the restarts."""
        order = torch.sort(costs[:, 0], stable=True).indices[: s.problem.samples]
        s.actions = s.actions[order.to(s.actions.device)]
        s.last_costs = costs[order, 0]
        s.seeded = True

    def _chunk(self, active: list[GDState], rows: list[tuple[GDState, int]], costs: dict, grads: dict, with_grad: bool = True) -> None:
        """Roll out ``rows``, cost them (eq. 4) and, ``with_grad``, collect d cost / d actions per state.

        Rows of states with the same horizon go through the model in one call.
        """
        by_state: dict[int, list[int]] = {}
        for s, r in rows:
            by_state.setdefault(id(s), []).append(r)
        groups: dict[int, list[GDState]] = {}
        for s in active:
            if id(s) in by_state:
                groups.setdefault(s.problem.horizon, []).append(s)
        dtype = getattr(self.model, "inference_dtype", torch.float32)
        for states in groups.values():
            picked = [by_state[id(s)] for s in states]
            counts = [len(p) for p in picked]
            x = torch.cat([s.actions[p] for s, p in zip(states, picked)]).detach().requires_grad_(with_grad)  # (r, T, A)
            z_hist = torch.cat([s.problem.z_start.to(self.device)[None].expand(n, *s.problem.z_start.shape)
                                for s, n in zip(states, counts)])
            z_goal = torch.cat([s.problem.z_goal.to(self.device)[None].expand(n, *s.problem.z_goal.shape)
                                for s, n in zip(states, counts)])
            w = torch.cat([torch.full((n,), s.problem.novelty_weight / s._novelty_divisor, device=self.device)
                           for s, n in zip(states, counts)])
            w_descent = torch.cat([torch.full((n,), s.problem.options.novelty_gradient, device=self.device)
                                   for s, n in zip(states, counts)]) * w
            autocast = torch.autocast(self.device.type, dtype=dtype) if dtype != torch.float32 else nullcontext()
            t_model = time.perf_counter()
            with torch.set_grad_enabled(with_grad), autocast:
                z = self.model.rollout(z_hist, x)  # (r, T, N, D)
                goal = (z[:, -1].float() - z_goal).pow(2).mean(dim=(1, 2))
                novelty = self.model.novelty(z).float() if bool((w > 0).any()) else None  # (r, T)
                total = goal + (w * novelty.sum(dim=1) if novelty is not None else 0.0)
                descent = goal + (w_descent * novelty.sum(dim=1) if novelty is not None else 0.0)
                grad = torch.autograd.grad(descent.sum(), x)[0] if with_grad else None
            self.stats.model_time_s += time.perf_counter() - t_model
            for s, part in zip(states, torch.arange(x.shape[0]).split(counts)):
                i0, i1 = int(part[0]), int(part[-1]) + 1
                costs[id(s)].append(torch.stack([total[i0:i1].detach(), goal[i0:i1].detach()], dim=1).double())
                if grad is not None:
                    grads[id(s)].append(grad[i0:i1].detach())
                nov = novelty[i0:i1].detach() if novelty is not None and s.problem.novelty_weight > 0 else None
                s.offer(total[i0:i1].detach().double(), goal[i0:i1].detach().double(), x[i0:i1].detach(), z[i0:i1].detach().float(), nov)

    def _update(self, s: GDState, costs: Tensor, grad: Tensor) -> None:
        """One projected Adam step of ``s``'s sequences and its stopping rules."""
        o, s.iteration = s.problem.options, s.iteration + 1
        s._m = o.beta1 * s._m + (1 - o.beta1) * grad
        s._v = o.beta2 * s._v + (1 - o.beta2) * grad.square()
        m_hat = s._m / (1 - o.beta1**s.iteration)
        v_hat = s._v / (1 - o.beta2**s.iteration)
        lr = annealed_lr(o, s.iteration, s.problem.iterations)
        step = torch.nan_to_num(lr * m_hat / (v_hat.sqrt() + 1e-8))  # a diverged sequence stays where it is
        s.last_actions = s.actions
        s.actions = torch.minimum(torch.maximum(s.actions - step, s._low), s._high)
        s.last_costs = costs[:, 0]
        best_now = float(costs[:, 0].min())
        best_before = min(s.cost_history) if s.cost_history else math.inf
        s.stale = 0 if best_now < best_before - s.problem.min_improvement else s.stale + 1
        s.cost_history.append(best_now)
        if s.iteration >= s.problem.iterations:
            s._finish(STOP_ITERATIONS)
        elif s.problem.patience is not None and s.stale >= s.problem.patience:
            s._finish(STOP_PATIENCE)
