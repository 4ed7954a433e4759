"""Which queued plans the engine admits: earliest deadline first, within samples, memory and time.

The engine keeps admitting a plan only while three budgets hold for the batch it joins:

- samples: the samples of a model's active plans stay within ``max_batch_samples``;
- memory: the largest ``shared`` estimate plus the sum of ``own`` estimates of every
  active plan stays within the plan memory budget (:mod:`server.budget`);
- time: every active plan that has a deadline, the new one included, still finishes by it
  when each CEM step takes as long as the rate measured so far says for the larger batch.

Queued plans are taken earliest deadline first (a plan without a deadline counts as due
``max_deadline_s`` after its arrival, so it is not starved for ever). A plan that cannot
finish by its deadline even alone is ended at once; one that could but not behind the
work ahead of it is refused at submission with RESOURCE_EXHAUSTED and a Retry-After of
about when that work is done. Admitting every plan into one shared batch would otherwise
make every one of them miss its deadline.

The time model is a rate in *units* per second, a unit being one sample for one step of
its horizon (a CEM step of a batch costs the sum of samples x horizon of its plans),
measured as an exponentially weighted average of the steps run (:class:`StepRate`).
"""

from __future__ import annotations

import math
import threading

EWMA_WEIGHT = 0.2
"""Weight of the newest step in the measured rate."""
MAX_EXTRAPOLATION = 2
"""Steps up to this many times the largest measured one are estimated from the rate."""
FIXED_STEP_S = 0.002
"""Seconds of a step that do not grow with its size (sampling, sorting, bookkeeping)."""


class StepRate:
    """Units (sample x step) per second the world model gets through, per model (thread-safe).

    It does not extrapolate: for a step more than :data:`MAX_EXTRAPOLATION` times the
    largest one measured it has no estimate, so that the rate of small steps (the warm-up)
    never refuses a large plan; the plan runs and its steps are measured.
    """

    def __init__(self) -> None:
        self._rate: dict[str, float] = {}
        self._largest: dict[str, int] = {}
        self._lock = threading.Lock()

    def observe(self, model: str, units: int, seconds: float) -> None:
        if units <= 0 or seconds <= 0:
            return
        rate = units / max(seconds - FIXED_STEP_S, seconds / 2)
        with self._lock:
            old = self._rate.get(model)
            self._rate[model] = rate if old is None else (1 - EWMA_WEIGHT) * old + EWMA_WEIGHT * rate
            self._largest[model] = max(units, self._largest.get(model, 0))

    def step_seconds(self, model: str, units: int) -> float | None:
        """Expected seconds of one step over ``units``; None when not measured at such a size."""
        with self._lock:
            rate, largest = self._rate.get(model), self._largest.get(model, 0)
        if rate is None or units > MAX_EXTRAPOLATION * largest:
            return None
        return FIXED_STEP_S + units / rate

    def seconds(self, model: str, units: int, steps: int) -> float | None:
        """Expected seconds of ``steps`` steps of ``units`` each (None: not measured yet)."""
        one = self.step_seconds(model, units)
        return None if one is None else steps * one


def plan_units(samples: int, horizon: int) -> int:
    """Cost units of one CEM step of a plan."""
    return samples * horizon


def finishes_in_time(now: float, batch: list[tuple[int, float]], step_s: float) -> bool:
    """Whether each (iterations left, deadline) of a batch ends by its deadline at ``step_s`` per step."""
    return all(now + left * step_s <= deadline for left, deadline in batch if math.isfinite(deadline))


def edf_key(deadline: float, received_at: float, max_deadline_s: float) -> tuple[float, float]:
    """Sort key of a queued plan: its deadline, or ``max_deadline_s`` after arrival without one."""
    return (deadline if math.isfinite(deadline) else received_at + max_deadline_s, received_at)
