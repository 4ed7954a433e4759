"""What the OpenAPI document says beyond the models: every status an operation can answer,
with an example body, and request examples that are valid plans for the served model
(so that a schema-driven generator such as schemathesis can produce requests that reach 200).
"""

from __future__ import annotations

import base64
from typing import Any

import numpy as np

from server import schemas

_STATUSES = {
    400: ("INVALID_ARGUMENT", "body: not valid JSON (nested too deep)", "body",
          "the body is not JSON the parser accepts, or the Host header is not one this server answers to"),
    401: ("UNAUTHENTICATED", "missing or wrong bearer token (Authorization: Bearer <token>)", None,
          "token missing or wrong (checked before the body is read)"),
    413: ("RESOURCE_EXHAUSTED", "request body larger than the server's limit of 16777216 bytes", None,
          "body larger than max_body_bytes (not worth retrying)"),
    415: ("INVALID_ARGUMENT", "content-type: must be application/json, got 'text/plain'", "content-type",
          "a POST whose Content-Type is not application/json"),
    422: ("INVALID_ARGUMENT", "samples: must be in [1, 4096], got 0", "samples",
          "a field is missing, malformed, of the wrong type or out of bounds; a plan over the memory budget"),
    429: ("RESOURCE_EXHAUSTED", "the plan queue is full (64 waiting); retry later", None,
          "overload: the queue is full or the plan cannot finish by its deadline behind the work ahead; "
          "retry after the Retry-After header (seconds)"),
    499: ("CANCELLED", "the client disconnected", None, "the client went away (nobody reads it; counted in metrics)"),
    500: ("INTERNAL", "internal error: RuntimeError", None, "a bug or a model failure (the log has the traceback)"),
    503: ("UNAVAILABLE", "the server is shutting down and takes no new requests", None, "the server is draining"),
    504: ("DEADLINE_EXCEEDED", "the request's deadline passed before its answer was ready", None,
          "deadline_s passed, or the plan cannot finish by it even alone"),
}


def error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries of ``statuses`` (all of them by default), each with an example."""
    out: dict[int | str, dict[str, Any]] = {}
    for status in statuses or tuple(_STATUSES):
        code, message, field, when = _STATUSES[status]
        retry = 1.0 if status in (429, 503) else None
        example = {"error": {"code": code, "message": message, "field": field, "retry_after_s": retry}}
        out[status] = {"model": schemas.ErrorResponse, "description": when, "content": {"application/json": {"example": example}}}
    return out


def _zeros(shape: tuple[int, ...]) -> dict[str, Any]:
    data = np.zeros(shape, "<f4").tobytes()
    return {"data": base64.b64encode(data).decode("ascii"), "shape": list(shape), "dtype": "float32"}


def request_examples(info: Any) -> dict[str, dict[str, Any]]:
    """Valid request bodies for the model ``info`` (a ModelInfo) by operation, as OpenAPI examples."""
    latent = _zeros(tuple(info.latent_shape))
    plan = {"start_latent": latent, "goal_latent": latent, "horizon": 3, "samples": 16, "topk": 4, "iterations": 2,
            "novelty_weight": 0.0, "seed": 0, "deadline_s": 30.0}
    rollout = {"start_latent": latent, "actions": [[0.0] * info.step_action_dim] * 2, "return_latents": False}
    novelty = {"latents": latent}
    return {name: {"small": {"summary": f"a small valid {name} request", "value": body}}
            for name, body in (("plan", plan), ("rollout", rollout), ("novelty", novelty))}


def install_request_examples(app: Any, examples: dict[str, dict[str, Any]]) -> None:
    """Put ``examples`` into the request bodies of ``POST /v1/<operation>`` of ``app``'s OpenAPI document."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = build()
            for operation, named in examples.items():
                body = schema["paths"][f"/v1/{operation}"]["post"]["requestBody"]["content"]["application/json"]
                body["examples"] = named
        return app.openapi_schema

    app.openapi = openapi
