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

from client.base import EncodedState, Fields, Matrix
from client.codec import b64encode, latent_from_json, latent_to_json
from client.errors import ProtocolError
from client.results import ModelInfo, Timings

HTTP_MODELS = "/v1/models"
HTTP_HEALTH = "/healthz"
HTTP_READY = "/readyz"

SERVER_TIMING_KEYS = ("queue_s", "encode_s", "compute_s", "total_s")
MAX_SENT_DEADLINE_S = 3600.0
"""The server's default bound on deadline_s: longer client timeouts are not sent."""


def deadline_for(timeout_s: float) -> float | None:
    """The deadline_s to send for a client timeout: the server then stops work nobody waits for."""
    return float(timeout_s) if 0 < timeout_s <= MAX_SENT_DEADLINE_S else None


def json_body(fields: Fields, deadline_s: float | None = None) -> dict[str, Any]:
    """A request's fields (:data:`client.base.Fields`) as its JSON body."""
    body: dict[str, Any] = {}
    for name, value in {**fields, "deadline_s": deadline_s}.items():
        if value is None:
            continue
        if isinstance(value, EncodedState):
            if value.kind == "image":
                body[f"{name}_image"] = b64encode(value.data)
            else:
                body[f"{name}_latent"] = {"data": b64encode(value.data), "shape": list(value.shape)}
        elif isinstance(value, Matrix):
            body[name] = np.asarray(value.array, dtype=np.float32).astype(float).tolist()
        elif isinstance(value, np.ndarray):
            body[name] = latent_to_json(value)
        elif isinstance(value, list) and value and isinstance(value[0], (bytes, bytearray)):
            body[name] = [b64encode(item) for item in value]
        else:
            body[name] = value
    return body


def answer_fields(data: Any, op: str) -> Fields:
    """A JSON answer as fields: ``{data, shape}`` objects become arrays; the rest as it came."""
    if not isinstance(data, dict):
        raise ProtocolError(f"{op}: expected a JSON object, got {type(data).__name__}")
    return {
        key: latent_from_json(value, f"{op}.{key}") if isinstance(value, dict) and {"data", "shape"} <= set(value) else value
        for key, value in data.items()
    }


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
        "training_data_sha256", "novelty_source",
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
        novelty_source=str(d.get("novelty_source", "") or "vae"),
        extra={k: v for k, v in d.items() if k not in known},
    )


def models_from_json(data: Any) -> list[ModelInfo]:
    items = data.get("models", []) if isinstance(data, dict) else data
    if not isinstance(items, list):
        raise ProtocolError(f"models: expected a list of models, got {type(items).__name__}")
    return [model_info_from_dict(m) for m in items if isinstance(m, dict)]
