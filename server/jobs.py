"""The model work of the engine's requests, apart from the queue: checks, encoding, starting
plans, rollouts and novelty scores.

The ``check_*`` functions run on the submitting transport's thread, before a request queues
(field checks, the memory estimate, image decoding); everything else runs on the engine's
worker thread, the only thread that calls a world model.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import torch

from protos.codec import encode_png
from server import validation
from server.budget import Estimate, MemoryEstimator
from server.codec import Observation, check_count, check_matrix
from server.errors import InternalError, InvalidArgument
from server.metrics import Metrics
from server.requests import EncodeInput, EncodeOutput, NoveltyInput, NoveltyOutput, PlanInput, RolloutInput, RolloutOutput, Timings
from server.settings import EngineSettings, Limits
from server.tickets import PlanJob, settle
from wmvae.planning import PlanProblem, planner_spec, widest_step
from wmvae.planning.protocol import Planner
from wmvae.world_model import WorldModel

log = logging.getLogger(__name__)


# --- encoding and plan problems ------------------------------------------------------------------
def encode_observations(name: str, model: WorldModel, metrics: Metrics, observations: list[Observation]) -> list[torch.Tensor]:
    """Latents of ``observations`` in order; all their images go through the encoder in one batch."""
    out: list[torch.Tensor | None] = [None] * len(observations)
    images = [i for i, obs in enumerate(observations) if obs.latent is None]
    for i, obs in enumerate(observations):
        if obs.latent is not None:
            out[i] = torch.from_numpy(np.ascontiguousarray(obs.latent)).to(model.device)
    if images:
        metrics.encode_images.labels(name).observe(len(images))
        z = model.encode_normalized(torch.stack([observations[i].pixels for i in images]))  # (B, N, D)
        for i, zi in zip(images, z):
            out[i] = zi
    return out  # type: ignore[return-value]


def history(model: WorldModel, z: torch.Tensor) -> torch.Tensor:
    """(N, D) or (H, N, D) -> (H, N, D): one frame fills the whole history (as at a reset)."""
    if z.ndim == 2:
        z = z[None].expand(model.history, *z.shape).contiguous()
    return z


def plan_problem(model: WorldModel, inp: PlanInput, z_start: torch.Tensor, z_goal: torch.Tensor) -> PlanProblem:
    """The planner's problem for a checked plan request whose start and goal are encoded."""
    warm = None
    if inp.warm_start is not None:
        warm = model.normalize_actions(torch.from_numpy(inp.warm_start).to(model.device))
    elites = None
    if inp.warm_elites is not None:
        elites = model.normalize_actions(torch.from_numpy(inp.warm_elites).to(model.device))
    return PlanProblem(
        z_start=history(model, z_start), z_goal=z_goal, horizon=inp.horizon, samples=inp.samples,
        topk=inp.topk, iterations=inp.iterations, novelty_weight=inp.novelty_weight, seed=inp.seed,
        warm_start=warm, warm_elites=elites, planner=inp.planner, options=inp.planner_options, novelty_scale=inp.novelty_scale or "raw",
    )


# --- plans --------------------------------------------------------------------------------------
def check_plan(
    name: str, model: WorldModel, estimator: MemoryEstimator, budget: int, inp: PlanInput, settings: EngineSettings
) -> tuple[PlanInput, Estimate]:
    """A plan request with its defaults filled in and checked (:mod:`server.validation`), and the
    memory it needs, which must fit ``budget``."""
    checked = validation.checked_plan(name, model, inp, settings)
    horizon = checked.horizon
    samples = widest_step(checked.samples, checked.planner_options, horizon * model.step_action_dim)
    estimate = estimator.plan(samples, horizon)
    estimator.check(estimate, budget, "samples, horizon", f"a plan of {samples} samples x {horizon} steps")
    return checked, estimate


def start_plans(
    name: str, model: WorldModel, planners: dict[type, Planner], metrics: Metrics, plans: list[PlanJob], active: list[PlanJob]
) -> None:
    """Encode the images of ``plans`` (admitted, all of model ``name``) in one batch and start
    each on its planner, appending it to ``active``; a plan that cannot start is settled."""
    t0 = time.perf_counter()
    try:
        latents = encode_observations(name, model, metrics, [o for j in plans for o in (j.inp.start, j.inp.goal)])
    except Exception as exc:
        log.exception("encoding failed for model %s", name)
        for job in plans:
            settle(job.ticket.future, error=InternalError(f"encoding the images failed: {exc}"))
        return
    encode_s = time.perf_counter() - t0 if any(o.latent is None for j in plans for o in (j.inp.start, j.inp.goal)) else 0.0
    for i, job in enumerate(plans):
        z_start, z_goal = latents[2 * i], latents[2 * i + 1]
        job.encode_s = encode_s
        try:
            job.planner = planners[planner_spec(job.inp.planner).planner_class]
            job.state = job.planner.start(plan_problem(model, job.inp, z_start, z_goal))
        except ValueError as exc:  # validated before, so a mismatch with the planner's own checks
            settle(job.ticket.future, error=InvalidArgument("request", str(exc)))
            continue
        active.append(job)


# --- rollouts ------------------------------------------------------------------------------------
def check_rollout(
    model: WorldModel, estimator: MemoryEstimator, budget: int, inp: RolloutInput, limits: Limits
) -> tuple[Observation, np.ndarray]:
    """The start observation (decoded) and actions of a rollout request that fits ``budget``."""
    start = validation.check_start(model, inp.start, limits)
    actions = check_matrix(inp.actions, "actions", model.step_action_dim, limits.max_rollout_steps)
    steps = actions.shape[0]
    estimator.check(estimator.rollout(steps, inp.return_frames), budget, "actions, return_frames", f"a rollout of {steps} steps")
    return start, actions


def run_rollout(
    name: str, model: WorldModel, metrics: Metrics, checked: tuple[Observation, np.ndarray], inp: RolloutInput, left_queue: float
) -> RolloutOutput:
    start, actions = checked
    t0 = time.perf_counter()
    z0 = encode_observations(name, model, metrics, [start])[0]
    t1 = time.perf_counter()
    a = model.normalize_actions(torch.from_numpy(actions).to(model.device))
    z, novelty_t = model.rollout_with_novelty(history(model, z0)[None], a[None])  # (1, T, N, D), (1, T)
    novelty = novelty_t[0].float().cpu().numpy()
    frames = [encode_png(f) for f in model.decode(z[0]).cpu().numpy()] if inp.return_frames else None
    latents = z[0].float().cpu().numpy() if inp.return_latents else None
    done = time.perf_counter()
    timings = Timings(
        queue_s=left_queue - inp.received_at, encode_s=t1 - t0 if start.latent is None else 0.0,
        compute_s=done - t1, total_s=done - inp.received_at,
    )
    return RolloutOutput(model=name, novelty=novelty, latents=latents, frames=frames, timings=timings)


# --- novelty -------------------------------------------------------------------------------------
def check_novelty(
    model: WorldModel, estimator: MemoryEstimator, budget: int, inp: NoveltyInput, limits: Limits
) -> np.ndarray | list[Observation]:
    """What a novelty request scores: its latents (B, N, D), or its images decoded; within ``budget``."""
    limit = limits.max_novelty_items
    if (inp.latents is None) == (not inp.images):
        raise InvalidArgument("latents", "give exactly one of latents or images")
    if inp.latents is not None:
        z = inp.latents[None] if inp.latents.ndim == 2 else inp.latents
        if z.ndim != 3 or tuple(z.shape[1:]) != model.latent_shape or not 1 <= z.shape[0] <= limit:
            raise InvalidArgument(
                "latents", f"must be (B, N, D) = (B, {model.latent_shape[0]}, {model.latent_shape[1]}) with "
                f"1 <= B <= {limit}, or (N, D); got shape {list(inp.latents.shape)}"
            )
        payload: np.ndarray | list[Observation] = z
        estimate = estimator.novelty(z.shape[0], images=False)
    else:
        check_count("images", len(inp.images), limit)  # before any decoding
        estimate = estimator.novelty(len(inp.images), images=True)
    estimator.check(estimate, budget, "latents" if inp.latents is not None else "images", "the novelty request")
    if inp.images:
        payload = [validation.prepare_image(model, obs, limits) for obs in inp.images]
    return payload


def run_novelty(
    name: str, model: WorldModel, metrics: Metrics, payload: np.ndarray | list[Observation], inp: NoveltyInput, left_queue: float
) -> NoveltyOutput:
    t0 = time.perf_counter()
    if isinstance(payload, np.ndarray):
        z = torch.from_numpy(np.ascontiguousarray(payload)).to(model.device)
    else:
        z = torch.stack(encode_observations(name, model, metrics, payload))
    t1 = time.perf_counter()
    scores = model.novelty(z).float().cpu().numpy()
    done = time.perf_counter()
    timings = Timings(
        queue_s=left_queue - inp.received_at, encode_s=t1 - t0 if inp.images else 0.0,
        compute_s=done - t1, total_s=done - inp.received_at,
    )
    return NoveltyOutput(model=name, scores=scores, timings=timings)


# --- encoding -----------------------------------------------------------------------------------
def check_encode(model: WorldModel, estimator: MemoryEstimator, budget: int, inp: EncodeInput, limits: Limits) -> list[Observation]:
    """The images of an encode request, decoded and resized; as many as a novelty request may score."""
    if not inp.images:
        raise InvalidArgument("images", "give at least one image")
    check_count("images", len(inp.images), limits.max_novelty_items)  # before any decoding
    estimator.check(estimator.novelty(len(inp.images), images=True), budget, "images", "the encode request")
    return [validation.prepare_image(model, obs, limits) for obs in inp.images]


def run_encode(
    name: str, model: WorldModel, metrics: Metrics, images: list[Observation], inp: EncodeInput, left_queue: float
) -> EncodeOutput:
    t0 = time.perf_counter()
    latents = torch.stack(encode_observations(name, model, metrics, images)).float().cpu().numpy()
    done = time.perf_counter()
    timings = Timings(queue_s=left_queue - inp.received_at, encode_s=done - t0, compute_s=0.0, total_s=done - inp.received_at)
    return EncodeOutput(model=name, latents=latents, timings=timings)


# --- the endpoints that are one job --------------------------------------------------------------
@dataclass(frozen=True)
class JobKind:
    """The model work of an endpoint that is one job (not a plan, which the engine iterates).

    ``check(model, estimator, budget, inp, limits)`` runs on the submitting thread and returns
    what ``run(name, model, metrics, checked, inp, left_queue_at)`` needs on the worker thread.
    ``input_type`` is the request's dataclass in :mod:`server.requests`: the gRPC transport
    fills it from the request message by field name.
    """

    input_type: type
    check: Callable[[WorldModel, MemoryEstimator, int, Any, Limits], Any]
    run: Callable[[str, WorldModel, Metrics, Any, Any, float], Any]


JOBS: dict[str, JobKind] = {
    "rollout": JobKind(RolloutInput, check_rollout, run_rollout),
    "novelty": JobKind(NoveltyInput, check_novelty, run_novelty),
    "encode": JobKind(EncodeInput, check_encode, run_encode),
}
"""The job endpoints by operation name (the HTTP path ``/v1/<name>``, the gRPC method of the
capitalised name). A new one is its check and run here, one line in this table, its request
and answer types (:mod:`server.requests`, :mod:`server.schemas`) and the proto's method."""
