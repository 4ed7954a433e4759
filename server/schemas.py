"""Pydantic models of the HTTP API's JSON bodies, and their conversion to and from the engine's types.

Field names and meanings are those of ``protos/wmvae/v1/planner.proto``. Differences of the
JSON encoding: bytes (images, tensor data) are standard base64 strings; action matrices are
nested lists ``[[...], ...]`` of shape (T, A); unbounded action bounds are ``null``.
Range checks live in the engine, so that both transports give the same messages; the models
here check types and reject unknown fields.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from server import requests as req
from protos.codec import b64encode, encode_tensor
from server.codec import Observation, WireTensor, b64decode, decode_observation, decode_tensor
from server.errors import InvalidArgument


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class Tensor(_Strict):
    """A float32 tensor: ``data`` is base64 of prod(shape) little-endian float32 values in C order."""

    data: str = Field(description="base64 of the little-endian float32 values, C order")
    shape: list[int] = Field(description="sizes of the dimensions, e.g. [N, D]")
    dtype: str = Field("float32", description="'float32' (the only dtype accepted)")

    def wire(self, field: str) -> WireTensor:
        return WireTensor(b64decode(self.data, f"{field}.data"), self.shape, self.dtype)

    def array(self, field: str) -> np.ndarray:
        return decode_tensor(b64decode(self.data, f"{field}.data"), self.shape, field, self.dtype)

    @classmethod
    def of(cls, array: np.ndarray) -> "Tensor":
        data, shape = encode_tensor(array)
        return cls(data=b64encode(data), shape=shape)


class Timings(BaseModel):
    """Where the request's time went, in seconds."""

    queue_s: float = Field(description="waiting in the engine's queue")
    encode_s: float = Field(description="encoding the request's images (0 for latents)")
    compute_s: float = Field(description="the model work: CEM iterations, rollout or scoring")
    total_s: float = Field(description="from arrival to answer")

    @classmethod
    def of(cls, t: req.Timings, received_at: float) -> "Timings":
        return cls(queue_s=t.queue_s, encode_s=t.encode_s, compute_s=t.compute_s, total_s=time.perf_counter() - received_at)


def _image(text: str | None, field: str) -> bytes | None:
    return None if text is None else b64decode(text, field)


class PlanRequest(_Strict):
    """Plan actions from a start to a goal observation (CEM with the eq. 4 cost)."""

    model: str | None = Field(None, description="served model (its scene); may be left out when one model is served")
    start_image: str | None = Field(None, description="base64 PNG/JPEG of the current observation")
    start_latent: Tensor | None = Field(None, description="or its latent (N, D) / history (H, N, D)")
    goal_image: str | None = Field(None, description="base64 PNG/JPEG of the goal")
    goal_latent: Tensor | None = Field(None, description="or its latent (N, D)")
    horizon: int | None = Field(None, description=f"T, model steps planned (default {req.DEFAULT_HORIZON})")
    samples: int | None = Field(None, description=f"trajectories per CEM iteration (default {req.DEFAULT_SAMPLES})")
    topk: int | None = Field(None, description=f"elites, <= samples (default {req.DEFAULT_TOPK})")
    iterations: int | None = Field(None, description=f"CEM iterations (default {req.DEFAULT_ITERATIONS})")
    novelty_weight: float | None = Field(None, description=f"w of eq. 4, finite and >= 0 (default {req.DEFAULT_NOVELTY_WEIGHT:g})")
    seed: int | None = Field(None, description=f"seed of the sampler (default {req.DEFAULT_SEED})")
    warm_start: list[list[float]] | None = Field(None, description="(T', A) initial mean in scene units")
    warm_elites: list[list[list[float]]] | None = Field(
        None, description="(E, T', A) trajectories in scene units that join the first iteration's candidates, at most "
        "samples - 1: iCEM's elite memory across MPC steps (the previous answer's elites past the executed actions)",
    )
    planner: str | None = Field(None, description=f"planner: {req.PLANNER_CHOICES} (default {req.DEFAULT_PLANNER})")
    planner_options: dict[str, float] | None = Field(
        None, description=f"the planner's own settings by name (default: its defaults): {req.PLANNER_OPTIONS_DOC}"
    )
    novelty_scale: str | None = Field(
        None, description="how novelty_weight is read: raw (default, eq. 4), train_mean (in units of the model's mean "
        "training novelty) or calibrated (w x the start's goal cost per step of typical novelty: one w for every scene)",
    )
    deadline_s: float | None = Field(None, description="seconds the caller will wait")

    def to_input(self, received_at: float) -> req.PlanInput:
        """Decode base64 and tensors (call off the event loop: large bodies take a while)."""
        start = decode_observation(
            "start", _image(self.start_image, "start_image"), self.start_latent and self.start_latent.wire("start_latent")
        )
        goal = decode_observation(
            "goal", _image(self.goal_image, "goal_image"), self.goal_latent and self.goal_latent.wire("goal_latent")
        )
        return req.PlanInput(
            model=self.model, start=start, goal=goal, warm_start=_matrix(self.warm_start, "warm_start"),
            warm_elites=_stack(self.warm_elites, "warm_elites"), planner_options=self.planner_options, received_at=received_at,
            **{name: getattr(self, name) for name in req.PLAN_SCALAR_FIELDS},
        )


class PlanResponse(BaseModel):
    """The plan: actions in scene units and the costs of eq. 4."""

    model: str
    actions: list[list[float]] = Field(description="(T, A) planned actions in scene units")
    total_cost: float = Field(description="goal_cost + novelty_cost")
    goal_cost: float = Field(description="MSE(z_T, z_goal)")
    novelty_cost: float = Field(description="w * sum_t L_r(z_t)")
    novelty: list[float] = Field(description="(T,) novelty L_r of each predicted latent, by the model's novelty_source")
    iterations: int = Field(description="CEM iterations run")
    stop_reason: str
    seed: int
    elites: list[list[list[float]]] | None = Field(
        None, description="(K', T, A) scene units, lowest cost first: the elites the planner keeps (icem; gd with keep_elites), to send back "
        "shifted as the next plan's warm_elites; absent for planners that keep none",
    )
    timings: Timings

    @classmethod
    def of(cls, out: req.PlanOutput, received_at: float) -> "PlanResponse":
        p = out.plan
        return cls(
            model=out.model, actions=p.actions.tolist(), total_cost=p.total_cost, goal_cost=p.goal_cost,
            novelty_cost=p.novelty_cost, novelty=p.novelty.tolist(), iterations=p.iterations,
            stop_reason=p.stop_reason, seed=p.seed, elites=None if p.elites is None else p.elites.tolist(),
            timings=Timings.of(out.timings, received_at),
        )


class RolloutRequest(_Strict):
    """Predict the latents of an action sequence and score their novelty."""

    model: str | None = None
    start_image: str | None = Field(None, description="base64 PNG/JPEG of the start observation")
    start_latent: Tensor | None = Field(None, description="or its latent (N, D) / history (H, N, D)")
    actions: list[list[float]] = Field(description="(T, A) actions in scene units")
    return_latents: bool = Field(False, description="return the predicted latents (T, N, D)")
    return_frames: bool = Field(False, description="return one decoded PNG per step")
    deadline_s: float | None = None

    def to_input(self, received_at: float) -> req.RolloutInput:
        start = decode_observation(
            "start", _image(self.start_image, "start_image"), self.start_latent and self.start_latent.wire("start_latent")
        )
        return req.RolloutInput(
            model=self.model, start=start, actions=_matrix(self.actions, "actions"), return_latents=self.return_latents,
            return_frames=self.return_frames, deadline_s=self.deadline_s, received_at=received_at,
        )


class RolloutResponse(BaseModel):
    model: str
    novelty: list[float] = Field(description="(T,) novelty of each predicted latent, by the model's novelty_source")
    latents: Tensor | None = Field(None, description="(T, N, D) when return_latents was set")
    frames: list[str] | None = Field(None, description="T base64 PNGs when return_frames was set")
    timings: Timings

    @classmethod
    def of(cls, out: req.RolloutOutput, received_at: float) -> "RolloutResponse":
        return cls(
            model=out.model, novelty=out.novelty.tolist(),
            latents=Tensor.of(out.latents) if out.latents is not None else None,
            frames=[b64encode(f) for f in out.frames] if out.frames is not None else None,
            timings=Timings.of(out.timings, received_at),
        )


class NoveltyRequest(_Strict):
    """Novelty score of each latent or image (exactly one of the two)."""

    model: str | None = None
    latents: Tensor | None = Field(None, description="(B, N, D) or (N, D)")
    images: list[str] | None = Field(None, description="base64 PNG/JPEG images, each encoded first")
    deadline_s: float | None = None

    def to_input(self, received_at: float) -> req.NoveltyInput:
        latents = self.latents.array("latents") if self.latents is not None else None
        images = None
        if self.images is not None:
            images = [Observation(f"images[{i}]", image_bytes=b64decode(s, f"images[{i}]")) for i, s in enumerate(self.images)]
        return req.NoveltyInput(model=self.model, latents=latents, images=images, deadline_s=self.deadline_s, received_at=received_at)


class NoveltyResponse(BaseModel):
    model: str
    scores: list[float] = Field(description="one novelty score L_r per latent or image: the VAE's (eq. 3), whatever "
                                "the model's novelty_source, since the dropout disagreement needs actions")
    timings: Timings

    @classmethod
    def of(cls, out: req.NoveltyOutput, received_at: float) -> "NoveltyResponse":
        return cls(model=out.model, scores=out.scores.tolist(), timings=Timings.of(out.timings, received_at))


class EncodeRequest(_Strict):
    """The latent of each image, from the model's frozen encoder.

    The latents come back normalised, as /v1/novelty, /v1/plan and /v1/rollout take them."""

    model: str | None = None
    images: list[str] = Field(description="base64 PNG/JPEG images")
    deadline_s: float | None = None

    def to_input(self, received_at: float) -> req.EncodeInput:
        images = [Observation(f"images[{i}]", image_bytes=b64decode(s, f"images[{i}]")) for i, s in enumerate(self.images)]
        return req.EncodeInput(model=self.model, images=images, deadline_s=self.deadline_s, received_at=received_at)


class EncodeResponse(BaseModel):
    model: str
    latents: Tensor = Field(description="(B, N, D) normalised latents, one per image")
    timings: Timings

    @classmethod
    def of(cls, out: req.EncodeOutput, received_at: float) -> "EncodeResponse":
        return cls(model=out.model, latents=Tensor.of(out.latents), timings=Timings.of(out.timings, received_at))


JOB_ENDPOINTS: dict[str, tuple[type[BaseModel], type[BaseModel]]] = {
    "rollout": (RolloutRequest, RolloutResponse),
    "novelty": (NoveltyRequest, NoveltyResponse),
    "encode": (EncodeRequest, EncodeResponse),
}
"""The request and answer bodies of each job endpoint of :data:`server.jobs.JOBS`: the HTTP app
serves ``POST /v1/<name>`` for each, its summary the request's docstring. The request has
``to_input(received_at)``, the answer ``of(output, received_at)``."""


class ModelInfo(BaseModel):
    """A served model."""

    name: str = Field(description="the name requests use: the scene the model was trained on")
    encoder: str
    encoder_weights_source: str
    encoder_weights_sha256: str
    encoder_random_init: bool = Field(description="True: a seeded random-init encoder, NOT a pretrained DINOv2")
    image_size: int
    latent_shape: list[int] = Field(description="(N, D)")
    action_dim: int
    step_action_dim: int = Field(description="A = frameskip * action_dim")
    action_low: list[float | None] = Field(description="bounds of one environment action; null: unbounded")
    action_high: list[float | None]
    history: int
    frameskip: int
    novelty_train_mean: float
    training_data_sha256: str = Field(description="sha256 of the data set of the model's last training run (empty: not recorded)")
    novelty_source: str = Field(description="what a planned step's novelty is: 'vae' (the VAE's reconstruction error, "
                                "eq. 3) or 'dropout' (the disagreement of dropout_samples rollouts with dropout on)")
    dropout_samples: int = Field(description="rollouts per dropout disagreement score (0 with the 'vae' source)")
    dropout_train_mean: float = Field(description="the dropout source's typical training score, its unit for "
                                      "novelty_scale train_mean / calibrated (0: not measured)")

    @classmethod
    def of(cls, info: req.ModelInfo) -> "ModelInfo":
        def bound(values: tuple[float, ...]) -> list[float | None]:
            return [v if math.isfinite(v) else None for v in values]

        fields = dataclasses.asdict(info)
        return cls(**{**fields, "action_low": bound(info.action_low), "action_high": bound(info.action_high)})


class ServerLimits(BaseModel):
    max_horizon: int
    max_samples: int
    max_iterations: int
    max_batch_samples: int
    max_rollout_steps: int
    max_novelty_items: int
    max_image_side: int
    max_image_pixels: int
    max_body_bytes: int
    max_deadline_s: float


class ModelsResponse(BaseModel):
    models: list[ModelInfo]
    limits: ServerLimits


class ErrorDetail(BaseModel):
    code: str = Field(description="gRPC status name: INVALID_ARGUMENT, RESOURCE_EXHAUSTED, ...")
    message: str
    field: str | None = Field(None, description="the request field at fault")
    retry_after_s: float | None = Field(None, description="for RESOURCE_EXHAUSTED / UNAVAILABLE: when to retry")


class ErrorResponse(BaseModel):
    """The body of every non-2xx answer."""

    error: ErrorDetail


class Status(BaseModel):
    status: str


def _stack(matrices: list[list[list[float]]] | None, field: str) -> np.ndarray | None:
    """Nested lists (E, T, A) -> a float32 array (the engine checks E, T, A and finiteness)."""
    if matrices is None:
        return None
    arrays = [_matrix(m, f"{field}[{i}]") for i, m in enumerate(matrices)]
    if len({a.shape for a in arrays}) > 1:
        raise InvalidArgument(field, "must be an (E, T, A) stack: every matrix of the same shape")
    return np.stack(arrays) if arrays else np.zeros((0, 0, 0), dtype=np.float32)


def _matrix(rows: list[list[float]] | None, field: str) -> np.ndarray | None:
    """Nested lists (T, A) -> a float32 array (the engine checks T, A and finiteness)."""
    if rows is None:
        return None
    if len({len(r) for r in rows}) > 1:
        raise InvalidArgument(field, "must be a (T, A) matrix: every row of the same length")
    return np.asarray(rows, dtype=np.float32).reshape(len(rows), len(rows[0]) if rows else 0)
