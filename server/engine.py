"""The transport-free engine: one worker thread runs every model call, with iteration-level batching.

The worker loops over *turns*. One turn:

1. drops requests that are finished already (the client cancelled or went away, which
   settles the request's future) or whose deadline passed;
2. admits queued plan requests, first come first served, while the samples of the plans
   active on a model stay within ``max_batch_samples`` (one plan at a time with
   ``batching=False``), encodes the start and goal images of all newly admitted plans in
   one encoder batch per model, and starts their planner states (the planner each request
   names, :data:`wmvae.planning.PLANNERS`);
3. runs up to ``max_jobs_per_turn`` rollout / novelty jobs;
4. runs ONE ``planner.step`` per model and planner class over every active plan of that
   model, i.e. one iteration of all of them in one batched world-model call (CEM, iCEM and
   MPPI plans share one; gradient-descent plans have their own);
5. settles the plans that finished.

New plans therefore join between two iterations of the running ones instead of waiting
for them to finish (continuous batching), rollouts and novelty requests are served between
iterations so that neither kind starves the other, and every model call happens on the
worker thread, never on a transport's event loop. The CEM planner draws each plan's noise
from the plan's own seeded generator, so a plan gets the same actions alone or batched
(up to the last float bits of batched matmuls; see :mod:`wmvae.planning.cem`).

Transports call :meth:`Engine.submit_plan` (and the rollout / novelty variants) from a
thread of their own: it validates the request, raising :class:`InvalidArgument`, decodes
its images and resizes them to the encoder's input (so that a queued request holds S x S
pixels whatever size it arrived at), and returns a :class:`Ticket` whose future the
transport awaits. Settling or cancelling the
future from outside frees the request's place at once (queued) or at the next turn (active).

Beside it: :mod:`server.tickets` (the ticket and the queue's records of requests) and
:mod:`server.jobs` (each request's model work: checks, encoding and starting plans,
rollouts, novelty scores).
"""

from __future__ import annotations

import functools
import logging
import math
import threading
import time
from collections import deque
from typing import Any, Callable, Mapping

import numpy as np
import torch

from server import admission, validation
from server.affinity import pin_current_thread
from server.budget import MemoryEstimator, ModelShape, default_memory_budget
from server.codec import Observation
from server.errors import (
    DeadlineExceeded,
    InternalError,
    InvalidArgument,
    QueueFull,
    ServiceError,
    Unavailable,
)
from server.jobs import JOBS, check_plan, start_plans
from server.metrics import Metrics
from server.requests import (
    DEFAULT_HORIZON,
    DEFAULT_ITERATIONS,
    DEFAULT_PLANNER,
    DEFAULT_SAMPLES,
    DEFAULT_TOPK,
    ModelInfo,
    PlanInput,
    PlanOutput,
    Timings,
    model_info,
)
from server.settings import EngineSettings, Limits
from server.tickets import Job, PlanJob, Ticket, settle
from wmvae.planning import PLANNERS, parse_options, plan_rows, widest_step
from wmvae.planning.protocol import Planner
from wmvae.runtime import release_freed_memory
from wmvae.world_model import WorldModel

log = logging.getLogger(__name__)

# How long an idle worker sleeps before it looks at its state again (it is woken on work).
IDLE_WAIT_S = 0.5
# Idle this long after work, the worker returns freed memory to the system.
TRIM_AFTER_IDLE_S = 1.0


# The plan request fields that :meth:`Engine.precheck_plan` reads, by their names in both transports.
PRECHECKED_PLAN_FIELDS: tuple[str, ...] = ("samples", "topk", "iterations", "horizon", "planner", "planner_options", "deadline_s")


def plan_step_units(planner: str, samples: int, topk: int, iterations: int, horizon: int, options: Any, step_action_dim: int = 1) -> int:
    """Cost units of one step of a plan, on average: what it costs in all
    (:func:`wmvae.planning.plan_rows`) spread over its iterations (the engine's time model)."""
    rows = plan_rows(planner, samples, topk, iterations, options, parameters=horizon * step_action_dim)
    return admission.plan_units(math.ceil(rows / iterations), horizon)


def _within_limits(samples: int, topk: int, iterations: int, horizon: int, limits: Limits) -> bool:
    """Whether a plan's sizes are inside the limits: only then is its cost worked out before
    validation (outside, a huge ``iterations`` would keep the event loop counting)."""
    return (1 <= samples <= limits.max_samples and 1 <= topk <= samples and 1 <= iterations <= limits.max_iterations
            and 1 <= horizon <= limits.max_horizon)


# --- the engine ------------------------------------------------------------------------------
class Engine:
    """Serves plans, rollouts and novelty scores of several world models from one worker thread.

    Args:
        models: served world models by name (their scene).
        settings: batch budget, queue bound, batching on or off, request limits.
        metrics: where queue depth, batch sizes and iteration counts go (a fresh registry
            by default).
        planner_factory: ``(model, planner_class) -> planner``, called once per model and
            planner class of :data:`wmvae.planning.PLANNERS` (default ``planner_class(model)``).
    """

    def __init__(
        self,
        models: Mapping[str, WorldModel],
        settings: EngineSettings | None = None,
        metrics: Metrics | None = None,
        planner_factory: Callable[[WorldModel, type], Planner] | None = None,
    ) -> None:
        if not models:
            raise ValueError("the engine needs at least one model")
        self.settings = settings or EngineSettings()
        self.metrics = metrics or Metrics()
        self.models: dict[str, WorldModel] = dict(models)
        factory = planner_factory or (lambda model, planner_class: planner_class(model))
        classes = list(dict.fromkeys(spec.planner_class for spec in PLANNERS.values()))
        # Plans of planners that share a class share its batched world-model calls.
        self.planners: dict[str, dict[type, Planner]] = {
            name: {cls: factory(m, cls) for cls in classes} for name, m in self.models.items()
        }
        self._infos = {name: model_info(name, m) for name, m in self.models.items()}
        self._cond = threading.Condition()
        self._queue: deque[PlanJob] = deque()
        self._jobs: deque[Job] = deque()
        self._active: dict[str, list[PlanJob]] = {name: [] for name in self.models}
        self._accepting = True
        self._stop = False
        self._ready = False
        self._plan_seconds_ewma = 1.0
        self.memory_budget = self.settings.memory_budget_bytes or default_memory_budget()
        # Image decoding happens outside the engine, bounded by the decode pool: kept apart.
        self.plan_memory_budget = self.memory_budget - self.settings.decode_reserve_bytes()
        if self.plan_memory_budget <= 0:
            raise ValueError(
                f"the memory budget ({self.memory_budget} bytes) does not cover image decoding "
                f"({self.settings.decode_reserve_bytes()} bytes): raise it or lower max_image_pixels"
            )
        self.estimators = {
            name: MemoryEstimator(ModelShape.of(m), getattr(m, "inference_chunk", None), self.plan_memory_budget // 4)
            for name, m in self.models.items()
        }
        self.step_rate = admission.StepRate()
        self.admission = admission.Admission(self.settings, self.step_rate, self.plan_memory_budget, self.metrics)
        self._work_since_trim = False
        self.metrics.memory_budget.set(self.memory_budget)
        self._in_turn = 0  # requests taken off the queues by the running turn, not yet active or done
        self._thread: threading.Thread | None = None

    # --- life cycle ----------------------------------------------------------------------------
    def start(self) -> "Engine":
        """Start the worker thread (idempotent)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._worker, name="wmvae-engine", daemon=True)
            self._thread.start()
        return self

    def warmup(self, timeout_s: float = 300.0) -> None:
        """Run one small plan per model (first calls allocate and pick kernels), then mark ready."""
        tickets = []
        for name, model in self.models.items():
            size = int(model.config.encoder.image_size)
            blank = Observation(field="warmup_image", image=np.zeros((size, size, 3), np.uint8))
            samples = min(8, self.settings.max_batch_samples)
            inp = PlanInput(model=name, start=blank, goal=blank, horizon=2, samples=samples, topk=min(2, samples), iterations=1)
            tickets.append(self.submit_plan(inp))
        for ticket in tickets:
            ticket.future.result(timeout=timeout_s)
        self._ready = True
        log.info("engine warmed up: %s", ", ".join(self.models))

    def mark_ready(self) -> None:
        """Declare the engine ready without a warm-up."""
        self._ready = True

    @property
    def ready(self) -> bool:
        """True once warmed up and until shutdown begins."""
        return self._ready and self._accepting

    def close(self, drain: bool = True, timeout_s: float = 30.0) -> bool:
        """Stop taking requests; with ``drain``, let the queued and active ones finish first.

        Returns True when everything finished in time; what is left is ended with UNAVAILABLE.
        """
        with self._cond:
            self._accepting = False
            self._cond.notify_all()
        drained = self.wait_idle(timeout_s) if drain else False
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=max(5.0, timeout_s))
        self._fail_everything(Unavailable("the server is shutting down"))
        return drained

    def cancel_all(self, error: ServiceError) -> None:
        """End every queued and running request with ``error`` (thread-safe; the worker cleans up)."""
        with self._cond:
            pending = list(self._queue) + list(self._jobs) + [j for a in self._active.values() for j in a]
            self._cond.notify_all()
        for job in pending:
            job.ticket.cancel(error)

    def wait_idle(self, timeout_s: float) -> bool:
        """Wait until no request is queued or running; False on timeout."""
        end = time.perf_counter() + timeout_s
        with self._cond:
            while self.in_flight() > 0:
                left = end - time.perf_counter()
                if left <= 0:
                    return False
                self._cond.wait(timeout=min(left, IDLE_WAIT_S))
        return True

    def queued(self) -> int:
        """Plans waiting for admission (not counting those already cancelled)."""
        with self._cond:
            return sum(1 for j in self._queue if not j.ticket.future.done())

    def in_flight(self) -> int:
        """Requests queued or running."""
        return len(self._queue) + len(self._jobs) + self._in_turn + sum(len(a) for a in self._active.values())

    # --- what is served ------------------------------------------------------------------------
    def model_infos(self) -> list[ModelInfo]:
        return list(self._infos.values())

    def resolve_model(self, name: str | None) -> str:
        """The served model's name: ``name``, or the only model when ``name`` is empty."""
        if not name:
            if len(self.models) == 1:
                return next(iter(self.models))
            raise InvalidArgument("model", f"is required when several models are served ({', '.join(self.models)})")
        if name not in self.models:
            raise InvalidArgument("model", f"unknown model {name!r}; served: {', '.join(self.models)}")
        return name

    # --- submission (any thread) -------------------------------------------------------------
    def precheck_plan(self, model: str | None, fields: Mapping[str, Any], received_at: float) -> None:
        """The refusals that need no decoding: draining, a full queue, a deadline it cannot meet.

        ``fields``: the request's ``samples``, ``topk``, ``horizon``, ``iterations``, ``planner``,
        ``planner_options`` and ``deadline_s`` as sent (missing or None: the defaults). Transports
        call it before they decode the request's images, so that a refusal costs milliseconds;
        :meth:`submit_plan` checks again. A plan is counted as :meth:`submit_plan` counts it (a
        ``gd`` plan's seeding and backward passes included); ill-typed values are left to its
        validation, and only the queue's room is checked then.
        """
        name = self.resolve_model(model)
        defaults = (("samples", DEFAULT_SAMPLES), ("topk", DEFAULT_TOPK), ("iterations", DEFAULT_ITERATIONS), ("horizon", DEFAULT_HORIZON))
        ints = [validation.int_or_none(fields.get(k), d) for k, d in defaults]
        units = None
        limits = self.settings.limits
        if None not in ints and _within_limits(*ints, limits):
            samples, topk, iterations, horizon = ints
            planner = fields.get("planner") or DEFAULT_PLANNER
            try:
                options = parse_options(planner, fields.get("planner_options"), samples)
                units = plan_step_units(planner, samples, topk, iterations, horizon, options, self.models[name].step_action_dim)
            except (KeyError, TypeError, ValueError):
                pass  # submit_plan names what is wrong
        deadline_s = fields.get("deadline_s")
        deadline = math.inf
        if isinstance(deadline_s, (int, float)) and not isinstance(deadline_s, bool) and 0 < deadline_s < math.inf:
            deadline = received_at + deadline_s
        with self._cond:
            self._check_accepting()
            self._purge_queue_locked()
            if units is None:
                self._check_queue_locked()
            else:
                self._check_room_locked(name, units, iterations, deadline, received_at)

    def submit_plan(self, inp: PlanInput) -> Ticket:
        """Validate a plan request and queue it; raises InvalidArgument, QueueFull, DeadlineExceeded or Unavailable."""
        name = self.resolve_model(inp.model)
        job = self._validate_plan(name, inp)
        with self._cond:
            self._check_accepting()
            self._purge_queue_locked()
            self._check_room_locked(name, job.units, job.inp.iterations, job.deadline, inp.received_at)
            self._queue.append(job)
            self._gauges_locked()
            self._cond.notify_all()
        return job.ticket

    def check_queues(self, kind: str) -> None:
        """Whether a ``plan`` or ``job`` (rollout / novelty) could queue now: Unavailable or QueueFull if not.

        Needs nothing of the request, so that HTTP can refuse before it reads the body.
        """
        with self._cond:
            self._check_accepting()
            if kind == "plan":
                self._purge_queue_locked()
                self._check_queue_locked()
            else:
                self._jobs = deque(j for j in self._jobs if not j.ticket.future.done())
                self._check_jobs_locked()

    def precheck_job(self, model: str | None) -> None:
        """The refusals of a rollout / novelty request that need no decoding (draining, a full queue)."""
        self.resolve_model(model)
        self.check_queues("job")

    def submit_job(self, operation: str, inp: Any) -> Ticket:
        """Validate a request of job endpoint ``operation`` (:data:`server.jobs.JOBS`) and queue it for the worker."""
        kind = JOBS[operation]
        name = self.resolve_model(inp.model)
        model = self.models[name]
        checked = kind.check(model, self.estimators[name], self.plan_memory_budget, inp, self.settings.limits)
        run = functools.partial(kind.run, name, model, self.metrics, checked, inp)
        return self._submit_job(operation, run, inp.received_at, inp.deadline_s)

    def _submit_job(self, operation: str, run: Callable[[float], Any], received_at: float, deadline_s: float | None) -> Ticket:
        ticket = Ticket(self, operation)
        job = Job(ticket=ticket, run=run, deadline=self._deadline(received_at, deadline_s), queued_at=time.perf_counter())
        with self._cond:
            self._check_accepting()
            self._jobs = deque(j for j in self._jobs if not j.ticket.future.done())
            self._check_jobs_locked()
            self._jobs.append(job)
            self._gauges_locked()
            self._cond.notify_all()
        return ticket

    def _check_jobs_locked(self) -> None:
        if len(self._jobs) >= self.settings.max_queue:
            self.metrics.rejected.labels("queue_full").inc()
            raise QueueFull(f"the job queue is full ({self.settings.max_queue} waiting); retry later", retry_after_s=1.0)

    def _check_queue_locked(self) -> None:
        if len(self._queue) >= self.settings.max_queue:
            self.metrics.rejected.labels("queue_full").inc()
            raise QueueFull(
                f"the plan queue is full ({self.settings.max_queue} waiting); retry later", retry_after_s=self._retry_after_s()
            )

    def _check_room_locked(self, name: str, units: int, iterations: int, deadline: float, received_at: float) -> None:
        """Queue room, and a deadline the plan can meet behind the work due before it (server.admission)."""
        self._check_queue_locked()
        self.admission.check_deadline(name, units, iterations, deadline, received_at, self._queue, self._active)

    def _check_accepting(self) -> None:
        if not self._accepting:
            raise Unavailable("the server is shutting down and takes no new requests", retry_after_s=1.0)

    # --- validation (server.validation, server.jobs) ------------------------------------------
    def _deadline(self, received_at: float, deadline_s: float | None) -> float:
        return validation.deadline_at(received_at, deadline_s, self.settings.limits)

    def _validate_plan(self, name: str, inp: PlanInput) -> PlanJob:
        checked, estimate = check_plan(name, self.models[name], self.estimators[name], self.plan_memory_budget, inp, self.settings)
        return PlanJob(
            ticket=Ticket(self, "plan"), model=name, inp=checked,
            samples=widest_step(checked.samples, checked.planner_options, checked.horizon * self.models[name].step_action_dim),
            units=plan_step_units(checked.planner, checked.samples, checked.topk, checked.iterations, checked.horizon, checked.planner_options,
                                  self.models[name].step_action_dim),
            deadline=self._deadline(inp.received_at, inp.deadline_s), queued_at=time.perf_counter(), estimate=estimate,
        )

    # --- the worker ------------------------------------------------------------------------------
    def _wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def _worker(self) -> None:
        torch.set_grad_enabled(False)  # thread-local: nothing the worker runs needs gradients
        pin_current_thread(self.settings.compute_cpus)  # before its first torch op starts the OpenMP team
        while True:
            with self._cond:
                idle_since = time.perf_counter()
                while not (self._stop or self._queue or self._jobs or any(self._active.values())):
                    self._cond.wait(timeout=IDLE_WAIT_S)
                    if self._work_since_trim and time.perf_counter() - idle_since >= TRIM_AFTER_IDLE_S:
                        # A burst is over: hand the freed heap back (malloc keeps it otherwise).
                        self._work_since_trim = False
                        release_freed_memory()
                if self._stop:
                    return
                now = time.perf_counter()
                self._drop_finished_locked(now)
                admitted = self._admit_locked(now)
                jobs = [self._jobs.popleft() for _ in range(min(len(self._jobs), self.settings.max_jobs_per_turn))]
                self._in_turn = len(admitted) + len(jobs)
                self._gauges_locked()
            try:
                self._turn(admitted, jobs)
            except Exception as exc:  # a bug in a turn must not kill the worker: fail what it touched
                log.exception("engine turn failed")
                error = InternalError(f"the engine failed: {type(exc).__name__}: {exc}")
                for job in admitted + [j for a in self._active.values() for j in a]:
                    settle(job.ticket.future, error=error)
                for j in jobs:
                    settle(j.ticket.future, error=error)
            with self._cond:
                self._in_turn = 0
                self._gauges_locked()
                self._cond.notify_all()  # wakes wait_idle()

    def _turn(self, admitted: list[PlanJob], jobs: list[Job]) -> None:
        self._work_since_trim = True
        if admitted:
            self._start_plans(admitted)
        for job in jobs:
            self._run_job(job)
        for name, active in self._active.items():
            if active:
                self._step(name, active)

    def _drop_finished_locked(self, now: float) -> None:
        """Remove settled (cancelled) requests; end the ones past their deadline."""
        expired = DeadlineExceeded("the request's deadline passed before its plan was ready")
        for job in list(self._queue) + [j for a in self._active.values() for j in a]:
            if not job.ticket.future.done() and now > job.deadline:
                self.metrics.rejected.labels("deadline").inc()
                settle(job.ticket.future, error=expired)
        for job in self._jobs:
            if not job.ticket.future.done() and now > job.deadline:
                self.metrics.rejected.labels("deadline").inc()
                settle(job.ticket.future, error=DeadlineExceeded("the request's deadline passed before it ran"))
        self._purge_queue_locked()
        self._jobs = deque(j for j in self._jobs if not j.ticket.future.done())
        for name, active in self._active.items():
            keep = []
            for job in active:
                if job.ticket.future.done():
                    job.state.cancel()
                else:
                    keep.append(job)
            self._active[name] = keep

    def _purge_queue_locked(self) -> None:
        self._queue = deque(j for j in self._queue if not j.ticket.future.done())

    def _admit_locked(self, now: float) -> list[PlanJob]:
        """Queued plans, earliest deadline first, while samples, memory and deadlines allow (server.admission)."""
        admitted, hopeless = self.admission.select(now, self._queue, self._active)
        for job in hopeless:
            self.metrics.rejected.labels("deadline").inc()
            settle(job.ticket.future, error=DeadlineExceeded("the plan can no longer finish by its deadline"))
        taken = set(map(id, admitted))
        self._queue = deque(j for j in self._queue if id(j) not in taken and not j.ticket.future.done())
        for job in admitted:
            job.admitted_at = now
        return admitted

    def _start_plans(self, admitted: list[PlanJob]) -> None:
        """Encode the images of the admitted plans (one batch per model), start their planners."""
        by_model: dict[str, list[PlanJob]] = {}
        for job in admitted:
            by_model.setdefault(job.model, []).append(job)
        for name, plans in by_model.items():
            start_plans(name, self.models[name], self.planners[name], self.metrics, plans, self._active[name])

    def _step(self, name: str, active: list[PlanJob]) -> None:
        """One iteration of every active plan of model ``name``, then settle the finished ones.

        Plans are stepped per planner instance: one batched world-model call for each planner
        class that has active plans (CEM, iCEM and MPPI share one).
        """
        step_units = sum(j.next_step_units() for j in active)  # before the step: it changes what the next one costs
        groups: dict[int, list[PlanJob]] = {}
        for job in active:
            groups.setdefault(id(job.planner), []).append(job)
        t0 = time.perf_counter()
        failed: set[int] = set()
        for jobs in groups.values():
            planner = jobs[0].planner
            if hasattr(planner, "chunk"):  # rows per world-model call: within the memory budget
                planner.chunk = self.estimators[name].chunk_rows(max(j.inp.horizon for j in jobs), sum(j.samples for j in jobs))
            try:
                planner.step([j.state for j in jobs])
            except Exception as exc:
                log.exception("planner step failed for model %s", name)
                for job in jobs:
                    failed.add(id(job))
                    settle(job.ticket.future, error=InternalError(f"the planner failed: {type(exc).__name__}: {exc}"))
        active = [j for j in active if id(j) not in failed]
        self._active[name] = active
        if not active:
            return
        now = time.perf_counter()
        self.step_rate.observe(name, step_units, now - t0)
        self.metrics.step_seconds.labels(name).observe(now - t0)
        self.metrics.step_samples.labels(name).observe(sum(j.samples for j in active))
        self.metrics.step_requests.labels(name).observe(len(active))
        keep = []
        for job in active:
            if not job.state.done:
                keep.append(job)
                continue
            try:
                plan = job.state.result()
            except Exception as exc:
                log.exception("reading a plan's result failed")
                settle(job.ticket.future, error=InternalError(f"reading the plan failed: {exc}"))
                continue
            self.metrics.plan_iterations.labels(name).observe(plan.iterations)
            timings = Timings(
                queue_s=job.admitted_at - job.inp.received_at, encode_s=job.encode_s,
                compute_s=plan.wall_time_s, total_s=now - job.inp.received_at,
            )
            self._plan_seconds_ewma = 0.8 * self._plan_seconds_ewma + 0.2 * (now - job.admitted_at)
            settle(job.ticket.future, PlanOutput(model=name, plan=plan, timings=timings))
        self._active[name] = keep

    def _run_job(self, job: Job) -> None:
        if job.ticket.future.done():
            return
        try:
            result = job.run(time.perf_counter())
        except ServiceError as exc:
            settle(job.ticket.future, error=exc)
        except Exception as exc:
            log.exception("%s failed", job.ticket.operation)
            settle(job.ticket.future, error=InternalError(f"{job.ticket.operation} failed: {type(exc).__name__}: {exc}"))
        else:
            settle(job.ticket.future, result)

    # --- bookkeeping -------------------------------------------------------------------------------
    def _gauges_locked(self) -> None:
        self.metrics.queue_depth.labels("plan").set(len(self._queue))
        self.metrics.queue_depth.labels("job").set(len(self._jobs))
        for name, active in self._active.items():
            self.metrics.active_plans.labels(name).set(len(active))

    def _retry_after_s(self) -> float:
        """About when a queued place frees up: one plan's recent duration, at least a second."""
        return max(1.0, math.ceil(self._plan_seconds_ewma))

    def _fail_everything(self, error: ServiceError) -> None:
        with self._cond:
            for job in list(self._queue) + [j for a in self._active.values() for j in a]:
                settle(job.ticket.future, error=error)
            for job in self._jobs:
                settle(job.ticket.future, error=error)
            self._queue.clear()
            self._jobs.clear()
            for name in self._active:
                self._active[name] = []
            self._gauges_locked()
            self._cond.notify_all()

