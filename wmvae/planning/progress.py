"""What every planner's per-problem state records between iterations: the best plan so far,
the iteration count and why it stopped (:class:`PlanProgress`)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

from torch import Tensor

from wmvae.planning.problem import STOP_CANCELLED, PlanProblem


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

    def _finish(self, reason: str) -> None:
        self.done = True
        self.stop_reason = reason
        self._t_end = time.perf_counter()
