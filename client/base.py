"""The transport-independent planner client: its interface and the shared request logic.

:class:`PlannerClient` is what the sim runner programs against; :mod:`client.http_transport`
and :mod:`client.grpc_transport` implement it. A state (start, goal, rollout start) is given
either as an image, uint8 ``(H, W, 3)``, which the client PNG-encodes and the server
encodes with its frozen encoder, or as a latent, float ``(N, D)`` (or ``(H, N, D)`` with
history), which is sent as is.
"""

from __future__ import annotations

import abc
import logging
import time
import dataclasses
from dataclasses import dataclass
from typing import Any, Callable, Mapping, TypeVar

import numpy as np

from client.codec import as_array, as_bytes, check_image, decode_image, encode_png, latent_to_bytes
from client.errors import ClientError, PlannerError, ProtocolError, ServerUnavailable
from client.results import EncodeResult, HealthStatus, ModelInfo, NoveltyResult, PlanResult, RolloutResult, Timings
from client.retry import RetryPolicy

log = logging.getLogger(__name__)

T = TypeVar("T")

DEFAULT_TIMEOUT_S = 300.0
"""A CPU plan takes seconds to minutes; a dead server is caught by the connect timeout."""
DEFAULT_CONNECT_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class EncodedState:
    """One state as it goes on the wire: PNG bytes, or float32 bytes with a shape."""

    kind: str  # "image" | "latent"
    data: bytes
    shape: tuple[int, ...] = ()


@dataclass(frozen=True)
class Matrix:
    """A (T, A) action matrix, or an (E, T, A) stack of them, as it goes on the wire: nested lists
    in JSON, a ``Tensor`` over gRPC."""

    array: np.ndarray


Fields = dict[str, Any]
"""A request or an answer by the proto's field names, in the form both transports share:
scalars, :class:`EncodedState` for a start / goal oneof (``<name>_image`` or ``<name>_latent``
on the wire), :class:`Matrix`, float arrays for tensors, lists of bytes for images, dicts for
maps; None is left out. Answers come back with tensors as arrays (images as the wire had them:
read them with :func:`client.codec.as_bytes`)."""


def encode_state(state: np.ndarray, name: str) -> EncodedState:
    """uint8 (H, W, 3) -> PNG; float (N, D) or (H, N, D) -> latent bytes. ValueError otherwise."""
    arr = np.asarray(state)
    if arr.dtype == np.uint8:
        return EncodedState("image", encode_png(check_image(arr, name)))
    if np.issubdtype(arr.dtype, np.floating):
        if arr.ndim not in (2, 3):
            raise ValueError(f"{name} as a latent must be (N, D) or (H, N, D), got shape {arr.shape}")
        data, shape = latent_to_bytes(arr)
        return EncodedState("latent", data, tuple(shape))
    raise ValueError(f"{name} must be a uint8 (H, W, 3) image or a float latent (N, D), got dtype {arr.dtype}")


def check_actions(actions: Any, name: str = "actions") -> np.ndarray:
    """(T, 4) finite float32 actions in scene units, or ValueError."""
    arr = np.asarray(actions, dtype=np.float32)
    if arr.ndim == 1 and arr.size % 4 == 0 and arr.size > 0:
        arr = arr.reshape(-1, 4)
    if arr.ndim != 2 or arr.shape[0] < 1:
        raise ValueError(f"{name} must be (T, A) with T >= 1, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return np.ascontiguousarray(arr)


def check_elites(elites: Any, name: str = "warm_elites") -> np.ndarray:
    """(E, T, A) finite float32 trajectories in scene units, or ValueError."""
    arr = np.asarray(elites, dtype=np.float32)
    if arr.ndim != 3 or 0 in arr.shape:
        raise ValueError(f"{name} must be (E, T, A) with E, T >= 1, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return np.ascontiguousarray(arr)


_NOT_SCALAR = ("model", "warm_start", "warm_elites", "planner_options")
"""The PlanSettings fields each wire writes in its own form."""


@dataclass(frozen=True)
class PlanSettings:
    """What a plan request asks besides its start and goal; None takes the server's default.

    The one list of plan options: :meth:`PlannerClient.plan` builds it, each transport only
    writes it on its wire; a new option that is one number or name is a field here and a keyword
    of ``plan``, and the transports write it by name (:meth:`scalar_options`)."""

    model: str | None = None
    novelty_weight: float = 0.0
    horizon: int | None = None
    samples: int | None = None
    topk: int | None = None
    iterations: int | None = None
    seed: int | None = None
    warm_start: np.ndarray | None = None
    """(T', 4) scene units, checked by :func:`check_actions`."""
    warm_elites: np.ndarray | None = None
    """(E, T', A) scene units, checked by :func:`check_elites`."""
    planner: str | None = None
    """'cem', 'icem', 'mppi', 'gd' or 'lm' (None: the server's default, cem)."""
    planner_options: Mapping[str, float] | None = None
    """The planner's own settings by name, e.g. ``{"noise_beta": 2.0}`` for icem."""
    novelty_scale: str | None = None
    """How ``novelty_weight`` is read: 'raw' (eq. 4), 'train_mean' or 'calibrated' (None: the server's, raw)."""

    def scalar_options(self) -> dict[str, int | float | str]:
        """The options that are one number or name and are set, by their wire names (the proto's
        and the JSON body's alike), typed as the wire wants them: each transport writes these by
        name, so a new scalar option is a field here and nothing in the transports."""
        out: dict[str, int | float | str] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name in _NOT_SCALAR or value is None:
                continue
            kind = str(f.type)  # the annotation, e.g. "int | None"
            out[f.name] = str(value) if "str" in kind else float(value) if "float" in kind else int(value)
        return out


class PlannerClient(abc.ABC):
    """Plan, roll out and score novelty on a WM-VAE server, over HTTP or gRPC.

    Thread-safe: one client may be shared by several threads (the benchmark's episodes),
    whose requests then share the server's batches. Use as a context manager, or call
    :meth:`close`.
    """

    url: str
    timeout_s: float
    retry: RetryPolicy

    def __init__(self, url: str, *, timeout_s: float = DEFAULT_TIMEOUT_S, retry: RetryPolicy | None = None) -> None:
        self.url = url
        self.timeout_s = float(timeout_s)
        self.retry = retry or RetryPolicy()

    # ------------------------------------------------------------------ the interface
    def plan(
        self,
        observation: np.ndarray,
        goal: np.ndarray,
        *,
        model: str | None = None,
        novelty_weight: float = 0.0,
        horizon: int | None = None,
        samples: int | None = None,
        topk: int | None = None,
        iterations: int | None = None,
        seed: int | None = None,
        warm_start: np.ndarray | None = None,
        planner: str | None = None,
        planner_options: Mapping[str, float] | None = None,
        novelty_scale: str | None = None,
        timeout_s: float | None = None,
        warm_elites: np.ndarray | None = None,
    ) -> PlanResult:
        """Plan from ``observation`` to ``goal`` with the eq. 4 cost (weight ``novelty_weight``).

        ``warm_start`` (T', 4) scene units seeds the sampling mean (e.g. the previous plan's
        unexecuted remainder); the server pads or truncates it to the horizon. ``warm_elites``
        (E, T', A) scene units join the first iteration's candidates (at most samples - 1): send
        back the previous answer's ``elites`` past the executed actions for iCEM's elite memory
        across MPC steps (:func:`wmvae.planning.mpc.shifted_elites`). ``planner``
        ('cem', 'icem', 'mppi', 'gd', 'lm') and its ``planner_options`` are checked by the server.
        ``novelty_scale`` says how ``novelty_weight`` is read: 'raw' (the paper's eq. 4),
        'train_mean' or 'calibrated' (one w for every scene; see ``wmvae.planning.NOVELTY_SCALES``).
        Settings left None take the server's defaults.
        """
        if warm_start is not None:
            warm_start = check_actions(warm_start, "warm_start")
        if warm_elites is not None:
            warm_elites = check_elites(warm_elites, "warm_elites")
        options = None
        if planner_options:
            options = {str(k): float(v) for k, v in planner_options.items()}
        settings = PlanSettings(
            model=model, novelty_weight=novelty_weight, horizon=horizon, samples=samples, topk=topk, iterations=iterations,
            seed=seed, warm_start=warm_start, warm_elites=warm_elites, planner=planner or None, planner_options=options, novelty_scale=novelty_scale or None,
        )
        fields: Fields = {
            "model": settings.model or None, "start": encode_state(observation, "observation"), "goal": encode_state(goal, "goal"),
            **settings.scalar_options(), "warm_start": None if warm_start is None else Matrix(warm_start),
            "warm_elites": None if warm_elites is None else Matrix(warm_elites),
            "planner_options": settings.planner_options,
        }
        return plan_result(*self._send("plan", fields, timeout_s))

    def rollout(
        self,
        observation: np.ndarray,
        actions: np.ndarray,
        *,
        model: str | None = None,
        decode: bool = False,
        return_latents: bool = False,
        timeout_s: float | None = None,
    ) -> RolloutResult:
        """Predict the latents that ``actions`` (T, 4) lead to from ``observation``; decode to images on request."""
        fields: Fields = {
            "model": model or None, "start": encode_state(observation, "observation"), "actions": Matrix(check_actions(actions)),
            "return_latents": bool(return_latents), "return_frames": bool(decode),
        }
        return rollout_result(*self._send("rollout", fields, timeout_s))

    def novelty(self, states: np.ndarray | list[np.ndarray], *, model: str | None = None, timeout_s: float | None = None) -> NoveltyResult:
        """L_r of each state: a list of images / latents, or one stacked array (B, N, D)."""
        fields: Fields = {"model": model or None}
        if isinstance(states, np.ndarray) and np.issubdtype(states.dtype, np.floating):
            fields["latents"] = np.asarray(states, dtype=np.float32)
        else:
            if isinstance(states, np.ndarray) and states.dtype == np.uint8 and states.ndim == 3:
                states = [states]
            encoded = [encode_state(s, f"states[{i}]") for i, s in enumerate(states)]
            if not encoded:
                raise ValueError("novelty needs at least one state")
            kinds = {e.kind for e in encoded}
            if kinds == {"image"}:
                fields["images"] = [e.data for e in encoded]
            elif kinds == {"latent"}:
                fields["latents"] = np.stack([np.asarray(s, dtype=np.float32) for s in states])
            else:
                raise ValueError("novelty takes all images or all latents, not a mix")
        return novelty_result(*self._send("novelty", fields, timeout_s))

    def encode(self, images: np.ndarray | list[np.ndarray], *, model: str | None = None, timeout_s: float | None = None) -> EncodeResult:
        """The latent (N, D) of each uint8 (H, W, 3) image: one image, a list, or a stack (B, H, W, 3)."""
        if isinstance(images, np.ndarray) and images.ndim == 3:
            images = [images]
        encoded = [encode_state(image, f"images[{i}]") for i, image in enumerate(images)]
        if not encoded or any(e.kind != "image" for e in encoded):
            raise ValueError("encode takes one or more uint8 (H, W, 3) images")
        data, timings = self._send("encode", {"model": model or None, "images": [e.data for e in encoded]}, timeout_s)
        return EncodeResult(latents=as_array(_need(data, "latents", "encode"), "encode.latents"), timings=timings, model=str(data.get("model", "")))

    @abc.abstractmethod
    def _send(self, operation: str, fields: Fields, timeout_s: float | None) -> tuple[Fields, Timings]:
        """Send request ``fields`` to endpoint ``operation`` (HTTP ``POST /v1/<operation>``, the
        gRPC method of the capitalised name), with retries; its answer's fields and the timings."""

    @abc.abstractmethod
    def models(self, *, timeout_s: float | None = None) -> list[ModelInfo]:
        """The models the server has loaded."""

    @abc.abstractmethod
    def health(self, *, timeout_s: float | None = None) -> HealthStatus:
        """Liveness and readiness; never raises for a server that answers."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release connections (idempotent)."""

    # ------------------------------------------------------------------ conveniences
    def model_for(self, scene: str) -> ModelInfo:
        """The loaded model for ``scene``; ValueError naming what is loaded when there is none."""
        infos = self.models()
        for info in infos:
            if info.name == scene:
                return info
        for info in infos:
            if info.scene == scene:
                return info
        loaded = ", ".join(sorted(f"{i.name} ({i.scene})" for i in infos)) or "none"
        raise ValueError(f"the server at {self.url} has no model for scene {scene!r}; loaded: {loaded}")

    def wait_ready(self, timeout_s: float = 60.0, poll_s: float = 0.25) -> HealthStatus:
        """Poll :meth:`health` until the server is ready; ServerUnavailable after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        status = HealthStatus(live=False, ready=False)
        while True:
            status = self.health(timeout_s=min(5.0, max(0.1, deadline - time.monotonic())))
            if status.ready:
                return status
            if time.monotonic() >= deadline:
                what = "answers but was not ready" if status.live else "did not answer"
                raise ServerUnavailable(self.url, f"{what} within {timeout_s:g} s")
            time.sleep(poll_s)

    def __enter__(self) -> "PlannerClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.url!r})"

    # ------------------------------------------------------------------ shared retry loop
    def _retry_after(self, exc: ClientError) -> float | None:
        """None for an error that must not be retried, else the server's Retry-After in seconds (0.0 if none)."""
        if isinstance(exc, PlannerError) and exc.retryable:
            return exc.retry_after_s or 0.0
        if isinstance(exc, ServerUnavailable) and self.retry.retry_connect:
            return 0.0
        return None

    def _with_retries(self, call: Callable[[], T]) -> tuple[T, float, int]:
        """Run ``call`` until it succeeds or fails for good (``_retry_after``).

        Returns (result, seconds slept in backoff, attempts). The final error gets ``attempts`` set.
        """
        waited = 0.0
        attempt = 1
        while True:
            try:
                return call(), waited, attempt
            except ClientError as exc:
                retry_after = self._retry_after(exc)
                if retry_after is None or attempt >= self.retry.max_attempts:
                    if isinstance(exc, (PlannerError, ServerUnavailable)):
                        exc.attempts = attempt
                    raise
                delay = self.retry.backoff(attempt, retry_after or None)
                log.debug("%s: attempt %d failed (%s); retrying in %.3f s", self.url, attempt, exc, delay)
                time.sleep(delay)
                waited += delay
                attempt += 1


# --------------------------------------------------------------------------- answers
def _need(data: Fields, key: str, op: str) -> Any:
    if key not in data:
        raise ProtocolError(f"{op}: the server's answer has no {key!r} field (got {sorted(data)})")
    return data[key]


_PLAN_FIELDS = {
    "model", "actions", "total_cost", "goal_cost", "novelty_cost", "novelty", "iterations", "stop_reason", "elites", "timings",
}


def plan_result(data: Fields, timings: Timings) -> PlanResult:
    actions = check_actions(as_array(_need(data, "actions", "plan"), "plan.actions"), "plan.actions")
    elites = data.get("elites")
    return PlanResult(
        actions=actions,
        total_cost=float(_need(data, "total_cost", "plan")),
        goal_cost=float(data.get("goal_cost", data["total_cost"])),
        novelty=as_array(data.get("novelty", []), "plan.novelty").reshape(-1),
        iterations=int(data.get("iterations", 0)),
        timings=timings,
        model=str(data.get("model", "")),
        stop_reason=str(data.get("stop_reason", "")),
        novelty_cost=float(data.get("novelty_cost", 0.0)),
        elites=None if elites is None or not np.size(elites) else check_elites(as_array(elites, "plan.elites"), "plan.elites"),
        extra={k: v for k, v in data.items() if k not in _PLAN_FIELDS},
    )


def rollout_result(data: Fields, timings: Timings) -> RolloutResult:
    latents = data.get("latents")
    frames = data.get("frames") or []
    return RolloutResult(
        latents=None if latents is None or not np.size(latents) else as_array(latents, "rollout.latents"),
        novelty=as_array(data.get("novelty", []), "rollout.novelty").reshape(-1),
        images=np.stack([decode_image(as_bytes(f, "rollout.frames")) for f in frames]) if frames else None,
        timings=timings,
        model=str(data.get("model", "")),
    )


def novelty_result(data: Fields, timings: Timings) -> NoveltyResult:
    mean = data.get("novelty_train_mean")
    return NoveltyResult(
        scores=as_array(_need(data, "scores", "novelty"), "novelty.scores").reshape(-1), timings=timings,
        model=str(data.get("model", "")), train_mean=None if mean is None else float(mean),
    )
