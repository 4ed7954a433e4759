"""A submitted request's handle (:class:`Ticket`) and the engine's records of queued requests.

A transport awaits the ticket's future; the engine's worker settles it with the answer or a
:class:`~server.errors.ServiceError`. Whichever side settles a future first wins: a request
cancelled by its client is simply dropped by the worker at its next turn.
"""

from __future__ import annotations

import concurrent.futures
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

from server import admission
from server.budget import Estimate
from server.errors import Cancelled, ServiceError
from server.requests import PlanInput
from wmvae.planning.protocol import Planner, PlannerState

if TYPE_CHECKING:
    from server.engine import Engine


class Ticket:
    """A submitted request: await :attr:`future`; :meth:`cancel` gives its place up."""

    def __init__(self, engine: "Engine", operation: str) -> None:
        self.future: concurrent.futures.Future = concurrent.futures.Future()
        self.operation = operation
        self._engine = engine

    def cancel(self, error: ServiceError | None = None, reason: str | None = None) -> None:
        """End the request now with ``error`` (default: Cancelled); the engine drops it.

        ``reason``: count it in ``wmvae_engine_rejected_total`` under this reason (``deadline``,
        ``cancelled``) when this call is what ended it.
        """
        if settle(self.future, error=error or Cancelled("the request was cancelled")):
            if reason:
                self._engine.metrics.rejected.labels(reason).inc()
            self._engine._wake()


def settle(future: concurrent.futures.Future, result: Any = None, error: BaseException | None = None) -> bool:
    """Resolve ``future`` unless it is done already (cancelled by its client); True if this call did."""
    try:
        if error is not None:
            future.set_exception(error)
        else:
            future.set_result(result)
        return True
    except concurrent.futures.InvalidStateError:
        return False


@dataclass(eq=False)
class PlanJob:
    ticket: Ticket
    model: str
    inp: PlanInput
    samples: int
    deadline: float
    """perf_counter() after which the plan is ended with DEADLINE_EXCEEDED (inf: none)."""
    queued_at: float
    estimate: Estimate = Estimate(0, 0)
    """Memory the plan needs once admitted (:mod:`server.budget`)."""
    admitted_at: float = 0.0
    encode_s: float = 0.0
    units: int = 0
    """Cost units of one step of this plan on average over its iterations: its rollouts in all
    (:func:`wmvae.planning.plan_rows`: iCEM's shrinking population, gd's seed candidates and
    backward passes) x horizon / iterations (:func:`server.admission.plan_units`)."""
    planner: Planner | None = None
    """The planner instance that runs it (set when it starts)."""
    state: PlannerState | None = None

    def next_step_units(self) -> int:
        """Cost units of the step it is about to run (the average before it has started)."""
        if self.state is None:
            return self.units
        return admission.plan_units(self.state.next_step_rows, self.inp.horizon)

    def iterations_left(self) -> int:
        return self.inp.iterations - (self.state.iteration if self.state is not None else 0)


@dataclass(eq=False)
class Job:
    """A rollout or novelty request: ``run`` is called on the worker thread."""

    ticket: Ticket
    run: Callable[[float], Any]
    """Called with the time the job left the queue; returns the output."""
    deadline: float
    queued_at: float
