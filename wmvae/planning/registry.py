"""The planners by name: what the engine, the CLI and the sim runner choose from.

Each entry names the class that plans its problems (one instance per served model; problems
of planners that share a class are batched together) and the frozen dataclass of the
planner's own settings, which a request passes as a map of numbers (``planner_options``).
Adding a planner is one module (its options and, if the CEM family's sampling hooks do not
fit, its class) and one line in :data:`PLANNERS`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from wmvae.planning.cem import CEMPlanner
from wmvae.planning.gauss_newton import LMOptions, LMPlanner
from wmvae.planning.gradient import GDOptions, GradientPlanner
from wmvae.planning.sampling import CEMOptions, ICEMOptions, MPPIOptions, OptionError

DEFAULT_PLANNER = "cem"


@dataclass(frozen=True)
class PlannerSpec:
    """One selectable planner."""

    name: str
    planner_class: type
    """Built once per world model as ``planner_class(model, **kwargs)``; has start / step / plan."""
    options: type
    """Frozen dataclass of the planner's own settings (numbers), with defaults."""
    summary: str


PLANNERS: dict[str, PlannerSpec] = {
    spec.name: spec
    for spec in (
        PlannerSpec("cem", CEMPlanner, CEMOptions, "cross-entropy method (Algorithm 1, DINO-WM's CEM)"),
        PlannerSpec("icem", CEMPlanner, ICEMOptions, "iCEM: coloured noise, kept elites, a shrinking population"),
        PlannerSpec("mppi", CEMPlanner, MPPIOptions, "MPPI: the mean of the samples weighted by exp(-cost / lambda)"),
        PlannerSpec("gd", GradientPlanner, GDOptions, "gradient descent (Adam) on the actions through the rollout, samples = restarts"),
        PlannerSpec("lm", LMPlanner, LMOptions, "Levenberg-Marquardt: Gauss-Newton steps on eq. 4's residuals, finite-difference Jacobians, samples = restarts"),
    )
}


def planner_spec(name: str) -> PlannerSpec:
    """The registry entry of planner ``name``; ValueError naming the choices otherwise."""
    try:
        return PLANNERS[name]
    except (KeyError, TypeError):
        raise ValueError(f"planner must be one of {', '.join(PLANNERS)}, got {name!r}") from None


def widest_step(samples: int, options: Any, parameters: int = 1) -> int:
    """The most trajectories one step of a plan rolls out (what admission counts): its ``samples``,
    or the candidates of a ``gd`` or ``lm`` plan's seeding step (``seed_samples``) when there are
    more, or an ``lm`` plan's first iteration (each restart with its ``parameters`` = T * A
    perturbed rollouts)."""
    planner_class = next((spec.planner_class for spec in PLANNERS.values() if type(options) is spec.options), None)
    if planner_class is None:
        raise TypeError(f"widest_step needs a planner's parsed options (parse_options), got {type(options).__name__}")
    return int(planner_class.widest_step(samples, options, parameters))


def plan_rows(name: str, samples: int, topk: int, iterations: int, options: Any, parameters: int = 1) -> int:
    """Rollouts of one trajectory that a plan costs in all, a back-propagated trajectory counted as
    1 + :data:`wmvae.planning.cem.BACKWARD_COST` of them (the server's time model counts these);
    ``parameters`` = T * A, the numbers of one action sequence (an ``lm`` plan's Jacobians cost them)."""
    return int(planner_spec(name).planner_class.plan_rows(samples, topk, iterations, options, parameters))


def option_fields(name: str) -> dict[str, Any]:
    """Planner ``name``'s options and their defaults."""
    return {f.name: f.default for f in dataclasses.fields(planner_spec(name).options)}


def parse_options(name: str, options: Mapping[str, Any] | Any | None, samples: int | None = None) -> Any:
    """Planner ``name``'s options from a map of numbers (None: the defaults), checked field by field,
    and, given the plan's ``samples``, against them too (an options type's ``check_samples``).

    Unknown names, non-numbers, fractional values of integer options and values out of range
    raise ValueError naming the option.
    """
    parsed = _parse_options(name, options)
    if samples is not None and hasattr(parsed, "check_samples"):
        parsed.check_samples(samples)
    return parsed


def _parse_options(name: str, options: Mapping[str, Any] | Any | None) -> Any:
    spec = planner_spec(name)
    if options is None:
        return spec.options()
    if isinstance(options, spec.options):
        return options
    if not isinstance(options, Mapping):
        raise ValueError(f"options of planner {name!r} must be a map of names to numbers, got {type(options).__name__}")
    defaults = option_fields(name)
    unknown = sorted(str(k) for k in options if k not in defaults)
    if unknown:
        takes = ", ".join(defaults) or "no options"
        raise OptionError(unknown[0], f"is not an option of planner {name!r} (it takes: {takes})")
    values = {}
    for key, value in options.items():
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not math.isfinite(value):
            raise OptionError(str(key), f"must be a finite number, got {value!r}")
        if isinstance(defaults[key], int):
            if float(value) != int(value):
                raise OptionError(str(key), f"must be an integer, got {value!r}")
            value = int(value)
        values[key] = type(defaults[key])(value)
    return spec.options(**values)  # its own range checks raise OptionError
