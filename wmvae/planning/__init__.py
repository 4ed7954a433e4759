"""Planning with the per-step novelty cost (paper eq. 4, Algorithm 1), batched over
problems: CEM, iCEM, MPPI, gradient descent and Levenberg-Marquardt (:data:`PLANNERS`), and model-predictive
control (:class:`RecedingHorizon`, :class:`MPCController`).

The planner talks to the world model only through :class:`PlanningModel`; it knows nothing
of HTTP or gRPC. The server's engine drives it one iteration at a time with
:meth:`CEMPlanner.start` / :meth:`CEMPlanner.step`.

The names below are imported on first use, so that ``wmvae.planning.mpc`` (numpy only) can
be used by the sim runner without importing torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS = {
    "wmvae.planning.cem": ("CEMPlanner", "PlannerStats", "PlanState"),
    "wmvae.planning.gauss_newton": ("LMOptions", "LMPlanner", "LMState"),
    "wmvae.planning.gradient": ("GDOptions", "GDState", "GradientPlanner"),
    "wmvae.planning.mpc": ("MPCController", "MPCStep", "RecedingHorizon", "Turn", "split_plan"),
    "wmvae.planning.problem": ("NOVELTY_SCALES", "Plan", "PlanProblem"),
    "wmvae.planning.protocol": ("PlanningModel",),
    "wmvae.planning.registry": ("DEFAULT_PLANNER", "PLANNERS", "PlannerSpec", "option_fields", "parse_options", "plan_rows", "planner_spec", "widest_step"),
    "wmvae.planning.sampling": ("CEMOptions", "ICEMOptions", "MPPIOptions"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = [
    "CEMOptions",
    "CEMPlanner",
    "DEFAULT_PLANNER",
    "GDOptions",
    "GDState",
    "GradientPlanner",
    "ICEMOptions",
    "LMOptions",
    "LMPlanner",
    "LMState",
    "MPCController",
    "MPCStep",
    "MPPIOptions",
    "NOVELTY_SCALES",
    "PLANNERS",
    "Plan",
    "PlanProblem",
    "PlanState",
    "PlannerSpec",
    "PlannerStats",
    "PlanningModel",
    "RecedingHorizon",
    "Turn",
    "option_fields",
    "parse_options",
    "plan_rows",
    "planner_spec",
    "split_plan",
    "widest_step",
]
assert sorted(__all__) == sorted(_MODULE_OF), "keep __all__ and _EXPORTS in step"


def __getattr__(name: str) -> Any:
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'wmvae.planning' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:  # for type checkers and IDEs, which do not run __getattr__
    from wmvae.planning.cem import CEMPlanner, PlannerStats, PlanState
    from wmvae.planning.gauss_newton import LMOptions, LMPlanner, LMState
    from wmvae.planning.gradient import GDOptions, GDState, GradientPlanner
    from wmvae.planning.mpc import MPCController, MPCStep, RecedingHorizon, Turn, split_plan
    from wmvae.planning.problem import NOVELTY_SCALES, Plan, PlanProblem
    from wmvae.planning.protocol import PlanningModel
    from wmvae.planning.registry import DEFAULT_PLANNER, PLANNERS, PlannerSpec, option_fields, parse_options, plan_rows, planner_spec, widest_step
    from wmvae.planning.sampling import CEMOptions, ICEMOptions, MPPIOptions
