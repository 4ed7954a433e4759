"""Planning with the per-step novelty cost (paper eq. 4, Algorithm 1), batched over
problems: CEM, iCEM, MPPI and gradient descent (:data:`PLANNERS`), and a model-predictive-control
helper.

The planner talks to the world model only through :class:`PlanningModel`; it knows nothing
of HTTP or gRPC. The server's engine drives it one iteration at a time with
:meth:`CEMPlanner.start` / :meth:`CEMPlanner.step`.
"""

from wmvae.planning.cem import CEMPlanner, PlannerStats, PlanState
from wmvae.planning.gradient import GDOptions, GDState, GradientPlanner
from wmvae.planning.mpc import MPCController, MPCStep, split_plan
from wmvae.planning.problem import Plan, PlanProblem
from wmvae.planning.protocol import PlanningModel
from wmvae.planning.registry import DEFAULT_PLANNER, PLANNERS, PlannerSpec, option_fields, parse_options, planner_spec
from wmvae.planning.sampling import CEMOptions, ICEMOptions, MPPIOptions

__all__ = [
    "CEMOptions",
    "CEMPlanner",
    "DEFAULT_PLANNER",
    "GDOptions",
    "GDState",
    "GradientPlanner",
    "ICEMOptions",
    "MPPIOptions",
    "MPCController",
    "MPCStep",
    "PLANNERS",
    "Plan",
    "PlanProblem",
    "PlanState",
    "PlannerSpec",
    "PlannerStats",
    "PlanningModel",
    "option_fields",
    "parse_options",
    "planner_spec",
    "split_plan",
]
