"""What the transports hand the engine and get back: requests, answers and model descriptions,
free of any wire format, and the defaults of every setting a request may leave out."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from server.codec import Observation
from wmvae.planning import DEFAULT_PLANNER as _DEFAULT_PLANNER
from wmvae.planning import PLANNERS, Plan, PlanProblem, option_fields
from wmvae.world_model import WorldModel

# Defaults of the CEM settings a request leaves out: DINO-WM's CEM, as PlanProblem's.
_PROBLEM_DEFAULTS = {f.name: f.default for f in dataclasses.fields(PlanProblem)}
DEFAULT_HORIZON: int = _PROBLEM_DEFAULTS["horizon"]
DEFAULT_SAMPLES: int = _PROBLEM_DEFAULTS["samples"]
DEFAULT_TOPK: int = _PROBLEM_DEFAULTS["topk"]
DEFAULT_ITERATIONS: int = _PROBLEM_DEFAULTS["iterations"]
DEFAULT_NOVELTY_WEIGHT: float = _PROBLEM_DEFAULTS["novelty_weight"]
DEFAULT_SEED: int = _PROBLEM_DEFAULTS["seed"]
MAX_SEED = 2**63 - 1
DEFAULT_PLANNER: str = _DEFAULT_PLANNER
PLANNER_CHOICES = ", ".join(f"{name} ({spec.summary})" for name, spec in PLANNERS.items())
PLANNER_OPTIONS_DOC = "; ".join(
    f"{name}: " + (", ".join(f"{k} (default {v:g})" for k, v in option_fields(name).items()) or "none")
    for name in PLANNERS
)


@dataclass
class PlanInput:
    """A plan request, decoded; None fields take the defaults."""

    model: str | None
    start: Observation
    goal: Observation
    horizon: int | None = None
    samples: int | None = None
    topk: int | None = None
    iterations: int | None = None
    novelty_weight: float | None = None
    seed: int | None = None
    warm_start: np.ndarray | None = None
    """(T', A) initial mean in scene units."""
    warm_elites: np.ndarray | None = None
    """(E, T', A) scene units: trajectories that join the first iteration's candidates (iCEM's
    elite memory across MPC steps: the previous answer's ``elites``, shifted)."""
    planner: str | None = None
    """A name of :data:`wmvae.planning.PLANNERS` (None: 'cem')."""
    planner_options: Mapping[str, Any] | None = None
    """That planner's own settings by name (None: its defaults)."""
    novelty_scale: str | None = None
    """How ``novelty_weight`` is read: one of :data:`wmvae.planning.NOVELTY_SCALES` (None: 'raw')."""
    deadline_s: float | None = None
    received_at: float = field(default_factory=time.perf_counter)
    """perf_counter() when the request arrived (timings and deadlines count from here)."""


PLAN_SCALAR_FIELDS: tuple[str, ...] = tuple(
    f.name for f in dataclasses.fields(PlanInput) if f.name not in ("model", "start", "goal", "warm_start", "warm_elites", "planner_options", "received_at")
)
"""The plan options that are one number or name: each transport copies them by these names (the
JSON schema's fields and the proto's are named alike; a test holds them to it), so a new option
needs no line in either."""


@dataclass
class RolloutInput:
    """A rollout request, decoded."""

    model: str | None
    start: Observation
    actions: np.ndarray
    """(T, A) in scene units."""
    return_latents: bool = False
    return_frames: bool = False
    deadline_s: float | None = None
    received_at: float = field(default_factory=time.perf_counter)


@dataclass
class NoveltyInput:
    """A novelty request, decoded: latents (B, N, D) or (N, D), or a list of image observations."""

    model: str | None
    latents: np.ndarray | None = None
    images: list[Observation] | None = None
    deadline_s: float | None = None
    received_at: float = field(default_factory=time.perf_counter)


@dataclass
class EncodeInput:
    """An encode request, decoded: the image observations to encode."""

    model: str | None
    images: list[Observation] | None = None
    deadline_s: float | None = None
    received_at: float = field(default_factory=time.perf_counter)


@dataclass
class Timings:
    """Where a request's time went, in seconds (see the ``Timings`` proto message)."""

    queue_s: float = 0.0
    encode_s: float = 0.0
    compute_s: float = 0.0
    total_s: float = 0.0


@dataclass
class PlanOutput:
    model: str
    plan: Plan
    timings: Timings


@dataclass
class RolloutOutput:
    model: str
    novelty: np.ndarray
    """(T,)"""
    latents: np.ndarray | None
    """(T, N, D) when asked for."""
    frames: list[bytes] | None
    """T PNG images when asked for."""
    timings: Timings


@dataclass
class NoveltyOutput:
    model: str
    scores: np.ndarray
    """(B,)"""
    timings: Timings


@dataclass
class EncodeOutput:
    model: str
    latents: np.ndarray
    """(B, N, D) normalised latents."""
    timings: Timings


@dataclass(frozen=True)
class ModelInfo:
    """What a served model is (see the ``ModelInfo`` proto message)."""

    name: str
    encoder: str
    encoder_weights_source: str
    encoder_weights_sha256: str
    encoder_random_init: bool
    image_size: int
    latent_shape: tuple[int, int]
    action_dim: int
    step_action_dim: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    history: int
    frameskip: int
    novelty_train_mean: float
    training_data_sha256: str
    novelty_source: str
    dropout_samples: int
    dropout_train_mean: float


def model_info(name: str, model: WorldModel) -> ModelInfo:
    """The description of served model ``name`` that /v1/models and the gRPC Models call give."""
    cfg = model.config
    source = cfg.encoder_weights_source or str(getattr(model.encoder, "weights_source", ""))
    return ModelInfo(
        name=name, encoder=str(getattr(model.encoder, "readout_name", cfg.encoder.name)), encoder_weights_source=source,
        encoder_weights_sha256=cfg.encoder_weights_sha256, encoder_random_init=model.encoder_random_init,
        image_size=int(cfg.encoder.image_size), latent_shape=tuple(int(v) for v in model.latent_shape),
        action_dim=int(cfg.action_dim), step_action_dim=int(cfg.step_action_dim),
        action_low=tuple(float(v) for v in model.action_low), action_high=tuple(float(v) for v in model.action_high),
        history=int(cfg.history), frameskip=int(cfg.frameskip), novelty_train_mean=float(cfg.novelty_train_mean),
        training_data_sha256=str(cfg.data_sha256 or ""),
        novelty_source=str(model.novelty_source), dropout_samples=int(model.dropout_samples),
        dropout_train_mean=float(cfg.dropout_train_mean),
    )
