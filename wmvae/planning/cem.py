"""CEM planning with the per-step novelty cost (paper eq. 4, Algorithm 1), batched over problems.

One CEM iteration of a problem (Algorithm 1, after DINO-WM):

1. draw ``samples`` trajectories (T, A) from the diagonal Gaussian N(mean, std^2) in
   normalised action space (start: N(0, 1), or the warm start as mean); sample 0 is the
   current mean; samples are clamped to the action bounds (``PlanProblem.clip_samples``);
2. roll every sample out through the world model and score each predicted latent with the
   novelty detector;
3. cost (eq. 4): ``L = MSE(z_T, z_goal) + w * sum_{t=1..T} L_r(z_t)``;
4. the ``topk`` lowest-cost samples (elites) refit the mean and the element-wise std.

The same planner runs iCEM and MPPI: a problem's ``options`` (:mod:`wmvae.planning.sampling`)
decide how many samples it draws in each iteration, their noise, how many elites it keeps and
how they are weighted in the refit, so problems of all three share one batched world-model
call per step.

Batching. :meth:`CEMPlanner.step` advances any number of :class:`PlanState` objects by one
iteration with ONE batched ``rollout`` and ONE batched ``novelty`` call over the samples of
all of them (one per chunk of ``chunk`` rows when set: each chunk's predicted latents are
costed and dropped before the next chunk runs, see :mod:`wmvae.planning.chunk_costs`). Problems may differ in horizon, samples and top-k: they are stacked padded to
the largest of each (shorter trajectories are padded with the prior mean 0 after their
horizon; the world model is causal, so padding after step T never changes z_1..z_T; the
padded steps are masked out of the novelty sum and each problem's goal cost is read at its
own step T). Only real samples are rolled out. ``group_by_horizon=True`` instead makes one
call per distinct horizon, which wastes no compute on padded steps. Sampling noise is drawn
per problem from its own CPU ``torch.Generator`` (the only per-problem Python work besides
cheap bookkeeping); costs, elite selection and the refit are vectorised over the stack.

Determinism. A problem planned alone or in any batch draws the same noise. Its costs are
bitwise the same whenever the world model computes each sample's rows independently of the
other rows in the batch (true for the element-wise toy models of the tests; dense-matmul
kernels may change the last float32 bits with the batch size). Downstream, the planner is
built not to amplify such differences: costs accumulate in float64, ranking is a stable
sort (ties broken by sample index), and the refit sums over the elite *set* in sample-index
order in float64 before rounding to float32, so the actions can only change if a last-bit
difference reorders two samples across the elite boundary.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from wmvae.planning.chunk_costs import ChunkCosts
from wmvae.planning.problem import (
    STOP_ITERATIONS,
    STOP_PATIENCE,
    STOP_STD,
    Plan,
    PlanProblem,
)
from wmvae.planning.progress import PlanProgress, action_bounds, initial_elites, initial_mean, scene_units
from wmvae.planning.protocol import PlanningModel
from wmvae.planning.sampling import CEMOptions
from wmvae.runtime import retain_freed_memory


def _cost_dtype(device: torch.device) -> torch.dtype:
    # float64 makes the accumulated costs and the refit insensitive to summation order;
    # Apple's MPS has no float64.
    return torch.float32 if device.type == "mps" else torch.float64


BACKWARD_COST = 2
"""Rollouts of one trajectory that back-propagating through it costs (about two: a gradient
planner's row counts 1 + this many), wherever compute is compared or budgeted."""


@dataclass
class PlannerStats:
    """Where :meth:`CEMPlanner.step` spent its time (cumulative until :meth:`reset`).

    On CUDA the split is only exact with ``CEMPlanner(profile=True)``, which synchronises
    around the world-model calls.
    """

    steps: int = 0
    """World-model batches run (one per step, or one per horizon group)."""
    state_iterations: int = 0
    """CEM iterations advanced, summed over problems."""
    rows: int = 0
    """Trajectories rolled out."""
    backward_rows: int = 0
    """Trajectories back-propagated through (gradient planners; a backward pass costs
    :data:`BACKWARD_COST` rollouts)."""
    model_time_s: float = 0.0
    """Seconds inside rollout + novelty."""
    step_time_s: float = 0.0
    """Seconds inside step() in total (sampling, model, costs, refit, bookkeeping)."""

    @property
    def model_share(self) -> float:
        """Fraction of step time spent in the world model."""
        return self.model_time_s / self.step_time_s if self.step_time_s > 0 else float("nan")

    def reset(self) -> None:
        self.steps = self.state_iterations = self.rows = self.backward_rows = 0
        self.model_time_s = self.step_time_s = 0.0


@dataclass(eq=False)
class PlanState(PlanProgress):
    """The CEM state of one problem between iterations (create with :meth:`CEMPlanner.start`).

    Tensors live on the planner's device; actions are normalised.
    """

    mean: Tensor = field(kw_only=True)
    """(T, A) mean of the sampling distribution."""
    std: Tensor = field(kw_only=True)
    """(T, A) element-wise std of the sampling distribution."""
    elite_indices: Tensor | None = None
    """(K,) sample indices of the last iteration's elites, lowest cost first."""
    elite_costs: Tensor | None = None
    kept_elites: Tensor | None = field(default=None, repr=False)
    """(K', T, A) the last iteration's best elites that join the next candidates (iCEM), or None;
    before the first iteration, the problem's ``warm_elites``."""
    # Fixed at start: device copies of the problem and its bounds.
    _planner: "CEMPlanner | None" = field(default=None, repr=False)
    _z_start: Tensor | None = field(default=None, repr=False)  # (H, N, D)
    _z_goal: Tensor | None = field(default=None, repr=False)  # (N, D)
    _sample_low: Tensor | None = field(default=None, repr=False)  # (A,) normalised; -inf/inf without clip_samples
    _sample_high: Tensor | None = field(default=None, repr=False)
    _low: Tensor | None = field(default=None, repr=False)  # (A,) scene units, for the returned actions
    _high: Tensor | None = field(default=None, repr=False)
    _novelty_divisor: float = field(default=1.0, repr=False)
    _generator: torch.Generator | None = field(default=None, repr=False)

    @property
    def population(self) -> int:
        """Samples the next iteration draws (the problem's ``samples``, or fewer as iCEM shrinks)."""
        p = self.problem
        return p.options.population(p.samples, p.topk, self.iteration)

    @property
    def next_step_rows(self) -> int:
        """Rollouts of one trajectory that the next step costs (what the server's time model counts)."""
        return self.population

    def result(self) -> Plan:
        """The plan so far: the lowest-cost trajectory evaluated, in scene units and normalised."""
        if self.iteration == 0 or self.best_actions is None:
            raise RuntimeError("no CEM iteration has run for this problem yet: call CEMPlanner.step first")
        assert self._planner is not None
        model = self._planner.model
        actions = self._scene_actions(model, self._low, self._high)
        end = self._t_end if self._t_end is not None else time.perf_counter()
        elites = elites_normalized = None
        if self.kept_elites is not None:
            elites_normalized = self.kept_elites.detach().float().cpu().numpy()
            elites = scene_units(model, self.kept_elites, self._low, self._high).float().cpu().numpy()
        return Plan(
            actions=actions.detach().float().cpu().numpy(),
            actions_normalized=self.best_actions.detach().float().cpu().numpy(),
            total_cost=float(self.best_cost),
            goal_cost=float(self.best_goal_cost),
            novelty_cost=float(self.best_novelty_cost),
            novelty=self.best_novelty.detach().float().cpu().numpy(),
            iterations=self.iteration,
            stop_reason=self.stop_reason or "running",
            wall_time_s=end - self._t_start,
            seed=self.problem.seed,
            final_mean=self.mean.detach().float().cpu().numpy(),
            final_std=self.std.detach().float().cpu().numpy(),
            elite_indices=self.elite_indices.cpu().numpy().astype(np.int64),
            elite_costs=self.elite_costs.cpu().numpy().astype(np.float64),
            cost_history=list(self.cost_history),
            elites=elites,
            elites_normalized=elites_normalized,
            predicted_latents=self.best_latents,
        )


def _pad_stack(tensors: Sequence[Tensor], length: int) -> Tensor:
    """Stack (T_p, ...) tensors into (P, length, ...), zero-padded after each T_p."""
    if all(t.shape[0] == length for t in tensors):
        return torch.stack(list(tensors))
    out = tensors[0].new_zeros((len(tensors), length, *tensors[0].shape[1:]))
    for p, t in enumerate(tensors):
        out[p, : t.shape[0]] = t
    return out


class CEMPlanner:
    """Cross-entropy-method planner over a :class:`PlanningModel` (eq. 4, Algorithm 1).

    Args:
        model: the world model (rollout, novelty, action normalisation, bounds).
        device: where the planner's tensors live; the model's device by default. The model
            must accept inputs there.
        group_by_horizon: run one world-model call per distinct horizon in a step instead
            of one call padded to the longest horizon.
        profile: synchronise CUDA around the world-model calls so that :attr:`stats` splits
            time exactly (costs a little throughput).
        chunk: at most this many trajectories per world-model call; the predicted latents
            of one chunk are costed and dropped before the next is rolled out, so a step's
            memory grows with the chunk, not with the samples. None: the model's
            ``inference_chunk`` where it has one, else all rows in one call.

    On CPU the constructor calls :func:`wmvae.runtime.retain_freed_memory` (process-wide;
    ``WMVAE_MALLOC_TUNING=0`` opts out): without it a CEM iteration spends 10 to 25 percent
    of its time faulting in freshly mapped activation memory (docs/benchmarks-planning.md).
    """

    def __init__(
        self,
        model: PlanningModel,
        *,
        device: torch.device | str | None = None,
        group_by_horizon: bool = False,
        profile: bool = False,
        chunk: int | None = None,
    ) -> None:
        if chunk is not None and chunk < 1:
            raise ValueError(f"chunk must be >= 1 or None, got {chunk}")
        self.model = model
        self.device = torch.device(device) if device is not None else torch.device(model.device)
        self.group_by_horizon = group_by_horizon
        self.profile = profile
        self.chunk = chunk
        self.stats = PlannerStats()
        self._fused = callable(getattr(model, "rollout_with_novelty", None))
        if not self._fused and getattr(model, "novelty_source", "vae") != "vae":
            raise ValueError(f"a model whose novelty_source is {model.novelty_source!r} needs rollout_with_novelty (the score needs the actions)")
        self._cost_dtype = _cost_dtype(self.device)
        if self.device.type == "cpu":
            retain_freed_memory()

    # --- public API --------------------------------------------------------------------------
    @staticmethod
    def plan_rows(samples: int, topk: int, iterations: int, options: CEMOptions, parameters: int = 1) -> int:
        """Trajectories a plan of these settings rolls out in all (iCEM's shrink included; ``parameters``, T * A, does not matter)."""
        return sum(options.population(samples, topk, i) for i in range(iterations))

    @staticmethod
    def widest_step(samples: int, options: CEMOptions, parameters: int = 1) -> int:
        """The most trajectories one step rolls out: the first iteration's ``samples``."""
        return int(samples)

    def plan(self, problems: Sequence[PlanProblem]) -> list[Plan]:
        """Plan every problem to completion, all of them batched in each iteration."""
        states = []
        for i, problem in enumerate(problems):
            try:
                states.append(self.start(problem))
            except ValueError as exc:
                raise ValueError(f"problems[{i}]: {exc}") from None
        while True:
            active = [s for s in states if not s.done]
            if not active:
                break
            self.step(active)
        return [s.result() for s in states]

    def start(self, problem: PlanProblem) -> PlanState:
        """Validate ``problem`` against the model and set up its CEM state (no model call)."""
        if not isinstance(problem, PlanProblem):
            raise TypeError(f"expected a PlanProblem, got {type(problem).__name__}")
        if not isinstance(problem.options, CEMOptions):
            raise ValueError(f"PlanProblem.planner {problem.planner!r} is not a sampling planner of the CEM family")
        problem.validate(self.model)
        dev = self.device
        a = int(self.model.step_action_dim)
        t = problem.horizon
        low, high, norm_low, norm_high = action_bounds(self.model, problem, dev)
        if problem.clip_samples:
            sample_low, sample_high = norm_low, norm_high
        else:
            sample_low = torch.full((a,), -math.inf, device=dev)
            sample_high = torch.full((a,), math.inf, device=dev)
        mean = torch.minimum(torch.maximum(initial_mean(problem, a, dev), sample_low), sample_high)
        std = torch.full((t, a), problem.init_std, device=dev)
        divisor = problem.novelty_divisor(self.model)
        generator = torch.Generator(device="cpu")
        generator.manual_seed(problem.seed)
        return PlanState(
            problem=problem,
            mean=mean,
            std=std,
            _planner=self,
            kept_elites=initial_elites(problem, a, dev),
            _z_start=problem.z_start.to(dev),
            _z_goal=problem.z_goal.to(dev),
            _sample_low=sample_low,
            _sample_high=sample_high,
            _low=low,
            _high=high,
            _novelty_divisor=divisor,
            _generator=generator,
            _t_start=time.perf_counter(),
        )

    def step(self, states: Sequence[PlanState]) -> None:
        """Run ONE CEM iteration of every unfinished state in ``states`` (finished ones are skipped).

        All their samples go through the world model in one batched rollout and one batched
        novelty call (one per horizon with ``group_by_horizon``). A state's result does not
        depend on which other states share the step (see the module docstring for the
        floating-point fine print).
        """
        seen: set[int] = set()
        active: list[PlanState] = []
        for s in states:
            if s._planner is not self:
                raise ValueError("step() got a PlanState that this planner did not start")
            if id(s) in seen:
                raise ValueError("step() got the same PlanState twice")
            seen.add(id(s))
            if not s.done:
                active.append(s)
        if not active:
            return
        if self.group_by_horizon:
            groups: dict[int, list[PlanState]] = {}
            for s in active:
                groups.setdefault(s.horizon, []).append(s)
            batches = list(groups.values())
        else:
            batches = [active]
        with torch.no_grad():
            for batch in batches:
                t0 = time.perf_counter()
                self._iterate(batch)
                self.stats.step_time_s += time.perf_counter() - t0

    # --- internals ---------------------------------------------------------------------------
    def _chunk_rows(self, rows: int) -> int:
        """Rows per world-model call in a step of ``rows`` trajectories."""
        chunk = self.chunk if self.chunk is not None else getattr(self.model, "inference_chunk", None)
        return max(1, min(rows, int(chunk))) if chunk else max(1, rows)

    def _sync(self) -> None:
        if self.profile and self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def _evaluate(self, z_history: Tensor, actions: Tensor, need_novelty: bool) -> tuple[Tensor, Tensor | None]:
        """The world-model calls of one iteration: (B, H, N, D), (B, T, A) -> z (B, T, N, D), L_r (B, T) | None."""
        self._sync()
        t0 = time.perf_counter()
        if need_novelty and self._fused:
            z_pred, novelty = self.model.rollout_with_novelty(z_history, actions)
        else:
            z_pred = self.model.rollout(z_history, actions)
            novelty = self.model.novelty(z_pred) if need_novelty else None
        self._sync()
        self.stats.model_time_s += time.perf_counter() - t0
        b, t = actions.shape[:2]
        if tuple(z_pred.shape) != (b, t, *z_history.shape[2:]):
            raise RuntimeError(f"model.rollout returned {tuple(z_pred.shape)}, expected {(b, t, *z_history.shape[2:])}")
        if novelty is not None and tuple(novelty.shape) != (b, t):
            raise RuntimeError(f"model.novelty returned {tuple(novelty.shape)}, expected {(b, t)}")
        return z_pred, novelty

    def _iterate(self, states: list[PlanState]) -> None:
        """One iteration (Algorithm 1) of ``states``, stacked: P problems, S_max x T_max samples."""
        s_list = [s.population for s in states]
        t_list = [s.problem.horizon for s in states]
        cand = self._draw(states, s_list, t_list)
        costs_of, rows = self._score(states, cand, s_list, t_list)
        costs, order = self._rank(costs_of.total, s_list)
        self._refit(states, cand, costs, order, s_list, t_list)
        self._record(states, cand, costs_of, costs, order, s_list, t_list)
        self.stats.steps += 1
        self.stats.state_iterations += len(states)
        self.stats.rows += rows

    def _draw(self, states: list[PlanState], s_list: list[int], t_list: list[int]) -> Tensor:
        """Step 1, the candidates (P, S_max, T_max, A), normalised and clamped to the sample bounds.

        Sample 0 of each problem is its current mean (DINO-WM); its last rows are the elites
        it kept from the previous iteration, if its options keep any (iCEM), or in the first
        iteration its ``warm_elites``; steps after a problem's horizon hold the prior mean 0.
        """
        dev = self.device
        a = int(self.model.step_action_dim)
        p_count, s_max, t_max = len(states), max(s_list), max(t_list)
        # Each problem's noise comes from its own generator, on the CPU, so that a seed gives
        # the same samples on every device and in every batch.
        noise = torch.zeros(p_count, s_max, t_max, a)
        for p, s in enumerate(states):
            noise[p, : s_list[p], : t_list[p]] = s.problem.options.noise(s_list[p], t_list[p], a, s._generator)
        noise = noise.to(dev)
        mean = _pad_stack([s.mean for s in states], t_max)  # (P, T_max, A), 0 after each horizon
        std = _pad_stack([s.std for s in states], t_max)
        low = torch.stack([s._sample_low for s in states])[:, None, None, :]  # (P, 1, 1, A)
        high = torch.stack([s._sample_high for s in states])[:, None, None, :]
        cand = mean[:, None] + std[:, None] * noise  # (P, S_max, T_max, A)
        cand[:, 0] = mean
        for p, s in enumerate(states):
            if s.kept_elites is not None:
                kept = s.kept_elites[: s_list[p] - 1]
                cand[p, s_list[p] - kept.shape[0] : s_list[p], : t_list[p]] = kept
        cand = torch.minimum(torch.maximum(cand, low), high)
        if len(set(t_list)) > 1:
            step_valid = torch.arange(t_max, device=dev)[None, :] < torch.tensor(t_list, device=dev)[:, None]
            cand = cand * step_valid[:, None, :, None]
        return cand

    def _score(
        self, states: list[PlanState], cand: Tensor, s_list: list[int], t_list: list[int]
    ) -> tuple[ChunkCosts, int]:
        """Steps 2-3: roll out all real samples in chunks of rows and cost them (eq. 4).

        Only (B,) costs, (B, T) novelty and each problem's best latents outlive a chunk,
        never the (B, T, N, D) predictions of every sample.
        """
        p_count, s_max, t_max, a = cand.shape
        if len(set(s_list)) == 1:
            flat = cand.reshape(p_count * s_max, t_max, a)
        else:
            flat = cand[self._sample_valid(s_list)]  # (B, T_max, A), problem-major
        rows = flat.shape[0]
        weights = [s.problem.novelty_weight for s in states]
        need_novelty = any(w > 0 for w in weights)
        costs_of = ChunkCosts(
            torch.stack([s._z_start for s in states]), torch.stack([s._z_goal for s in states]), s_list,
            torch.tensor(t_list, device=self.device),
            [w / s._novelty_divisor for w, s in zip(weights, states)], need_novelty, self._cost_dtype,
        )
        chunk = self._chunk_rows(rows)
        for r0 in range(0, rows, chunk):
            r1 = min(rows, r0 + chunk)
            z_chunk, nov_chunk = self._evaluate(costs_of.history(r0, r1), flat[r0:r1], need_novelty)
            costs_of.add(r0, z_chunk, nov_chunk)
            del z_chunk, nov_chunk  # before the next chunk's rollout allocates its own
        return costs_of, rows

    def _sample_valid(self, s_list: list[int]) -> Tensor:
        """(P, S_max) True where sample s is one of problem p's real samples."""
        s_t = torch.tensor(s_list, device=self.device)
        return torch.arange(max(s_list), device=self.device)[None, :] < s_t[:, None]

    def _rank(self, total: Tensor, s_list: list[int]) -> tuple[Tensor, Tensor]:
        """Step 4a: (B,) costs -> (P, S_max) costs (padded samples at +inf) and their stable sort order."""
        p_count, s_max = len(s_list), max(s_list)
        if len(set(s_list)) == 1:
            costs = total.view(p_count, s_max)
        else:
            costs = torch.full((p_count, s_max), math.inf, dtype=self._cost_dtype, device=self.device)
            costs[self._sample_valid(s_list)] = total
        return costs, torch.sort(costs, dim=1, stable=True).indices  # ties by sample index

    def _refit(
        self, states: list[PlanState], cand: Tensor, costs: Tensor, order: Tensor, s_list: list[int], t_list: list[int]
    ) -> None:
        """Step 4b: the top-k elites refit each problem's mean and element-wise std."""
        dev, cd = self.device, self._cost_dtype
        p_count, s_max, t_max, a = cand.shape
        k_list = [s.problem.topk for s in states]
        k_max = max(k_list)
        k_t = torch.tensor(k_list, device=dev)
        elite = order[:, :k_max]  # (P, K_max), lowest cost first
        elite_valid = torch.arange(k_max, device=dev)[None, :] < k_t[:, None]
        elite_costs = costs.gather(1, elite)
        # Refit on the elite SET in sample-index order: the sums then do not depend on how
        # near-equal costs were ordered.
        by_index = torch.where(elite_valid, elite, s_max).sort(dim=1).values.clamp_max(s_max - 1)
        x = cand.gather(1, by_index[:, :, None, None].expand(-1, -1, t_max, a)).to(cd)  # (P, K_max, T_max, A)
        wk = elite_valid[:, :, None, None].to(cd)
        k_f = k_t.to(cd)[:, None, None]
        new_mean = (x * wk).sum(dim=1) / k_f  # (P, T_max, A)
        # Unbiased element-wise variance as DINO-WM (torch.std); a single elite gives std 0.
        new_var = ((x - new_mean[:, None]).square() * wk).sum(dim=1) / (k_f - 1).clamp_min(1)
        index_costs = costs.gather(1, by_index)  # (P, K_max), the elites' costs in sample-index order
        for p, s in enumerate(states):
            weights = s.problem.options.elite_weights(index_costs[p, : k_list[p]])
            if weights is not None:  # a weighted refit (MPPI) instead of the elites' plain mean
                xp = x[p, : k_list[p]]
                new_mean[p] = (weights[:, None, None] * xp).sum(dim=0)
                new_var[p] = (weights[:, None, None] * (xp - new_mean[p]).square()).sum(dim=0)
        new_mean, new_std = new_mean.to(torch.float32), new_var.sqrt().to(torch.float32)
        for p, s in enumerate(states):
            t, k = t_list[p], k_list[p]
            s.mean = new_mean[p, :t]
            s.std = new_std[p, :t] if s.problem.options.refit_std else s.std
            s.elite_indices, s.elite_costs = elite[p, :k], elite_costs[p, :k]
            keep = s.problem.options.kept_elites(k)
            s.kept_elites = cand[p, elite[p, :keep], :t].clone() if keep > 0 else None

    def _record(
        self, states: list[PlanState], cand: Tensor, costs_of: ChunkCosts, costs: Tensor, order: Tensor,
        s_list: list[int], t_list: list[int],
    ) -> None:
        """Step 5, per problem (cheap): the best trajectory so far and whether to stop."""
        dev = self.device
        p_count = len(states)
        best = order[:, 0]  # (P,)
        s_t = torch.tensor(s_list, device=dev)
        best_rows = torch.cumsum(s_t, 0) - s_t + best
        best_actions = cand[torch.arange(p_count, device=dev), best]  # (P, T_max, A)
        best_latents = costs_of.best_latents  # (P, T_max, N, D), the rows ``best`` points at
        novelty = costs_of.novelty
        best_novelty = novelty[best_rows] if novelty is not None else None  # (P, T_max)
        best_cost_l = costs.gather(1, best[:, None])[:, 0].tolist()
        best_goal_l = costs_of.goal[best_rows].tolist()
        best_nov_l = costs_of.novelty_cost[best_rows].tolist()
        max_std_l = torch.stack([s.std.amax() for s in states]).tolist()
        for p, s in enumerate(states):
            t = t_list[p]
            s.iteration += 1
            cost = best_cost_l[p]
            s.cost_history.append(cost)
            s.stale = 0 if cost < s.best_cost - s.problem.min_improvement else s.stale + 1
            if cost < s.best_cost or s.best_actions is None:
                s.best_cost, s.best_goal_cost, s.best_novelty_cost = cost, best_goal_l[p], best_nov_l[p]
                s.best_actions = best_actions[p, :t].clone()
                s.best_latents = best_latents[p, :t].clone()
                s.best_novelty = best_novelty[p, :t].clone() if s.problem.novelty_weight > 0 else None
            prob = s.problem
            if s.iteration >= prob.iterations:
                s._finish(STOP_ITERATIONS)
            elif prob.std_tol > 0 and max_std_l[p] < prob.std_tol:
                s._finish(STOP_STD)
            elif prob.patience is not None and s.stale >= prob.patience:
                s._finish(STOP_PATIENCE)
