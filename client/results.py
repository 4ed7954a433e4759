"""The named results the client returns: numpy arrays and plain numbers, no torch.

Actions are in scene units (metres): ``(T, 4)`` float32, one row
``(x_start, y_start, x_end, y_end)`` per environment action.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


__all__ = ["Timings", "PlanResult", "RolloutResult", "NoveltyResult", "EncodeResult", "ModelInfo", "HealthStatus"]
"""What ``import client`` exports of this module: every answer type."""

@dataclass
class Timings:
    """Where the time of one request went, in seconds.

    ``server`` holds the server's own breakdown (queue wait, encoding, CEM, decode, ...;
    the keys are the server's); ``server_total_s`` is the server's time from receiving the
    request to answering it; ``round_trip_s`` is measured by the client around the call that
    succeeded; ``transport_s`` is the difference (serialisation, network, HTTP/gRPC
    framing). ``retry_wait_s`` is what the client slept in backoff before that call.
    """

    round_trip_s: float = 0.0
    server_total_s: float = 0.0
    retry_wait_s: float = 0.0
    attempts: int = 1
    server: dict[str, float] = field(default_factory=dict)

    @property
    def transport_s(self) -> float:
        return max(0.0, self.round_trip_s - self.server_total_s)

    def to_dict(self) -> dict[str, Any]:
        return {
            "round_trip_s": self.round_trip_s,
            "server_total_s": self.server_total_s,
            "transport_s": self.transport_s,
            "retry_wait_s": self.retry_wait_s,
            "attempts": self.attempts,
            "server": dict(self.server),
        }


@dataclass
class PlanResult:
    """The answer to ``plan``: the lowest-cost trajectory the CEM found (eq. 4)."""

    actions: np.ndarray
    """(T, 4) float32, scene units."""
    total_cost: float
    """L = L_g + w * sum_t L_r(z_t) of ``actions``."""
    goal_cost: float
    """L_g = MSE(z_T, z_goal)."""
    novelty: np.ndarray
    """(T,) float32: L_r of each predicted latent of ``actions``."""
    iterations: int
    """CEM iterations the server ran."""
    timings: Timings
    model: str = ""
    """The model (scene) that planned."""
    stop_reason: str = ""
    novelty_cost: float = 0.0
    """w * sum_t L_r as the server computed it (0 when w = 0)."""
    elites: np.ndarray | None = None
    """(K', T, 4) float32 scene units, lowest cost first: the elites the planner keeps (icem; gd with keep_elites),
    to send back past the executed actions as the next plan's ``warm_elites``; None otherwise."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Fields of the answer this client does not model (kept for the record)."""


@dataclass
class RolloutResult:
    """The answer to ``rollout``: what the model predicts for given actions."""

    latents: np.ndarray | None
    """(T, N, D) float32 predicted latents, or None when not requested."""
    novelty: np.ndarray
    """(T,) float32 L_r of each predicted latent."""
    images: np.ndarray | None
    """(T, S, S, 3) uint8 decoded predictions, or None when ``decode`` was off."""
    timings: Timings
    model: str = ""


@dataclass
class NoveltyResult:
    """The answer to ``novelty``: L_r of each latent (or encoded image)."""

    scores: np.ndarray
    """(B,) float32."""
    timings: Timings
    model: str = ""
    train_mean: float | None = None
    """The model's mean score on its training latents, where the server reports it."""


@dataclass
class EncodeResult:
    """The answer to ``encode``: the latent of each image, as ``plan``, ``rollout`` and ``novelty`` take them."""

    latents: np.ndarray
    """(B, N, D) float32."""
    timings: Timings
    model: str = ""


@dataclass
class ModelInfo:
    """One model the server has loaded (``models``)."""

    name: str
    """The name requests use to pick it (the scene name for the paper's models)."""
    scene: str
    encoder: str = ""
    """Encoder architecture, e.g. ``dinov2_vits14``."""
    encoder_weights: str = ""
    """Where the encoder weights came from: a file, the hub cache, or ``random(seed=S)``."""
    encoder_weights_sha256: str = ""
    random_init_encoder: bool = False
    """True when the encoder is a seeded random initialisation, not official weights."""
    image_size: int = 0
    latent_shape: tuple[int, ...] = ()
    history: int = 1
    action_dim: int = 4
    action_low: np.ndarray | None = None
    action_high: np.ndarray | None = None
    checkpoint: str = ""
    training_data_sha256: str = ""
    """sha256 of the data set the model's last training run read ("" when the server does not say)."""
    novelty_source: str = "vae"
    """What a planned step's novelty is: 'vae' (eq. 3) or 'dropout' (the predictor's dropout disagreement)."""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def encoder_label(self) -> str:
        """A short text for tables and plot titles: names a random-init encoder as such."""
        arch = self.encoder or "encoder"
        if self.random_init_encoder:
            return f"{arch} RANDOM-INIT ({self.encoder_weights or 'random'})"
        return f"{arch} ({self.encoder_weights or 'weights unknown'})"


@dataclass
class HealthStatus:
    """``health``: is the server alive, and ready to plan."""

    live: bool
    ready: bool
    detail: dict[str, Any] = field(default_factory=dict)
