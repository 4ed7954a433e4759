"""Model-predictive control on top of a planner: plan, execute the first ``k`` actions,
observe, re-plan from the new state, warm-started with the shifted remainder of the old plan.

Shapes: ``T`` plan horizon, ``A`` numbers in one model-step action.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Union

import numpy as np

from wmvae.planning.cem import CEMPlanner
from wmvae.planning.problem import Plan, PlanProblem


@dataclass
class MPCStep:
    """What to do now, and how to start the next plan."""

    actions: np.ndarray
    """(k, A) float32 scene units: the first k actions of the plan, to execute now."""
    actions_normalized: np.ndarray
    """(k, A) the same actions, normalised."""
    warm_start: np.ndarray
    """(horizon, A) float32 normalised: the plan's remaining actions shifted to the front,
    padded with the prior mean 0."""
    plan: Plan
    """The plan these came from."""


def split_plan(plan: Plan, execute: int, horizon: int | None = None) -> MPCStep:
    """The first ``execute`` actions of ``plan`` and the warm start of the next plan.

    ``horizon`` is the next plan's horizon (the same as ``plan``'s by default); the
    remainder ``plan[execute:]`` is truncated or zero-padded to it.
    """
    length, width = plan.actions_normalized.shape
    if not 1 <= execute <= length:
        raise ValueError(f"execute must be in [1, {length}] (the plan's horizon), got {execute}")
    horizon = length if horizon is None else horizon
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    remainder = plan.actions_normalized[execute:][:horizon]
    warm = np.zeros((horizon, width), dtype=np.float32)
    warm[: len(remainder)] = remainder
    return MPCStep(
        actions=np.array(plan.actions[:execute], dtype=np.float32),
        actions_normalized=np.array(plan.actions_normalized[:execute], dtype=np.float32),
        warm_start=warm,
        plan=plan,
    )


PlanFn = Callable[[PlanProblem], Plan]


class MPCController:
    """Receding-horizon control with warm starts.

    ``planner`` is a :class:`CEMPlanner` or any callable ``PlanProblem -> Plan`` (for example
    a client of the planning server). Each :meth:`act` plans the given problem (built by the
    caller from the latest observation), warm-started with the shifted remainder of the
    previous plan unless the problem brings its own warm start, and returns the first
    ``execute`` actions (DINO-WM executes 5).
    """

    def __init__(self, planner: Union[CEMPlanner, PlanFn], *, execute: int = 5) -> None:
        if execute < 1:
            raise ValueError(f"execute must be >= 1, got {execute}")
        self._plan: PlanFn = (lambda problem: planner.plan([problem])[0]) if isinstance(planner, CEMPlanner) else planner
        self.execute = execute
        self.warm_start: np.ndarray | None = None
        """(T, A) normalised warm start of the next plan, or None before the first plan."""

    def reset(self) -> None:
        """Forget the previous plan (a new episode)."""
        self.warm_start = None

    def act(self, problem: PlanProblem) -> MPCStep:
        """Plan ``problem`` and return the actions to execute now."""
        if problem.warm_start is None and self.warm_start is not None:
            problem = dataclasses.replace(problem, warm_start=self.warm_start)
        plan = self._plan(problem)
        step = split_plan(plan, min(self.execute, len(plan.actions)), horizon=problem.horizon)
        self.warm_start = step.warm_start
        return step
