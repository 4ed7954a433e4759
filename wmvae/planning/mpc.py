"""Model-predictive control: plan, execute the first ``k`` actions, observe, re-plan from
the new state, warm-started with the shifted remainder of the old plan (and, for iCEM, of its
kept elites: the elite memory across MPC steps).

:class:`RecedingHorizon` is the one MPC loop of the project: how many actions each plan
executes, how far each plan looks ahead, and the warm start carried from one plan to the
next. The in-process :class:`MPCController` and the sim runner's episodes against a planning
server both run on it. This module needs numpy only (no torch), so that the sim runner,
which plans through a client, can use it.

Shapes: ``T`` plan horizon, ``A`` numbers in one model-step action.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

if TYPE_CHECKING:
    from wmvae.planning.problem import Plan, PlanProblem


@dataclass(frozen=True)
class Turn:
    """One re-planning point of an episode."""

    horizon: int
    """T of the plan to make now."""
    execute: int
    """Actions of that plan to execute before the next turn."""
    warm_start: np.ndarray | None
    """(T' <= T, A) the previous plan's unexecuted remainder, in the units it was given to
    :meth:`RecedingHorizon.advance`, or None for the first plan (and when nothing was left).
    The planner pads it with its prior mean up to ``T``."""
    warm_elites: np.ndarray | None = None
    """(E, T' <= T, A) the previous plan's elites, shifted past its executed actions as
    ``warm_start`` is, or None (the planner kept none, or nothing was left)."""


class RecedingHorizon:
    """The schedule of one receding-horizon episode.

    Each turn plans ``horizon`` steps ahead (with ``shrink``, only as far as the budget left:
    with a fixed horizon, as in DINO-WM, the last plans aim at a goal they have no actions
    left to reach), executes ``execute`` of them (fewer when the budget ends sooner) and
    carries the rest into the next plan's warm start. ``budget`` is the number of actions
    (model steps) in all; None runs until the caller stops.

    Usage::

        schedule = RecedingHorizon(horizon=5, execute=1, budget=5)
        while not schedule.done:
            turn = schedule.turn()
            actions, elites = plan(horizon=turn.horizon, warm_start=turn.warm_start, warm_elites=turn.warm_elites)
            execute(actions[: turn.execute])
            schedule.advance(actions, turn.execute, elites)
    """

    def __init__(self, horizon: int, *, execute: int = 5, budget: int | None = None, shrink: bool = False) -> None:
        for name, value in (("horizon", horizon), ("execute", execute)):
            if int(value) < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if budget is not None and int(budget) < 1:
            raise ValueError(f"budget must be >= 1, got {budget}")
        if shrink and budget is None:
            raise ValueError("a horizon that shrinks to the budget left needs a budget")
        self.horizon = int(horizon)
        self.execute = int(execute)
        self.budget = None if budget is None else int(budget)
        self.shrink = bool(shrink)
        self.executed = 0
        """Actions executed so far."""
        self.remainder: np.ndarray | None = None
        """(T', A) the last plan's unexecuted actions, or None."""
        self.elite_remainder: np.ndarray | None = None
        """(E, T', A) the unexecuted steps of the last plan's elites, or None."""

    @property
    def done(self) -> bool:
        """Whether the budget is spent (never, without a budget)."""
        return self.budget is not None and self.executed >= self.budget

    def horizon_at(self, executed: int) -> int:
        """The horizon of the plan made after ``executed`` actions."""
        if self.shrink and self.budget is not None:
            return max(1, min(self.horizon, self.budget - executed))
        return self.horizon

    def turn(self, horizon: int | None = None) -> Turn:
        """The next plan to make; ``horizon`` overrides the schedule's for this plan."""
        if self.done:
            raise RuntimeError(f"the budget of {self.budget} actions is spent")
        horizon = self.horizon_at(self.executed) if horizon is None else int(horizon)
        left = None if self.budget is None else self.budget - self.executed
        execute = min(self.execute, horizon) if left is None else min(self.execute, horizon, left)
        warm = None if self.remainder is None or len(self.remainder) == 0 else self.remainder[:horizon]
        elites = None if self.elite_remainder is None else self.elite_remainder[:, :horizon]
        return Turn(horizon=horizon, execute=execute, warm_start=warm, warm_elites=elites)

    def advance(self, actions: Any, executed: int, elites: Any = None) -> None:
        """Record that the first ``executed`` of a plan's ``actions`` (T, A) were executed;
        ``elites`` (E, T, A), the plan's kept elites in the same units, are shifted alike."""
        actions = np.asarray(actions, dtype=np.float32)
        if actions.ndim != 2:
            raise ValueError(f"a plan's actions must be (T, A), got shape {actions.shape}")
        if not 1 <= executed <= len(actions):
            raise ValueError(f"executed must be in [1, {len(actions)}] (the plan's horizon), got {executed}")
        self.executed += int(executed)
        self.remainder = actions[executed:].copy() if executed < len(actions) else None
        self.elite_remainder = shifted_elites(elites, executed, actions.shape[1])

    def reset(self) -> None:
        """Start a new episode."""
        self.executed = 0
        self.remainder = None
        self.elite_remainder = None


def shifted_elites(elites: Any, executed: int, width: int) -> np.ndarray | None:
    """(E, T - executed, A) float32: the steps of ``elites`` (E, T, A) after the executed ones;
    None when there are none (no elites, or nothing left of them)."""
    if elites is None:
        return None
    elites = np.asarray(elites, dtype=np.float32)
    if elites.ndim != 3 or elites.shape[2] != width:
        raise ValueError(f"a plan's elites must be (E, T, A = {width}), got shape {elites.shape}")
    rest = elites[:, executed:]
    return rest.copy() if rest.size else None


def elites_for(elites: np.ndarray | None, samples: int | None) -> np.ndarray | None:
    """The warm elites a plan of ``samples`` takes: at most ``samples - 1`` (sample 0 is its
    mean), all of them when ``samples`` is None (the server's default, 300, takes more than any
    plan keeps)."""
    if elites is None or samples is None:
        return elites
    return elites[: samples - 1] if samples > 1 else None


def padded(warm_start: np.ndarray | None, horizon: int, width: int) -> np.ndarray:
    """(horizon, width) normalised: ``warm_start`` truncated or padded with the prior mean 0."""
    out = np.zeros((horizon, width), dtype=np.float32)
    if warm_start is not None:
        rows = np.asarray(warm_start, dtype=np.float32)[:horizon]
        out[: len(rows)] = rows
    return out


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
    plan: "Plan"
    """The plan these came from."""
    warm_elites: np.ndarray | None = None
    """(E, T - k, A) float32 normalised: the plan's kept elites past the executed actions (iCEM's
    memory across MPC steps), or None."""


def split_plan(plan: "Plan", execute: int, horizon: int | None = None) -> MPCStep:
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
    return MPCStep(
        actions=np.array(plan.actions[:execute], dtype=np.float32),
        actions_normalized=np.array(plan.actions_normalized[:execute], dtype=np.float32),
        warm_start=padded(plan.actions_normalized[execute:], horizon, width),
        plan=plan,
        warm_elites=shifted_elites(plan.elites_normalized, execute, width),
    )


PlanFn = Callable[["PlanProblem"], "Plan"]


class MPCController:
    """Receding-horizon control with warm starts, in process, on :class:`RecedingHorizon`.

    ``planner`` is a planner (anything with ``plan(problems) -> plans``, such as
    :class:`wmvae.planning.CEMPlanner`) or any callable ``PlanProblem -> Plan`` (for example
    a client of the planning server). Each :meth:`act` plans the given problem (built by the
    caller from the latest observation), warm-started with the shifted remainder of the
    previous plan unless the problem brings its own warm start (and with the shifted elites it
    kept, iCEM's memory, unless the problem brings its own ``warm_elites``), and returns the
    first ``execute`` actions (DINO-WM executes 5).
    """

    def __init__(self, planner: Any, *, execute: int = 5) -> None:
        if execute < 1:
            raise ValueError(f"execute must be >= 1, got {execute}")
        plan_many = getattr(planner, "plan", None)
        self._plan: PlanFn = (lambda problem: plan_many([problem])[0]) if callable(plan_many) else planner
        self.execute = execute
        # No budget, and each problem brings its own horizon (act passes it to every turn).
        self.schedule = RecedingHorizon(horizon=1, execute=execute)
        self.warm_start: np.ndarray | None = None
        """(T, A) normalised warm start of the next plan, or None before the first plan."""
        self.warm_elites: np.ndarray | None = None
        """(E, T', A) normalised warm elites of the next plan, or None."""

    def reset(self) -> None:
        """Forget the previous plan (a new episode)."""
        self.schedule.reset()
        self.warm_start = None
        self.warm_elites = None

    def act(self, problem: "PlanProblem") -> MPCStep:
        """Plan ``problem`` and return the actions to execute now."""
        turn = self.schedule.turn(horizon=problem.horizon)
        if problem.warm_start is None and self.warm_start is not None:
            problem = dataclasses.replace(problem, warm_start=self.warm_start)
        elites = elites_for(self.warm_elites, problem.samples)
        if problem.warm_elites is None and elites is not None:
            problem = dataclasses.replace(problem, warm_elites=elites)
        plan = self._plan(problem)
        execute = min(turn.execute, len(plan.actions))
        self.schedule.advance(plan.actions_normalized, execute, plan.elites_normalized)
        step = split_plan(plan, execute, horizon=problem.horizon)
        self.warm_start, self.warm_elites = step.warm_start, step.warm_elites
        return step
