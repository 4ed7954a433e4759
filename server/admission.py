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

The time model is a rate in *units* per second, a unit being one rollout of one trajectory
for one step of its horizon (a CEM step of a batch costs the sum of samples x horizon of its
plans; a gradient step counts each restart 1 + ``BACKWARD_COST`` times, for its backward
pass), measured as an exponentially weighted average of the steps run (:class:`StepRate`).
A plan's ``units`` are its rollouts in all spread evenly over its iterations
(:func:`wmvae.planning.plan_rows`), so that iCEM's shrinking population and gd's one seeding
step of ``seed_samples`` candidates count what they cost; each step run is measured by what
its plans' states say it costs (``next_step_rows``).
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any, Iterable, Mapping

from server.errors import DeadlineExceeded, QueueFull

EWMA_WEIGHT = 0.2
"""Weight of the newest step in the measured rate."""
MAX_EXTRAPOLATION = 2
"""Steps up to this many times the largest measured one are estimated from the rate."""
TIME_MARGIN = 1.2
"""A batch is joined, or a plan queued behind others, only if it would finish with this factor of its time to spare."""
SERVICE_SHARE = 0.5
"""A plan joins a batch only if it would run in at most this share of its deadline."""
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
    """Cost units of one step that rolls out ``samples`` trajectories of ``horizon`` steps."""
    return samples * horizon


def finishes_in_time(now: float, batch: list[tuple[int, float]], step_s: float) -> bool:
    """Whether each (iterations left, deadline) of a batch ends by its deadline at ``step_s`` per
    step, with :data:`TIME_MARGIN` to spare (step times vary)."""
    return all(now + TIME_MARGIN * left * step_s <= deadline for left, deadline in batch if math.isfinite(deadline))


def edf_key(deadline: float, received_at: float, max_deadline_s: float) -> tuple[float, float]:
    """Sort key of a queued plan: its deadline, or ``max_deadline_s`` after arrival without one."""
    return (deadline if math.isfinite(deadline) else received_at + max_deadline_s, received_at)


class Admission:
    """The engine's admission decisions, over its queue and active plans (call with its lock held).

    Plans are duck-typed: ``model``, ``samples``, ``units``, ``deadline``, ``estimate``
    (shared / own bytes), ``inp.iterations``, ``inp.received_at``, ``iterations_left()`` and
    ``ticket.future``.
    """

    def __init__(self, settings: Any, rate: StepRate, memory_budget: int, metrics: Any) -> None:
        self.settings = settings
        self.rate = rate
        self.memory_budget = memory_budget
        self.metrics = metrics

    def _key(self, job: Any) -> tuple[float, float]:
        return edf_key(job.deadline, job.inp.received_at, self.settings.limits.max_deadline_s)

    def check_deadline(
        self, model: str, units: int, iterations: int, deadline: float, received_at: float,
        queue: Iterable[Any], active: Mapping[str, list[Any]],
    ) -> None:
        """Refuse a plan that cannot finish by ``deadline``: alone (DeadlineExceeded) or behind
        the work due before it, active and queued earlier-deadline plans (QueueFull, retry later)."""
        own = self.rate.seconds(model, units, iterations)
        if not math.isfinite(deadline) or own is None:
            return
        now = time.perf_counter()
        if now + own > deadline:
            self.metrics.rejected.labels("deadline").inc()
            raise DeadlineExceeded(
                f"the plan would take about {own:.2f} s even alone, more than its deadline leaves "
                f"({max(0.0, deadline - now):.2f} s): ask for fewer samples, steps or iterations, or a later deadline"
            )
        key = edf_key(deadline, received_at, self.settings.limits.max_deadline_s)
        ahead = sum(self.rate.seconds(j.model, j.units, j.iterations_left()) or 0.0 for a in active.values() for j in a)
        ahead += sum(self.rate.seconds(j.model, j.units, j.inp.iterations) or 0.0 for j in queue if self._key(j) <= key)
        if now + TIME_MARGIN * (ahead + own) > deadline:
            self.metrics.rejected.labels("late").inc()
            raise QueueFull(
                f"the plan cannot finish by its deadline behind the work due before it (about {ahead:.2f} s); retry later",
                retry_after_s=ahead,
            )

    def select(self, now: float, queue: Iterable[Any], active: Mapping[str, list[Any]]) -> tuple[list[Any], list[Any]]:
        """(plans to admit now, plans that can no longer meet their deadline even alone), EDF order."""
        budget = self.settings.max_batch_samples
        running = [j for a in active.values() for j in a]
        used = {name: sum(j.samples for j in a) for name, a in active.items()}
        units = {name: sum(j.units for j in a) for name, a in active.items()}
        batch = {name: [(j.iterations_left(), j.deadline) for j in a] for name, a in active.items()}
        shared = max((j.estimate.shared for j in running), default=0)
        own = sum(j.estimate.own for j in running)
        admitted: list[Any] = []
        hopeless: list[Any] = []
        blocked: set[str] = set()
        memory_full = False
        for job in sorted(queue, key=self._key):
            if job.ticket.future.done():
                continue
            alone = self.rate.step_seconds(job.model, job.units)
            if alone is not None and not finishes_in_time(now, [(job.inp.iterations, job.deadline)], alone):
                hopeless.append(job)
                continue
            if not self.settings.batching:
                fits = len(running) + len(admitted) == 0
            else:
                # A model whose first plan in line does not fit admits nothing after it, so
                # that a large plan is not overtaken forever by small ones.
                fits = job.model not in blocked and used[job.model] + job.samples <= budget
            fits = fits and not memory_full
            if fits and max(shared, job.estimate.shared) + own + job.estimate.own > self.memory_budget:
                fits, memory_full = False, True
            joined = batch[job.model] + [(job.inp.iterations, job.deadline)]
            if fits and batch[job.model] and any(math.isfinite(d) for _, d in joined):
                # Joining must leave every plan of the batch, this one included, on time. A
                # batch larger than any step measured waits: it grows by at most 2x a turn.
                step_s = self.rate.step_seconds(job.model, units[job.model] + job.units)
                fits = step_s is not None and finishes_in_time(now, joined, step_s)
                # Leave part of the new plan's deadline for waiting: a batch whose plans took
                # their whole deadline to run would let no queued plan join in time.
                span = job.deadline - job.inp.received_at
                fits = fits and (not math.isfinite(span) or job.inp.iterations * step_s <= SERVICE_SHARE * span)
            if not fits:
                blocked.add(job.model)
                continue
            used[job.model] += job.samples
            units[job.model] += job.units
            batch[job.model].append((job.inp.iterations, job.deadline))
            shared, own = max(shared, job.estimate.shared), own + job.estimate.own
            admitted.append(job)
        self.metrics.memory_reserved.set(shared + own)
        return admitted, hopeless
