"""Levenberg-Marquardt on the action sequence (``planner='lm'``): Gauss-Newton steps on eq. 4
written as a sum of squares, with Jacobians by finite differences.

Eq. 4's cost is a sum of squares of residuals,

    r(a) = [ (z_T(a) - z_goal) / sqrt(N D) ,  sqrt(w' L_r(z_t(a)))  for t = 1..T ]

(``w'`` the weight as the problem reads it), so ``|r|^2`` is the cost exactly. A cost of this
form is what Gauss-Newton is for: around the current sequence ``a`` the residual is linear,
``r(a + d) ~ r + J d``, and the damped normal equations ``(J^T J + lambda diag(J^T J)) d = -J^T r``
give the step. The action sequence has only ``P = T * A`` numbers (12 on Cloth at horizon 3),
so ``J`` costs ``P`` rollouts by forward differences, batched like any other samples, and one
step moves all ``P`` numbers at once at the curvature the model itself has; no gradient is
back-propagated, so it runs on the reduced-precision inference copies too (see ``fd_step``).

Each iteration, for every sequence (restart) of every problem: roll out the ``P`` perturbed
sequences (and, the first time, the sequence itself), form ``J``, solve for ``trials`` damping
values around the sequence's current ``lambda`` at once (a ladder a factor 10 apart), clamp
each step's end to the action bounds, and roll the trials out. The best trial is kept if it
lowers the cost, and its ``lambda`` becomes the sequence's; otherwise the sequence stays and its
``lambda`` grows tenfold. Every sequence rolled out (perturbed ones included) is a candidate:
the plan is the lowest-cost one evaluated, as for CEM.

``seed_samples`` first scores that many candidates once (as ``gd``'s option: the warm start,
the warm elites, then Gaussian draws of ``init_std``) and starts the ``samples`` restarts from
the lowest-cost of them: Gauss-Newton converges within a basin, the seeds choose the basin.
With ``seed_iterations`` > 1 the seeds are a CEM search instead (:class:`CEMPlanner` itself,
``seed_samples`` per iteration, ``seed_topk`` elites): restart 0 starts at the best sequence it
evaluated, restart 1 at its final mean, the others at draws from its final distribution.

Shapes: ``R`` restarts (the problem's ``samples``), ``T`` horizon, ``A`` numbers in one
model-step action, ``P = T * A``, ``M`` residual entries (``N * D``, plus ``T`` with w > 0),
``N`` patches, ``D`` latent channels.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from wmvae.planning.cem import CEMPlanner, PlannerStats, PlanState
from wmvae.planning.problem import STOP_ITERATIONS, STOP_PATIENCE, Plan, PlanProblem
from wmvae.planning.progress import RestartProgress, action_bounds, initial_sequences
from wmvae.planning.protocol import PlanningModel
from wmvae.planning.sampling import OptionError

DAMPING_LADDER = 10.0
"""Ratio between neighbouring damping trials, and the growth of ``lambda`` after a step that all trials lost."""
MAX_DAMPING = 1e8
"""Beyond this ``lambda`` a sequence's steps are too short to matter; it is left where it is."""


@dataclass(frozen=True)
class LMOptions:
    """Levenberg-Marquardt on the normalised actions."""

    fd_step: float = 0.01
    """Forward-difference step in normalised action units (a tenth of the data's action std is
    0.1). Small enough for the secant to be the slope; in bfloat16 inference the rounding of the
    predicted latents (about 2^-8 of their size) swamps steps below ~0.05."""
    damping: float = 0.01
    """Initial ``lambda``, relative to the diagonal of J^T J (small: nearly a Gauss-Newton step)."""
    trials: int = 3
    """Damping values tried per iteration, in one batch: ``lambda`` times 10^k for k centred on 0."""
    seed_samples: int = 0
    """Candidates scored before the first iteration (per seeding iteration); the restarts start
    from the ``samples`` lowest-cost of them. 0: the restarts are drawn directly."""
    seed_iterations: int = 1
    """Iterations of the seeding: 1 scores the candidates once; more runs CEM over them
    (``seed_samples`` a CEM iteration, refitted to the ``seed_topk`` best)."""
    seed_topk: int = 8
    """Elites of each seeding CEM iteration (with ``seed_iterations`` > 1)."""

    def __post_init__(self) -> None:
        checks = (("fd_step", 1e-6 <= self.fd_step <= 1.0, "in [1e-6, 1]"), ("damping", 1e-8 <= self.damping <= 1e6, "in [1e-8, 1e6]"),
                  ("trials", 1 <= self.trials <= 9, "in [1, 9]"),
                  ("seed_samples", 0 <= self.seed_samples <= 100_000, "in [0, 100000]"),
                  ("seed_iterations", 1 <= self.seed_iterations <= 1000, "in [1, 1000]"),
                  ("seed_topk", 1 <= self.seed_topk <= 100_000, "in [1, 100000]"))
        for name, ok, wanted in checks:
            if not (math.isfinite(getattr(self, name)) and ok):
                raise OptionError(name, f"must be {wanted}, got {getattr(self, name)!r}")
        if self.seed_iterations > 1 and not 0 < self.seed_topk <= self.seed_samples:
            raise OptionError("seed_topk", f"must be at most seed_samples = {self.seed_samples} for a seeding CEM "
                                           f"(seed_iterations = {self.seed_iterations}), got {self.seed_topk}")

    def check_samples(self, samples: int) -> None:
        """The options' rule that involves the problem's ``samples`` (the restarts)."""
        if 0 < self.seed_samples < samples:
            raise OptionError("seed_samples", f"must be 0 or at least samples = {samples} (the restarts are picked from them), got {self.seed_samples}")

    def kept_elites(self, topk: int) -> int:
        """How many sequences the plan answers as ``elites`` for the next MPC step: none (its
        restarts start from the warm start and the seeds)."""
        return 0

    def damping_factors(self) -> Tensor:
        """(trials,) multipliers of ``lambda``: 10^k for k = -(trials - 1) / 2 .. (trials - 1) / 2."""
        k = torch.arange(self.trials, dtype=torch.float64) - (self.trials - 1) / 2
        return DAMPING_LADDER**k


@dataclass(eq=False)
class LMState(RestartProgress):
    """One problem between iterations (create with :meth:`LMPlanner.start`)."""

    seeder: PlanState | None = None
    """The seeding CEM's state (``seed_iterations`` > 1), until the restarts are picked from it."""
    residual: Tensor | None = None
    """(R, M) float32 residual at ``actions``; None until it has been rolled out."""
    costs: Tensor | None = None
    """(R,) float64 eq. 4 cost at ``actions``."""
    damping: Tensor | None = None
    """(R,) float64 each sequence's ``lambda``."""
    _planner: "LMPlanner | None" = field(default=None, repr=False)
    _low: Tensor | None = field(default=None, repr=False)  # (A,) normalised bounds
    _high: Tensor | None = field(default=None, repr=False)
    _scene_low: Tensor | None = field(default=None, repr=False)
    _scene_high: Tensor | None = field(default=None, repr=False)
    _weight: float = field(default=0.0, repr=False)  # w as the cost reads it (w / the novelty divisor)

    @property
    def parameters(self) -> int:
        """P = T * A: the numbers one sequence has, and the perturbed rollouts of its Jacobian."""
        return int(self.actions.shape[1] * self.actions.shape[2])

    @property
    def next_step_rows(self) -> int:
        """Rollouts of one trajectory that the next step costs: the seed candidates, or for every
        restart its Jacobian (with its own rollout the first time) and its damping trials."""
        if self.seeder is not None:
            return self.seeder.next_step_rows
        if not self.seeded:
            return int(self.actions.shape[0])
        base = 1 if self.residual is None else 0
        return self.problem.samples * (base + self.parameters + self.problem.options.trials)

    def result(self) -> Plan:
        if self.best_actions is None:
            raise RuntimeError("no iteration has run for this problem yet: call LMPlanner.step first")
        model = self._planner.model
        actions = self._scene_actions(model, self._scene_low, self._scene_high)
        # Cancelled while seeding, no restart has a cost yet: the plan is the best seed, no elites.
        costs = self.costs.double() if self.costs is not None else torch.zeros(0, dtype=torch.float64)
        order = torch.sort(costs, stable=True).indices[: self.problem.topk]
        end = self._t_end if self._t_end is not None else time.perf_counter()
        return Plan(
            actions=actions.float().cpu().numpy(),
            actions_normalized=self.best_actions.float().cpu().numpy(),
            total_cost=float(self.best_cost), goal_cost=float(self.best_goal_cost), novelty_cost=float(self.best_novelty_cost),
            novelty=self.best_novelty.float().cpu().numpy(), iterations=self.iteration,
            stop_reason=self.stop_reason or "running", wall_time_s=end - self._t_start, seed=self.problem.seed,
            final_mean=self.actions[0].detach().float().cpu().numpy(), final_std=np.zeros_like(self.actions[0].cpu().numpy()),
            elite_indices=order.cpu().numpy().astype(np.int64), elite_costs=costs[order].cpu().numpy().astype(np.float64),
            cost_history=list(self.cost_history), predicted_latents=self.best_latents,
        )


class LMPlanner:
    """Levenberg-Marquardt over action sequences of a :class:`PlanningModel`, batched over problems.

    The problem's ``samples`` are the restarts, ``iterations`` the Gauss-Newton steps, ``topk`` how
    many sequences the plan reports as elites, ``init_std`` the restarts' spread;
    ``patience`` / ``min_improvement`` stop early as for CEM. ``chunk`` bounds the rows of one
    model call (default: the model's ``inference_chunk``).
    """

    def __init__(self, model: PlanningModel, *, device: torch.device | str | None = None, chunk: int | None = None) -> None:
        self.model = model
        self.device = torch.device(device) if device is not None else torch.device(model.device)
        self.chunk = chunk
        self.stats = PlannerStats()
        """Rows rolled out so far, the seeding CEM's included (``backward_rows`` stays 0: nothing is back-propagated)."""
        self._seeder: CEMPlanner | None = None

    def plan(self, problems: Sequence[PlanProblem]) -> list[Plan]:
        states = [self.start(p) for p in problems]
        while not all(s.done for s in states):
            self.step(states)
        return [s.result() for s in states]

    @staticmethod
    def plan_rows(samples: int, topk: int, iterations: int, options: LMOptions, parameters: int = 1) -> int:
        """Rollouts of one trajectory that a plan of these settings costs in all: its seed
        candidates (in each seeding iteration), each restart's own rollout, then per iteration
        and restart ``parameters`` (P = T * A) perturbed rollouts and ``trials`` damped steps."""
        seeds = options.seed_samples * options.seed_iterations
        return seeds + samples * (1 + iterations * (int(parameters) + options.trials))

    @staticmethod
    def widest_step(samples: int, options: LMOptions, parameters: int = 1) -> int:
        """The most trajectories one step rolls out: the seed candidates, or the first iteration's
        restarts with their Jacobians."""
        return max(options.seed_samples, samples * (1 + int(parameters)))

    def start(self, problem: PlanProblem) -> LMState:
        if not isinstance(problem.options, LMOptions):
            raise ValueError(f"PlanProblem.planner {problem.planner!r} is not planned by Levenberg-Marquardt")
        problem.validate(self.model)
        source = getattr(self.model, "novelty_source", "vae")
        if problem.novelty_weight > 0 and source != "vae":
            raise ValueError(
                f"PlanProblem.planner 'lm' takes the VAE's novelty score as residuals; this model scores novelty by {source!r} "
                "(plan with cem, icem or mppi, or set novelty_weight 0)"
            )
        seeds = problem.options.seed_samples
        dev, a = self.device, int(self.model.step_action_dim)
        low, high, norm_low, norm_high = action_bounds(self.model, problem, dev)
        actions = initial_sequences(problem, seeds or problem.samples, a, norm_low, norm_high, dev)
        seeder = None
        if seeds and problem.options.seed_iterations > 1:
            seeding = dataclasses.replace(problem, samples=seeds, topk=problem.options.seed_topk, iterations=problem.options.seed_iterations,
                                          planner="cem", options=None, patience=None, std_tol=0.0)
            seeder = self._seeding_planner().start(seeding)
        return LMState(
            problem=problem, actions=actions, seeded=seeds == 0, seeder=seeder, _planner=self, _low=norm_low, _high=norm_high,
            _scene_low=low, _scene_high=high, _weight=problem.novelty_weight / problem.novelty_divisor(self.model),
            damping=torch.full((problem.samples,), problem.options.damping, dtype=torch.float64),
            _t_start=time.perf_counter(),
        )

    def _seeding_planner(self) -> CEMPlanner:
        if self._seeder is None:
            self._seeder = CEMPlanner(self.model, device=self.device, chunk=self.chunk)
        return self._seeder

    # --- one iteration of every state ----------------------------------------------------------
    def step(self, states: Sequence[LMState]) -> None:
        """One iteration of every unfinished state, its rows batched with the others'.

        A state still to be seeded (``seed_samples``) instead has its candidates scored and its
        restarts picked; its first iteration comes with the next call."""
        active = [s for s in states if not s.done]
        for s in active:
            if s._planner is not self:
                raise ValueError("step() got a state that this planner did not start")
        t0 = time.perf_counter()
        searching = [s for s in active if s.seeder is not None]
        seeding = [s for s in active if not s.seeded and s.seeder is None]
        descending = [s for s in active if s.seeded]
        if searching:
            self._search(searching)
        if seeding:
            costs = self._evaluate([(s, s.actions) for s in seeding], keep_residuals=False)
            for s, (c, _) in zip(seeding, costs):
                order = torch.sort(c, stable=True).indices[: s.problem.samples]
                s.actions = s.actions[order.to(s.actions.device)]
                s.seeded = True
        if descending:
            self._iterate(descending)
        if active:
            self.stats.steps += 1
            self.stats.state_iterations += len(descending)
            self.stats.step_time_s += time.perf_counter() - t0

    def _search(self, states: list[LMState]) -> None:
        """One iteration of every seeding CEM; those that finished hand over their restarts."""
        seeder = self._seeding_planner()
        rows_before = seeder.stats.rows
        seeder.step([s.seeder for s in states])
        self.stats.rows += seeder.stats.rows - rows_before
        for s in states:
            cem = s.seeder
            if cem.best_actions is not None and (cem.best_cost < s.best_cost or s.best_actions is None):
                s.best_cost, s.best_goal_cost, s.best_novelty_cost = cem.best_cost, cem.best_goal_cost, cem.best_novelty_cost
                s.best_actions, s.best_latents, s.best_novelty = cem.best_actions.clone(), cem.best_latents, cem.best_novelty
            if not cem.done:
                continue
            r = s.problem.samples
            generator = torch.Generator(device="cpu").manual_seed(s.problem.seed + 1)
            draws = torch.randn(r, *cem.mean.shape, generator=generator).to(cem.mean.device) * cem.std + cem.mean
            draws[0] = cem.best_actions
            if r > 1:
                draws[1] = cem.mean
            s.actions = torch.minimum(torch.maximum(draws.float(), s._low), s._high)
            s.seeder, s.seeded = None, True

    def _iterate(self, states: list[LMState]) -> None:
        """Jacobians of every restart (one batch), the damped steps (one more batch), and the verdicts."""
        h = [s.problem.options.fd_step for s in states]
        probes, signs = [], []
        for s, step in zip(states, h):
            r, t, a = s.actions.shape
            p = t * a
            flat = s.actions.reshape(r, p)
            # Forward differences, backward where a forward step would leave the bounds.
            sign = torch.where(flat + step <= s._high.repeat(t), 1.0, -1.0)  # (R, P)
            perturbed = flat[:, None, :] + (sign * step)[..., None] * torch.eye(p, device=flat.device)  # (R, P, P)
            rows = perturbed.reshape(r * p, t, a)
            if s.residual is None:
                rows = torch.cat([s.actions, rows])
            probes.append((s, rows))
            signs.append(sign)
        evaluated = self._evaluate(probes, keep_residuals=True)
        trial_rows, solved = [], []
        for s, step, sign, (costs, residuals) in zip(states, h, signs, evaluated):
            r, t, a = s.actions.shape
            p = t * a
            if s.residual is None:
                s.residual, s.costs = residuals[:r], costs[:r]
                residuals = residuals[r:]
            jac = (residuals.view(r, p, -1) - s.residual[:, None]) / (sign[..., None] * step)  # (R, P, M): row j is d r / d a_j
            jtj = (jac @ jac.transpose(1, 2)).double()  # (R, P, P)
            jtr = (jac @ s.residual[..., None]).double()  # (R, P, 1)
            diag = torch.diagonal(jtj, dim1=1, dim2=2)
            floor = 1e-9 * diag.mean(dim=1, keepdim=True).clamp(min=1e-30)  # keeps a flat direction solvable
            lam = s.damping[:, None] * s.problem.options.damping_factors()[None]  # (R, L)
            system = jtj[:, None] + (lam[..., None, None] * torch.diag_embed(diag)[:, None]
                                     + torch.diag_embed(floor.expand(-1, p))[:, None])  # (R, L, P, P)
            delta = torch.linalg.solve(system, -jtr[:, None].expand(-1, lam.shape[1], -1, -1))[..., 0]  # (R, L, P)
            trials = s.actions.reshape(r, 1, p).double() + torch.nan_to_num(delta)
            trials = torch.minimum(torch.maximum(trials.float().view(r, -1, t, a), s._low), s._high)  # (R, L, T, A)
            trial_rows.append((s, trials.reshape(-1, t, a)))
            solved.append((trials, lam))
        judged = self._evaluate(trial_rows, keep_residuals=True)
        for s, (trials, lam), (costs, residuals) in zip(states, solved, judged):
            r, n_trials = trials.shape[:2]
            costs = costs.view(r, n_trials)
            best = costs.argmin(dim=1)
            pick = torch.arange(r)
            better = costs[pick, best] < s.costs
            s.actions = torch.where(better[:, None, None], trials[pick, best], s.actions)
            s.residual = torch.where(better[:, None], residuals.view(r, n_trials, -1)[pick, best], s.residual)
            s.costs = torch.where(better, costs[pick, best], s.costs)
            s.damping = torch.where(better, lam[pick, best], (s.damping * DAMPING_LADDER).clamp(max=MAX_DAMPING))
            self._verdict(s)

    def _verdict(self, s: LMState) -> None:
        """Count the iteration and apply the stopping rules."""
        s.iteration += 1
        best_before = min(s.cost_history) if s.cost_history else math.inf
        best_now = min(float(s.costs.min()), s.best_cost)
        s.stale = 0 if best_now < best_before - s.problem.min_improvement else s.stale + 1
        s.cost_history.append(best_now)
        if s.iteration >= s.problem.iterations:
            s._finish(STOP_ITERATIONS)
        elif s.problem.patience is not None and s.stale >= s.problem.patience:
            s._finish(STOP_PATIENCE)

    # --- rollouts ------------------------------------------------------------------------------
    def _evaluate(self, work: list[tuple[LMState, Tensor]], keep_residuals: bool) -> list[tuple[Tensor, Tensor | None]]:
        """Roll out every state's rows (K_i, T, A), batched in chunks; per state (costs (K_i,)
        float64, residuals (K_i, M) float32 or None). Every row is a candidate for the state's best."""
        out: dict[int, tuple[list[Tensor], list[Tensor]]] = {id(s): ([], []) for s, _ in work}
        rows = [(s, x, i) for s, x in work for i in range(0, x.shape[0])]
        chunk = self.chunk or getattr(self.model, "inference_chunk", None) or len(rows)
        for r0 in range(0, len(rows), chunk):
            part = rows[r0 : r0 + chunk]
            spans: dict[int, tuple[LMState, Tensor, int, int]] = {}
            for s, x, i in part:
                first = spans.get(id(s), (s, x, i, i))
                spans[id(s)] = (s, x, first[2], i + 1)
            by_horizon: dict[int, list[tuple[LMState, Tensor]]] = {}
            for s, x, i0, i1 in spans.values():
                by_horizon.setdefault(s.problem.horizon, []).append((s, x[i0:i1]))
            for group in by_horizon.values():
                for (s, _), (c, res) in zip(group, self._rollout(group, keep_residuals)):
                    out[id(s)][0].append(c)
                    if res is not None:
                        out[id(s)][1].append(res)
            self.stats.rows += len(part)
        return [(torch.cat(out[id(s)][0]), torch.cat(out[id(s)][1]) if keep_residuals else None) for s, _ in work]

    def _rollout(self, group: list[tuple[LMState, Tensor]], keep_residuals: bool) -> list[tuple[Tensor, Tensor | None]]:
        """One model call for states of one horizon: per state (cost (k,), residual (k, M) or None)."""
        counts = [x.shape[0] for _, x in group]
        x = torch.cat([x for _, x in group])
        z_hist = torch.cat([s.problem.z_start.to(self.device)[None].expand(n, *s.problem.z_start.shape) for (s, _), n in zip(group, counts)])
        z_goal = torch.cat([s.problem.z_goal.to(self.device)[None].expand(n, *s.problem.z_goal.shape) for (s, _), n in zip(group, counts)])
        w = torch.cat([torch.full((n,), s._weight, device=self.device) for (s, _), n in zip(group, counts)])
        t_model = time.perf_counter()
        with torch.no_grad():
            fused = getattr(self.model, "rollout_with_novelty", None)
            if bool((w > 0).any()) and fused is not None:
                z, novelty = fused(z_hist, x)
            else:
                z = self.model.rollout(z_hist, x)  # (k, T, N, D)
                novelty = self.model.novelty(z).float() if bool((w > 0).any()) else None  # (k, T)
        self.stats.model_time_s += time.perf_counter() - t_model
        goal_residual = (z[:, -1].float() - z_goal.float()).flatten(1) / math.sqrt(z_goal[0].numel())  # (k, N*D)
        goal = goal_residual.pow(2).sum(dim=1).double()
        total = goal + (w.double() * novelty.double().sum(dim=1) if novelty is not None else 0.0)
        out = []
        for (s, _), part in zip(group, torch.arange(x.shape[0]).split(counts)):
            i0, i1 = int(part[0]), int(part[-1]) + 1
            nov = novelty[i0:i1] if novelty is not None and s._weight > 0 else None
            s.offer(total[i0:i1], goal[i0:i1], x[i0:i1], z[i0:i1].float(), nov)
            residual = None
            if keep_residuals:
                residual = goal_residual[i0:i1]
                if s._weight > 0:  # sqrt(w' L_r) per step: its square is the step's novelty cost
                    residual = torch.cat([residual, (s._weight * novelty[i0:i1].float().clamp(min=0.0)).sqrt()], dim=1)
            out.append((total[i0:i1], residual))
        return out
