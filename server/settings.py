"""The server's settings: bounds on every request field, queue and batch sizes, network."""

from __future__ import annotations

from dataclasses import dataclass, field

MiB = 1024 * 1024
DECODE_BYTES_PER_PIXEL = 8
"""Peak bytes per pixel of decoding one image: the decoded frame (up to 4 channels) and a converted copy."""


@dataclass(frozen=True)
class Limits:
    """Bounds every request is checked against (a request outside them gets INVALID_ARGUMENT)."""

    max_horizon: int = 64
    """Longest plan, in model steps."""
    max_samples: int = 4096
    """Most CEM samples of one plan (also capped by ``max_batch_samples``)."""
    max_iterations: int = 200
    """Most CEM iterations of one plan."""
    max_rollout_steps: int = 256
    """Longest action sequence of one rollout."""
    max_novelty_items: int = 256
    """Most latents or images scored by one novelty request."""
    max_image_side: int = 4096
    """Largest image width or height in pixels (checked on the header, before decoding)."""
    max_image_pixels: int = 4096 * 4096
    """Largest image area in pixels (16 MP)."""
    max_deadline_s: float = 3600.0
    """Longest deadline a request may ask for."""

    def __post_init__(self) -> None:
        for name in ("max_horizon", "max_samples", "max_iterations", "max_rollout_steps", "max_novelty_items", "max_image_side", "max_image_pixels"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.max_deadline_s > 0:
            raise ValueError(f"max_deadline_s must be > 0, got {self.max_deadline_s}")


@dataclass(frozen=True)
class EngineSettings:
    """How the engine batches and queues."""

    max_batch_samples: int = 4096
    """Sample budget of one world-model batch: the samples of the plans active on one model
    never sum to more (a plan asking for more than this is rejected)."""
    max_queue: int = 64
    """Plans waiting for admission (and, separately, rollout / novelty jobs waiting) beyond
    which a request is refused with RESOURCE_EXHAUSTED and a retry hint."""
    batching: bool = True
    """Iteration-level batching; False plans one request at a time (for comparisons)."""
    max_jobs_per_turn: int = 4
    """Rollout / novelty jobs run between two CEM iterations, so that neither kind starves."""
    memory_budget_bytes: int | None = None
    """Memory the server's request work may use on top of the loaded models: image decoding
    (reserved up front for ``decode_threads`` images of ``max_image_pixels``) and the
    estimated working sets of the admitted plans (:mod:`server.budget`). None: half the
    memory available when the engine starts."""
    decode_threads: int = 2
    """Threads of the decode pool shared by both transports (base64, PNG / JPEG)."""
    limits: Limits = field(default_factory=Limits)
    compute_cpus: frozenset[int] | None = None
    """CPUs the worker thread, and so its torch / OpenMP threads, runs on (None: any)."""

    def __post_init__(self) -> None:
        if self.max_batch_samples < 1 or self.max_queue < 1 or self.max_jobs_per_turn < 1 or self.decode_threads < 1:
            raise ValueError("max_batch_samples, max_queue, max_jobs_per_turn and decode_threads must be >= 1")
        if self.memory_budget_bytes is not None and self.memory_budget_bytes < 1:
            raise ValueError(f"memory_budget_bytes must be positive, got {self.memory_budget_bytes}")

    def decode_reserve_bytes(self) -> int:
        """Memory set aside for the decode pool: each thread decoding an image of the largest size."""
        return self.decode_threads * DECODE_BYTES_PER_PIXEL * self.limits.max_image_pixels


@dataclass(frozen=True)
class ServerSettings:
    """Network, security and shutdown settings of the two transports."""

    host: str = "127.0.0.1"
    """Interface both transports bind (loopback unless told otherwise)."""
    http_port: int = 8000
    """HTTP port (0: pick a free one)."""
    grpc_port: int = 50051
    """gRPC port (0: pick a free one)."""
    token: str | None = field(default=None, repr=False)
    """Bearer token every call except the health checks must carry (None: no auth)."""
    max_body_bytes: int = 16 * MiB
    """Largest HTTP request body / gRPC message (413 / RESOURCE_EXHAUSTED beyond)."""
    drain_timeout_s: float = 30.0
    """On SIGTERM / Ctrl-C: how long in-flight requests may take to finish."""
    disconnect_poll_s: float = 0.05
    """How often an HTTP handler checks whether its client went away while it waits."""
    request_timeout_s: float = 10.0
    """HTTP: a request's headers and body must arrive within this many seconds of its first
    byte (or of the connection, for the first request); gRPC: the connection handshake."""
    keep_alive_timeout_s: float = 5.0
    """Idle keep-alive HTTP connections are closed after this; idle gRPC ones after 60x it."""
    max_connections: int | None = None
    """Connections per transport; more are closed at once. None: what the open-file limit allows."""
    http_parser: str | None = None
    """uvicorn's HTTP protocol, ``httptools`` (C) or ``h11`` (pure Python); None: httptools
    where installed (:data:`server.connections.HTTP_PARSERS`)."""
    max_concurrent_rpcs: int = 1024
    """gRPC calls in progress beyond which new ones get RESOURCE_EXHAUSTED."""
    allowed_hosts: tuple[str, ...] | None = None
    """Host header names HTTP answers to ('*': any; '.example.org': the domain and its
    subdomains). None: the loopback names when bound to loopback, any name otherwise."""

    def __post_init__(self) -> None:
        if self.max_body_bytes < 1024:
            raise ValueError(f"max_body_bytes must be >= 1024, got {self.max_body_bytes}")
        if self.token is not None and not self.token:
            raise ValueError("token must not be empty")
        if not (self.request_timeout_s > 0 and self.keep_alive_timeout_s > 0):
            raise ValueError("request_timeout_s and keep_alive_timeout_s must be > 0")
        if (self.max_connections is not None and self.max_connections < 1) or self.max_concurrent_rpcs < 1:
            raise ValueError("max_connections and max_concurrent_rpcs must be >= 1")


def public_limits(engine: EngineSettings, server: ServerSettings) -> dict[str, int | float]:
    """The limits a client may want to know, as the Models operation reports them."""
    lim = engine.limits
    return {
        "max_horizon": lim.max_horizon,
        "max_samples": min(lim.max_samples, engine.max_batch_samples),
        "max_iterations": lim.max_iterations,
        "max_batch_samples": engine.max_batch_samples,
        "max_rollout_steps": lim.max_rollout_steps,
        "max_novelty_items": lim.max_novelty_items,
        "max_image_side": lim.max_image_side,
        "max_image_pixels": lim.max_image_pixels,
        "max_body_bytes": server.max_body_bytes,
        "max_deadline_s": lim.max_deadline_s,
    }
