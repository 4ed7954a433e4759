"""The HTTP transport: a FastAPI app over an :class:`~server.engine.Engine`.

Handlers only decode (off the event loop), call the engine, and encode. Errors of every kind
become ``{"error": {"code", "message", "field", "retry_after_s"}}`` with the HTTP status of
:data:`server.errors.HTTP_STATUS`. Two pure-ASGI middlewares sit in front: one bounds the
request body (413 beyond ``max_body_bytes``, before anything is parsed), one counts
requests and latencies per operation and status code. Pure ASGI rather than Starlette's
BaseHTTPMiddleware, which would hide client disconnects from the handlers.
"""

from __future__ import annotations

import asyncio
import inspect
import json
import logging
import time
from concurrent.futures import Executor
from typing import Any, Awaitable, Callable

import pydantic_core
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.routing import APIRoute
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server import schemas
from server.engine import PRECHECKED_PLAN_FIELDS, Engine
from server.auth import bearer_matches, default_allowed_hosts, host_allowed
from server.errors import CODE_OF_HTTP_STATUS, HTTP_STATUS, Code, ServiceError, clip, retry_after_header
from server.metrics import CONTENT_TYPE, Metrics
from server.openapi_docs import error_responses, install_request_examples, request_examples
from server.settings import ServerSettings, public_limits
from server.tickets import Ticket
from server.waiting import await_ticket

log = logging.getLogger(__name__)

OPERATIONS = {
    "/v1/plan": "plan",
    **{f"/v1/{name}": name for name in schemas.JOB_ENDPOINTS},
    "/v1/models": "models",
    "/healthz": "healthz",
    "/readyz": "readyz",
    "/metrics": "metrics",
}
RECEIVED_AT = "wmvae.received_at"
"""ASGI scope key: perf_counter() when the request arrived."""


def create_app(
    engine: Engine, settings: ServerSettings | None = None, metrics: Metrics | None = None, executor: Executor | None = None,
    metrics_text: Callable[[], bytes] | None = None,
) -> FastAPI:
    """The HTTP API over ``engine``; ``metrics`` defaults to the engine's (one registry per server).

    ``metrics_text`` is what ``/metrics`` answers (``metrics.render`` by default; the Ray
    replicas answer for all replicas, ``server/ray_serve.py``). It runs on a worker thread.

    ``executor`` decodes request bodies (base64, images): the small pool the runtime shares
    with gRPC, so that concurrent decodes, and their memory, stay bounded (the loop's
    default executor when None).
    """
    settings = settings or ServerSettings()
    metrics = metrics or engine.metrics
    app = FastAPI(
        title="WM-VAE planner",
        version="1",
        description="CEM planning, rollouts and novelty scores of DINO-WM world models with a VAE novelty detector. "
        "Wire format: server/README.md.",
        responses=error_responses(400, 500),
    )
    install_request_examples(app, request_examples(engine.model_infos()[0]))
    app.router.route_class = _RustJSONRoute
    _add_work_routes(app, engine, settings, executor)
    _add_info_routes(app, engine, settings, metrics_text or metrics.render)
    _install_error_handlers(app)
    # The last one added runs first: every answer is counted, a 413 included; the host, the
    # token and the content type are checked before the body is read.
    app.add_middleware(_BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    allowed = settings.allowed_hosts if settings.allowed_hosts is not None else default_allowed_hosts(settings.host)
    app.add_middleware(_GateMiddleware, token=settings.token, allowed_hosts=allowed, check_queues=engine.check_queues)
    app.add_middleware(_MetricsMiddleware, metrics=metrics)
    return app


def _add_work_routes(app: FastAPI, engine: Engine, settings: ServerSettings, executor: Executor | None) -> None:
    """The POST routes that queue work on the engine: plan, and each job endpoint of schemas.JOB_ENDPOINTS."""
    post_errors = error_responses(401, 413, 415, 422, 429, 499, 503, 504)

    async def offload(fn: Callable[[], Any]) -> Any:
        return await asyncio.get_running_loop().run_in_executor(executor, fn)

    async def wait(ticket: Ticket, request: Request, deadline_s: float | None) -> Any:
        received = request.scope[RECEIVED_AT]
        deadline_at = received + deadline_s if deadline_s is not None else None
        return await await_ticket(ticket, deadline_at=deadline_at, disconnected=request.is_disconnected, poll_s=settings.disconnect_poll_s)

    @app.post("/v1/plan", response_model=schemas.PlanResponse, responses=post_errors)
    async def plan(body: schemas.PlanRequest, request: Request) -> schemas.PlanResponse:
        """Plan actions from a start to a goal observation (CEM, eq. 4)."""
        received = request.scope[RECEIVED_AT]
        # Refusals that need no decoding come first: a full queue answers in milliseconds.
        engine.precheck_plan(body.model, {k: getattr(body, k) for k in PRECHECKED_PLAN_FIELDS}, received)
        ticket = await offload(lambda: engine.submit_plan(body.to_input(received)))
        return schemas.PlanResponse.of(await wait(ticket, request, body.deadline_s), received)

    for operation, (request_type, response_type) in schemas.JOB_ENDPOINTS.items():
        _add_job_route(app, engine, operation, request_type, response_type, offload, wait, post_errors)


def _add_job_route(
    app: FastAPI, engine: Engine, operation: str, request_type: type, response_type: type,
    offload: Callable[[Callable[[], Any]], Awaitable[Any]], wait: Callable[..., Awaitable[Any]], post_errors: dict,
) -> None:
    """``POST /v1/<operation>``: queue one job (:data:`server.jobs.JOBS`) and answer its output."""

    async def job(body: Any, request: Request) -> Any:
        received = request.scope[RECEIVED_AT]
        engine.precheck_job(body.model)
        ticket = await offload(lambda: engine.submit_job(operation, body.to_input(received)))
        return response_type.of(await wait(ticket, request, body.deadline_s), received)

    # FastAPI reads the body's type from the signature: this one endpoint's request model.
    job.__signature__ = inspect.Signature([
        inspect.Parameter("body", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=request_type),
        inspect.Parameter("request", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=Request),
    ], return_annotation=response_type)
    summary, _, description = (request_type.__doc__ or operation).strip().partition("\n")
    app.post(f"/v1/{operation}", response_model=response_type, responses=post_errors, name=operation,
             summary=summary.strip(), description=description.strip() or None)(job)


def _add_info_routes(app: FastAPI, engine: Engine, settings: ServerSettings, metrics_text: Callable[[], bytes]) -> None:
    """The GET routes: served models, liveness, readiness, Prometheus metrics."""

    @app.get("/v1/models", response_model=schemas.ModelsResponse, responses=error_responses(401))
    async def models() -> schemas.ModelsResponse:
        """The served models and the limits requests are checked against."""
        return models_response(engine, settings)

    @app.get("/healthz", response_model=schemas.Status)
    async def healthz() -> schemas.Status:
        """Liveness: the process answers (no token needed)."""
        return schemas.Status(status="ok")

    @app.get("/readyz", response_model=schemas.Status, responses={503: {"model": schemas.Status, "description": "starting or draining"}})
    async def readyz() -> Response:
        """Readiness: models loaded and warmed up, not draining (no token needed)."""
        if engine.ready:
            return JSONResponse({"status": "ready"})
        return JSONResponse({"status": "not ready"}, status_code=503)

    @app.get("/metrics", response_class=Response, responses=error_responses(401))
    async def prometheus() -> Response:
        """Prometheus text exposition (needs the token when the server has one)."""
        return Response(await run_in_threadpool(metrics_text), media_type=CONTENT_TYPE)


def models_response(engine: Engine, settings: ServerSettings) -> schemas.ModelsResponse:
    limits = schemas.ServerLimits(**public_limits(engine.settings, settings))
    return schemas.ModelsResponse(models=[schemas.ModelInfo.of(i) for i in engine.model_infos()], limits=limits)


# --- request bodies --------------------------------------------------------------------------------
class _RustJSONRequest(Request):
    """A request whose JSON body is parsed by pydantic's Rust parser (``pydantic_core.from_json``)
    instead of ``json.loads``: 28 us against 214-551 us for a plan of two base64 latents
    (262 kB), time the event loop spends on every request, those it refuses included."""

    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            body = await self.body()
            try:
                self._json = pydantic_core.from_json(body)
            except ValueError as exc:
                if str(exc).startswith("recursion limit"):
                    # As json.loads's RecursionError: FastAPI answers 400, a body the parser gives up on.
                    raise RecursionError(str(exc)) from exc
                # FastAPI turns a JSONDecodeError into its json_invalid validation error (422).
                raise json.JSONDecodeError(str(exc), "", 0) from exc
        return self._json


class _RustJSONRoute(APIRoute):
    """Routes whose handlers see :class:`_RustJSONRequest`."""

    def get_route_handler(self) -> Callable[[Request], Awaitable[Response]]:
        handler = super().get_route_handler()

        async def handle(request: Request) -> Response:
            return await handler(_RustJSONRequest(request.scope, request.receive))

        return handle


# --- who may call, before any body is read -------------------------------------------------------
OPEN_PATHS = frozenset({"/healthz", "/readyz", "/docs", "/docs/oauth2-redirect", "/redoc", "/openapi.json"})
"""Paths answered without the token: probes and the schema (no data)."""
JSON_TYPES = ("application/json",)


QUEUE_OF_PATH = {"/v1/plan": "plan", **{f"/v1/{name}": "job" for name in schemas.JOB_ENDPOINTS}}


class _GateMiddleware:
    """Refuses, before the body is read or parsed: a Host the server does not answer to (400),
    a missing or wrong token (401), a POST whose Content-Type is not JSON (415), work for a
    full queue or a draining server (429 / 503: under overload, parsing the bodies of
    requests that are refused anyway would hold up the event loop)."""

    def __init__(
        self, app: ASGIApp, token: str | None, allowed_hosts: tuple[str, ...] | None, check_queues: Callable[[str], None]
    ) -> None:
        self.app = app
        self.expected = token.encode() if token else None
        self.allowed_hosts = allowed_hosts
        self.check_queues = check_queues

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.lower(): v for k, v in scope.get("headers") or []}
        host = headers.get(b"host", b"").decode("latin-1")
        refusal = None
        if not host_allowed(host, self.allowed_hosts):
            refusal = error_response(Code.INVALID_ARGUMENT, f"host: this server does not answer to Host {host!r}", "host")
            refusal.status_code = 400
        elif self.expected is not None and scope.get("path") not in OPEN_PATHS and not bearer_matches(
            headers.get(b"authorization", b"").decode("latin-1"), self.expected
        ):
            refusal = error_response(Code.UNAUTHENTICATED, "missing or wrong bearer token (Authorization: Bearer <token>)")
        elif scope.get("method") == "POST":
            media = headers.get(b"content-type", b"").decode("latin-1").split(";")[0].strip().lower()
            if media not in JSON_TYPES:
                refusal = error_response(
                    Code.INVALID_ARGUMENT, f"content-type: must be application/json, got {media or 'none'!r}", "content-type"
                )
                refusal.status_code = 415
            elif scope.get("path") in QUEUE_OF_PATH:
                try:
                    self.check_queues(QUEUE_OF_PATH[scope["path"]])
                except ServiceError as exc:
                    refusal = error_response(exc.code, exc.message, exc.field, exc.retry_after_s)
        if refusal is None:
            await self.app(scope, receive, send)
        else:
            await refusal(scope, receive, send)


# --- errors --------------------------------------------------------------------------------------
def error_response(code: Code, message: str, field: str | None = None, retry_after_s: float | None = None) -> JSONResponse:
    """The JSON error body with its HTTP status (and Retry-After / WWW-Authenticate headers)."""
    detail = schemas.ErrorDetail(code=code.value, message=clip(message), field=clip(field, 200), retry_after_s=retry_after_s)
    body = schemas.ErrorResponse(error=detail)
    headers = {}
    if retry_after_s is not None:
        headers["Retry-After"] = retry_after_header(retry_after_s)
    if code is Code.UNAUTHENTICATED:
        headers["WWW-Authenticate"] = "Bearer"
    return JSONResponse(body.model_dump(), status_code=HTTP_STATUS[code], headers=headers)


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def service_error(_: Request, exc: ServiceError) -> JSONResponse:
        return error_response(exc.code, exc.message, exc.field, exc.retry_after_s)

    @app.exception_handler(RequestValidationError)
    async def validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        first = errors[0] if errors else {"loc": (), "msg": "invalid request"}
        if first.get("type") == "json_invalid":
            return error_response(Code.INVALID_ARGUMENT, f"body: not valid JSON ({first.get('ctx', {}).get('error', '')})", "body")
        loc = [str(p) for p in first.get("loc", ()) if p != "body"]
        field = ".".join(loc) or "body"
        message = f"{field}: {first.get('msg', 'invalid')}"
        if len(errors) > 1:
            message += f" (and {len(errors) - 1} more problems)"
        return error_response(Code.INVALID_ARGUMENT, message, field)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = CODE_OF_HTTP_STATUS.get(exc.status_code, Code.INTERNAL)
        response = error_response(code, str(exc.detail))
        response.status_code = exc.status_code
        return response

    @app.exception_handler(Exception)
    async def unexpected(_: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error in an HTTP handler")
        return error_response(Code.INTERNAL, f"internal error: {type(exc).__name__}")


# --- middlewares -----------------------------------------------------------------------------------
class _BodyLimitMiddleware:
    """Reads the whole request body up front, refusing (413) any above ``max_bytes``.

    Buffering keeps the limit exact whatever the client claims in Content-Length (or with
    chunked encoding), and memory per request is bounded by the limit. After the body, the
    app's ``receive`` is the server's again, so disconnects still reach the handlers.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            await self._too_large(scope, receive, send)
            return
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._too_large(scope, receive, send)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _too_large(self, scope: Scope, receive: Receive, send: Send) -> None:
        message = f"request body larger than the server's limit of {self.max_bytes} bytes"
        response = error_response(Code.RESOURCE_EXHAUSTED, message)
        response.status_code = 413
        await response(scope, receive, send)


class _MetricsMiddleware:
    """Counts every HTTP request by operation and status code, with its latency."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = scope[RECEIVED_AT] = time.perf_counter()
        status = {"code": 500}

        async def send_and_record(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_and_record)
        except asyncio.CancelledError:
            status["code"] = HTTP_STATUS[Code.CANCELLED]
            raise
        finally:
            operation = OPERATIONS.get(scope.get("path", ""), "other")
            code = CODE_OF_HTTP_STATUS.get(status["code"], Code.INTERNAL if status["code"] >= 500 else Code.INVALID_ARGUMENT)
            if 200 <= status["code"] < 300:
                code = Code.OK
            self.metrics.observe_request(operation, "http", code.value, time.perf_counter() - start)
