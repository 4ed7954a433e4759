"""Request validation: the checks a request passes before the engine queues it, each failure
an :class:`server.errors.InvalidArgument` naming the field, and image preprocessing.

The planner's own rules (top-k against samples, the planner's options) are the core's
(:class:`wmvae.planning.PlanProblem`, :func:`wmvae.planning.parse_options`); here they are
checked early, against the server's limits, and relabelled with the request's field names.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from server.codec import Observation, check_matrix, check_stack, decode_image
from server.errors import InvalidArgument
from server.requests import (
    DEFAULT_HORIZON,
    DEFAULT_ITERATIONS,
    DEFAULT_NOVELTY_WEIGHT,
    DEFAULT_PLANNER,
    DEFAULT_SAMPLES,
    DEFAULT_SEED,
    DEFAULT_TOPK,
    MAX_SEED,
    PlanInput,
)
from server.settings import EngineSettings, Limits
from wmvae.planning import NOVELTY_SCALES, parse_options, planner_spec, widest_step
from wmvae.planning.problem import check_novelty_scale, novelty_unit
from wmvae.planning.sampling import OptionError
from wmvae.world_model import WorldModel


def deadline_at(received_at: float, deadline_s: float | None, limits: Limits) -> float:
    """perf_counter() time by which a request must be answered (inf without a deadline)."""
    if deadline_s is None:
        return math.inf
    limit = limits.max_deadline_s
    if not (math.isfinite(deadline_s) and 0 < deadline_s <= limit):
        raise InvalidArgument("deadline_s", f"must be in (0, {limit:g}] seconds, got {deadline_s!r}")
    return received_at + deadline_s


def checked_plan(name: str, model: WorldModel, inp: PlanInput, settings: EngineSettings) -> PlanInput:
    """``inp`` with every default filled in and every field checked against ``model`` and the limits."""
    lim = settings.limits
    max_samples = min(lim.max_samples, settings.max_batch_samples)
    horizon = int_in("horizon", inp.horizon, DEFAULT_HORIZON, 1, lim.max_horizon)
    samples = int_in("samples", inp.samples, DEFAULT_SAMPLES, 1, max_samples)
    topk = int_in("topk", inp.topk, min(DEFAULT_TOPK, samples), 1, samples)
    iterations = int_in("iterations", inp.iterations, DEFAULT_ITERATIONS, 1, lim.max_iterations)
    seed = int_in("seed", inp.seed, DEFAULT_SEED, 0, MAX_SEED)
    w = DEFAULT_NOVELTY_WEIGHT if inp.novelty_weight is None else inp.novelty_weight
    if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w < 0:
        raise InvalidArgument("novelty_weight", f"must be a finite number >= 0, got {inp.novelty_weight!r}")
    novelty_scale = inp.novelty_scale or NOVELTY_SCALES[0]
    try:
        check_novelty_scale(novelty_scale, float(w), novelty_unit(model)[1], model.novelty_source)
    except ValueError as exc:
        raise InvalidArgument("novelty_scale", str(exc)) from None
    planner = inp.planner or DEFAULT_PLANNER
    try:
        planner_spec(planner)
    except ValueError as exc:
        raise InvalidArgument("planner", str(exc)) from None
    try:
        options = parse_options(planner, inp.planner_options, samples)
    except OptionError as exc:
        raise InvalidArgument(f"planner_options.{exc.option}", f"planner_{exc}") from None
    except ValueError as exc:
        raise InvalidArgument("planner_options", f"planner_{exc}") from None
    parameters = horizon * model.step_action_dim
    if widest_step(samples, options, parameters) > max_samples:
        seeds = int(getattr(options, "seed_samples", 0) or 0)
        if seeds > max_samples:
            raise InvalidArgument("planner_options.seed_samples", f"must be at most {max_samples} (the samples limit), got {seeds}")
        # An lm plan's first iteration rolls out every restart with its T * A perturbed copies.
        raise InvalidArgument("samples", f"must be at most {max_samples // (1 + parameters)} for planner {planner!r} at horizon {horizon} "
                                         f"(each restart rolls out 1 + horizon x {model.step_action_dim} sequences a step, within the "
                                         f"samples limit {max_samples}), got {samples}")
    start = check_start(model, inp.start, lim)
    goal = check_goal(model, inp.goal, lim)
    warm = None
    if inp.warm_start is not None:
        warm = check_matrix(inp.warm_start, "warm_start", model.step_action_dim, lim.max_horizon)
    elites = None
    if inp.warm_elites is not None:
        if samples < 2:
            raise InvalidArgument("warm_elites", "needs samples >= 2 (sample 0 is the mean)")
        elites = check_stack(inp.warm_elites, "warm_elites", model.step_action_dim, lim.max_horizon, samples - 1)
    return PlanInput(
        model=name, start=start, goal=goal, horizon=horizon, samples=samples, topk=topk, iterations=iterations,
        novelty_weight=float(w), seed=seed, warm_start=warm, warm_elites=elites, planner=planner, planner_options=options,
        novelty_scale=novelty_scale, deadline_s=inp.deadline_s, received_at=inp.received_at,
    )


def check_start(model: WorldModel, obs: Observation, limits: Limits) -> Observation:
    """A start observation: an image, or a latent (N, D) / (H, N, D) of this model."""
    if obs.latent is None:
        return prepare_image(model, obs, limits)
    n, d = model.latent_shape
    h = model.history
    shape = tuple(obs.latent.shape)
    if shape == (n, d):
        return obs
    if shape != (h, n, d):
        allowed = f"(N, D) = {[n, d]}" + (f" or (H, N, D) = {[h, n, d]}" if h > 1 else "")
        raise InvalidArgument(f"{obs.field}.shape", f"must be {allowed} for this model, got {list(shape)}")
    return obs


def check_goal(model: WorldModel, obs: Observation, limits: Limits) -> Observation:
    """A goal observation: an image, or a latent (N, D) of this model."""
    if obs.latent is None:
        return prepare_image(model, obs, limits)
    n, d = model.latent_shape
    if tuple(obs.latent.shape) != (n, d):
        raise InvalidArgument(f"{obs.field}.shape", f"must be (N, D) = {[n, d]} for this model, got {list(obs.latent.shape)}")
    return obs


def prepare_image(model: WorldModel, obs: Observation, limits: Limits) -> Observation:
    """Decode an image observation (header checked first) and resize it to the encoder's input."""
    if obs.pixels is not None:
        return obs
    if obs.image is not None:
        image = obs.image
    elif obs.image_bytes is not None:
        image = decode_image(obs.image_bytes, obs.field, limits, int(model.config.encoder.image_size))
    else:
        raise InvalidArgument(obs.field, "must be an image or a latent")
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8 or 0 in image.shape:
        raise InvalidArgument(obs.field, f"must be a uint8 RGB image (H, W, 3), got {image.dtype} {list(image.shape)}")
    with torch.no_grad():
        # The encoder's own preprocessing (crop, antialiased resize, normalisation): the same
        # numbers as model.encode(image), computed on the caller's thread, not the worker's.
        pixels = model.preprocess(image[None])[0]
    return Observation(obs.field, pixels=pixels)


def int_or_none(value: Any, default: int) -> int | None:
    """An int request value (``default`` when None), or None when it is not a plain int >= 1."""
    if value is None:
        return default
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        return None
    return int(value)


def int_in(field_name: str, value: int | None, default: int, low: int, high: int) -> int:
    """``value`` (``default`` when None) as an int in [low, high]; InvalidArgument otherwise."""
    if value is None:
        value = default
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InvalidArgument(field_name, f"must be an integer, got {value!r}")
    if not low <= value <= high:
        raise InvalidArgument(field_name, f"must be in [{low}, {high}], got {value}")
    return int(value)
