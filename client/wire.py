"""The HTTP API's JSON bodies: building requests and parsing answers.

Field names are the proto's (``protos/wmvae/v1/planner.proto``); the HTTP form
(``server/schemas.py``, ``server/README.md``): images are base64 PNG strings, latents
``{data: base64 little-endian float32, shape}``, action matrices (actions, warm start)
nested lists ``[[...], ...]`` of shape (T, A), unbounded action bounds ``null``. Kept apart
from the transport so that the mapping lives in one place.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from client.base import EncodedState, PlanSettings, RolloutSettings, check_actions, encode_state
from client.codec import b64decode, b64encode, decode_image, latent_from_json, latent_to_json
from client.errors import ProtocolError
from client.results import ModelInfo, NoveltyResult, PlanResult, RolloutResult, Timings

HTTP_PLAN = "/v1/plan"
HTTP_ROLLOUT = "/v1/rollout"
HTTP_NOVELTY = "/v1/novelty"
HTTP_MODELS = "/v1/models"
HTTP_HEALTH = "/healthz"
HTTP_READY = "/readyz"

SERVER_TIMING_KEYS = ("queue_s", "encode_s", "compute_s", "total_s")
MAX_SENT_DEADLINE_S = 3600.0
"""The server's default bound on deadline_s: longer client timeouts are not sent."""


def deadline_for(timeout_s: float) -> float | None:
    """The deadline_s to send for a client timeout: the server then stops work nobody waits for."""
    return float(timeout_s) if 0 < timeout_s <= MAX_SENT_DEADLINE_S else None


def _state_json(body: dict[str, Any], prefix: str, state: EncodedState) -> None:
    if state.kind == "image":
        body[f"{prefix}_image"] = b64encode(state.data)
    else:
        body[f"{prefix}_latent"] = {"data": b64encode(state.data), "shape": list(state.shape)}


def _optional(body: dict[str, Any], **fields: Any) -> None:
    for key, value in fields.items():
        if value is not None:
            body[key] = value


def plan_request_json(observation: np.ndarray, goal: np.ndarray, settings: PlanSettings, deadline_s: float | None = None) -> dict[str, Any]:
    body: dict[str, Any] = {}
    _optional(body, model=settings.model or None)
    _state_json(body, "start", encode_state(observation, "observation"))
    _state_json(body, "goal", encode_state(goal, "goal"))
    _optional(body, **settings.scalar_options(), deadline_s=deadline_s)
    if settings.warm_start is not None:
        body["warm_start"] = settings.warm_start.astype(float).tolist()
    _optional(body, planner_options=settings.planner_options)
    return body


def rollout_request_json(
    observation: np.ndarray, actions: np.ndarray, settings: RolloutSettings, *, deadline_s: float | None = None
) -> dict[str, Any]:
    body: dict[str, Any] = {}
    _optional(body, model=settings.model or None, deadline_s=deadline_s)
    _state_json(body, "start", encode_state(observation, "observation"))
    body["actions"] = np.asarray(actions, dtype=np.float32).astype(float).tolist()
    body["return_latents"] = bool(settings.return_latents)
    body["return_frames"] = bool(settings.decode)
    return body


def novelty_request_json(states: np.ndarray | list[np.ndarray], *, model: str | None, deadline_s: float | None = None) -> dict[str, Any]:
    body: dict[str, Any] = {}
    _optional(body, model=model or None, deadline_s=deadline_s)
    if isinstance(states, np.ndarray) and np.issubdtype(states.dtype, np.floating):
        body["latents"] = latent_to_json(states)
        return body
    if isinstance(states, np.ndarray) and states.dtype == np.uint8 and states.ndim == 3:
        states = [states]
    encoded = [encode_state(s, f"states[{i}]") for i, s in enumerate(states)]
    if not encoded:
        raise ValueError("novelty needs at least one state")
    kinds = {e.kind for e in encoded}
    if kinds == {"image"}:
        body["images"] = [b64encode(e.data) for e in encoded]
    elif kinds == {"latent"}:
        body["latents"] = latent_to_json(np.stack([np.asarray(s, dtype=np.float32) for s in states]))
    else:
        raise ValueError("novelty takes all images or all latents, not a mix")
    return body


# ---------------------------------------------------------------------- answers
def _need(data: dict, key: str, op: str) -> Any:
    if key not in data:
        raise ProtocolError(f"{op}: the server's answer has no {key!r} field (got {sorted(data)})")
    return data[key]


def _tensor(value: Any, what: str) -> np.ndarray:
    if isinstance(value, dict):
        return latent_from_json(value, what)
    try:
        return np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        raise ProtocolError(f"{what} is neither a tensor object nor a nested list: {exc}") from exc


def fill_server_timings(timings: Timings, server: Any) -> None:
    """Copy the server's timings (a ``{name: seconds}`` object) into ``timings``."""
    values: dict[str, float] = {}
    if isinstance(server, dict):
        for key, value in server.items():
            try:
                values[str(key)] = float(value)
            except (TypeError, ValueError):
                continue
    timings.server = values
    timings.server_total_s = values.get("total_s", 0.0)


def plan_result_from_json(data: dict, timings: Timings) -> PlanResult:
    actions = check_actions(_tensor(_need(data, "actions", "plan"), "plan.actions"), "plan.actions")
    novelty = np.asarray(data.get("novelty", []), dtype=np.float32).reshape(-1)
    known = {"model", "actions", "total_cost", "goal_cost", "novelty_cost", "novelty", "iterations", "stop_reason", "seed", "timings"}
    return PlanResult(
        actions=actions,
        total_cost=float(_need(data, "total_cost", "plan")),
        goal_cost=float(data.get("goal_cost", data["total_cost"])),
        novelty=novelty,
        iterations=int(data.get("iterations", 0)),
        timings=timings,
        model=str(data.get("model", "")),
        stop_reason=str(data.get("stop_reason", "")),
        novelty_cost=float(data.get("novelty_cost", 0.0)),
        extra={k: v for k, v in data.items() if k not in known},
    )


def rollout_result_from_json(data: dict, timings: Timings) -> RolloutResult:
    latents = data.get("latents")
    frames = data.get("frames") or []
    images = np.stack([decode_image(b64decode(f, "rollout.frames")) for f in frames]) if frames else None
    return RolloutResult(
        latents=None if not latents else _tensor(latents, "rollout.latents"),
        novelty=np.asarray(data.get("novelty", []), dtype=np.float32).reshape(-1),
        images=images,
        timings=timings,
        model=str(data.get("model", "")),
    )


def novelty_result_from_json(data: dict, timings: Timings) -> NoveltyResult:
    scores = np.asarray(_need(data, "scores", "novelty"), dtype=np.float32).reshape(-1)
    mean = data.get("novelty_train_mean")
    return NoveltyResult(scores=scores, timings=timings, model=str(data.get("model", "")), train_mean=None if mean is None else float(mean))


def model_info_from_dict(d: dict) -> ModelInfo:
    """One ``ModelInfo`` (proto field names) from a JSON object or a protobuf message turned dict."""
    source = str(d.get("encoder_weights_source", d.get("encoder_weights", "")) or "")
    random_init = bool(d.get("encoder_random_init", False)) or source.startswith("random")

    def bounds(key: str) -> np.ndarray | None:
        value = d.get(key)
        if value is None or len(value) == 0:
            return None
        # null (JSON) is an unbounded side.
        return np.asarray([float("inf" if key == "action_high" else "-inf") if v is None else float(v) for v in value], dtype=np.float32)

    known = {
        "name", "scene", "encoder", "encoder_weights_source", "encoder_weights_sha256", "encoder_random_init",
        "image_size", "latent_shape", "history", "action_dim", "action_low", "action_high", "checkpoint",
        "training_data_sha256",
    }
    name = str(d.get("name", ""))
    return ModelInfo(
        name=name,
        scene=str(d.get("scene", name) or name),
        encoder=str(d.get("encoder", "")),
        encoder_weights=source,
        encoder_weights_sha256=str(d.get("encoder_weights_sha256", "")),
        random_init_encoder=random_init,
        image_size=int(d.get("image_size", 0) or 0),
        latent_shape=tuple(int(v) for v in d.get("latent_shape", ()) or ()),
        history=int(d.get("history", 1) or 1),
        action_dim=int(d.get("action_dim", 4) or 4),
        action_low=bounds("action_low"),
        action_high=bounds("action_high"),
        checkpoint=str(d.get("checkpoint", "")),
        training_data_sha256=str(d.get("training_data_sha256", "") or ""),
        extra={k: v for k, v in d.items() if k not in known},
    )


def models_from_json(data: Any) -> list[ModelInfo]:
    items = data.get("models", []) if isinstance(data, dict) else data
    if not isinstance(items, list):
        raise ProtocolError(f"models: expected a list of models, got {type(items).__name__}")
    return [model_info_from_dict(m) for m in items if isinstance(m, dict)]
