"""The gRPC transport: the ``wmvae.v1.Planner`` service (grpc.aio) over an :class:`~server.engine.Engine`.

Next to it the server carries the standard health service (``grpc.health.v1.Health``; the
empty service name and ``wmvae.v1.Planner`` are SERVING once the engine is ready) and
server reflection. Handlers decode and submit the request in a thread (image decoding is CPU work),
submit it to the engine and await the ticket; a cancelled call or one past its gRPC deadline
cancels the ticket. Errors abort with the status code named by the ServiceError, the same
message as over HTTP, and trailing metadata ``wmvae-field`` (the field at fault) and, for
overload, ``retry-after`` (seconds) and ``grpc-retry-pushback-ms`` (read by gRPC's own
retry policies).
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import logging
import time
import typing
from concurrent.futures import Executor
from dataclasses import dataclass
from typing import Any, Awaitable, Callable

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1._async import HealthServicer
from grpc_reflection.v1alpha import reflection

from protos.codec import encode_tensor
from server.auth import bearer_matches
from server.codec import Observation, WireTensor, decode_observation, decode_tensor
from server.engine import PRECHECKED_PLAN_FIELDS, Engine
from server.jobs import JOBS
from server.requests import PLAN_SCALAR_FIELDS, ModelInfo, PlanInput, PlanOutput, Timings
from server.errors import Code, InvalidArgument, ServiceError, clip, retry_after_header
from protos.grpc_gen import planner_pb2 as pb
from protos.grpc_gen import planner_pb2_grpc as pb_grpc
from server.metrics import Metrics
from server.settings import ServerSettings, public_limits
from server.waiting import await_ticket

log = logging.getLogger(__name__)

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Planner"].full_name
# Reachable without the token: probes, and the schema (as /docs over HTTP).
OPEN_METHOD_PREFIXES = ("/grpc.health.v1.Health/", "/grpc.reflection.")


# --- proto <-> engine ------------------------------------------------------------------------
def _wire(msg: pb.Tensor) -> WireTensor:
    return WireTensor(msg.data, list(msg.shape), msg.dtype or "float32")


def _tensor(array: np.ndarray) -> pb.Tensor:
    data, shape = encode_tensor(array)
    return pb.Tensor(data=data, shape=shape, dtype="float32")


def _observation(req: Any, prefix: str) -> Observation:
    which = req.WhichOneof(prefix)
    image = getattr(req, f"{prefix}_image") if which == f"{prefix}_image" else None
    latent = _wire(getattr(req, f"{prefix}_latent")) if which == f"{prefix}_latent" else None
    return decode_observation(prefix, image, latent)


def _optional(req: Any, name: str) -> Any:
    return getattr(req, name) if req.HasField(name) else None


def _matrix(req: Any, name: str, required: bool) -> np.ndarray | None:
    if not req.HasField(name):
        if required:
            raise InvalidArgument(name, "is required: a (T, A) tensor")
        return None
    return decode_tensor(getattr(req, name).data, list(getattr(req, name).shape), name, getattr(req, name).dtype)


def _scalar(req: Any, name: str) -> Any:
    """A scalar field, None when unset: absent where it has presence (``optional``), else empty."""
    if req.DESCRIPTOR.fields_by_name[name].has_presence:
        return _optional(req, name)
    return getattr(req, name) or None


def plan_input(req: pb.PlanRequest, received_at: float) -> PlanInput:
    return PlanInput(
        model=req.model, start=_observation(req, "start"), goal=_observation(req, "goal"),
        warm_start=_matrix(req, "warm_start", required=False), warm_elites=_matrix(req, "warm_elites", required=False),
        planner_options=dict(req.planner_options) or None,
        received_at=received_at, **{name: _scalar(req, name) for name in PLAN_SCALAR_FIELDS},
    )


def job_input(input_type: type, req: Any, received_at: float) -> Any:
    """A job request message -> its dataclass of :mod:`server.requests`, field by field by name,
    converted by the dataclass field's type: an :class:`Observation` from the ``<name>`` oneof
    (image or latent), an array from a ``Tensor`` (required unless the field has a default), a
    list of image observations from repeated bytes, a scalar as is (None when unset where the
    proto gives it presence; a name or flag without presence as it is)."""
    values: dict[str, Any] = {"received_at": received_at}
    for f, kinds, required in _input_fields(input_type):
        if Observation in kinds:
            values[f.name] = _observation(req, f.name)
        elif np.ndarray in kinds:
            values[f.name] = _matrix(req, f.name, required=required)
        elif list[Observation] in kinds:
            images = getattr(req, f.name)
            values[f.name] = [Observation(f"{f.name}[{i}]", image_bytes=data) for i, data in enumerate(images)] or None
        elif f.name == "model" or bool in kinds:  # no presence: the empty name and False are the unset values
            values[f.name] = getattr(req, f.name)
        elif f.name in req.DESCRIPTOR.fields_by_name:
            values[f.name] = _scalar(req, f.name)
    return input_type(**values)


@functools.cache
def _input_fields(input_type: type) -> tuple[tuple[dataclasses.Field, frozenset, bool], ...]:
    """(field, the types its annotation names, required) of each field of a request dataclass but
    ``received_at``; worked out once per type, not per request."""
    hints = typing.get_type_hints(input_type)
    return tuple(
        (f, frozenset(typing.get_args(hints[f.name])) | {hints[f.name]},
         f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
        for f in dataclasses.fields(input_type) if f.name != "received_at"
    )


def job_response(response_class: Any, out: Any, received_at: float) -> Any:
    """A job's output dataclass -> its answer message, field by field by name (None: left unset)."""
    msg = response_class()
    for field in msg.DESCRIPTOR.fields:
        value = getattr(out, field.name, None)
        if value is None:
            continue
        if field.message_type is pb.Timings.DESCRIPTOR:
            msg.timings.CopyFrom(_timings(value, received_at))
        elif field.message_type is pb.Tensor.DESCRIPTOR:
            getattr(msg, field.name).CopyFrom(_tensor(value))
        elif field.is_repeated:
            getattr(msg, field.name).extend(value.tolist() if isinstance(value, np.ndarray) else value)
        else:
            setattr(msg, field.name, value)
    return msg


def _timings(t: Timings, received_at: float) -> pb.Timings:
    return pb.Timings(queue_s=t.queue_s, encode_s=t.encode_s, compute_s=t.compute_s, total_s=time.perf_counter() - received_at)


def plan_response(out: PlanOutput, received_at: float) -> pb.PlanResponse:
    p = out.plan
    return pb.PlanResponse(
        model=out.model, actions=_tensor(p.actions), total_cost=p.total_cost, goal_cost=p.goal_cost,
        novelty_cost=p.novelty_cost, novelty=p.novelty.tolist(), iterations=p.iterations,
        stop_reason=p.stop_reason, seed=p.seed, timings=_timings(out.timings, received_at),
        elites=None if p.elites is None else _tensor(p.elites),
    )


def model_info(info: ModelInfo) -> pb.ModelInfo:
    return pb.ModelInfo(**dataclasses.asdict(info))


# --- the service -----------------------------------------------------------------------------
class PlannerService(pb_grpc.PlannerServicer):
    """``wmvae.v1.Planner``: decode, call the engine, encode."""

    def __init__(self, engine: Engine, settings: ServerSettings, metrics: Metrics, executor: Executor | None = None) -> None:
        self.engine = engine
        self.settings = settings
        self.metrics = metrics
        self.executor = executor

    async def Plan(self, request: pb.PlanRequest, context: grpc.aio.ServicerContext) -> pb.PlanResponse:
        async def work(received: float) -> pb.PlanResponse:
            # Refusals that need no decoding come first: a full queue answers in milliseconds.
            fields = {k: _scalar(request, k) for k in PRECHECKED_PLAN_FIELDS if k != "planner_options"}
            self.engine.precheck_plan(request.model, {**fields, "planner_options": dict(request.planner_options) or None}, received)
            ticket = await self._offload(lambda: self.engine.submit_plan(plan_input(request, received)))
            out = await await_ticket(ticket, deadline_at=_deadline_at(request, received))
            return plan_response(out, received)

        return await self._handle("plan", request, context, work)

    def job_handler(self, method: str) -> Callable[[Any, grpc.aio.ServicerContext], Awaitable[Any]]:
        """The handler of job method ``method`` (``Rollout`` for the ``rollout`` job of
        :data:`server.jobs.JOBS`): request message -> the job's input, the engine, its output -> answer."""
        operation = job_operation(method)
        input_type = JOBS[operation].input_type
        response_class = getattr(pb, pb.DESCRIPTOR.services_by_name["Planner"].methods_by_name[method].output_type.name)

        async def handle(request: Any, context: grpc.aio.ServicerContext) -> Any:
            async def work(received: float) -> Any:
                self.engine.precheck_job(request.model)
                ticket = await self._offload(lambda: self.engine.submit_job(operation, job_input(input_type, request, received)))
                return job_response(response_class, await await_ticket(ticket, deadline_at=_deadline_at(request, received)), received)

            return await self._handle(operation, request, context, work)

        return handle

    async def Models(self, request: pb.ModelsRequest, context: grpc.aio.ServicerContext) -> pb.ModelsResponse:
        async def work(received: float) -> pb.ModelsResponse:
            limits = pb.ServerLimits(**public_limits(self.engine.settings, self.settings))
            return pb.ModelsResponse(models=[model_info(i) for i in self.engine.model_infos()], limits=limits)

        return await self._handle("models", request, context, work)

    async def _offload(self, fn: Callable[[], Any]) -> Any:
        return await asyncio.get_running_loop().run_in_executor(self.executor, fn)

    async def _handle(
        self, operation: str, request: Any, context: grpc.aio.ServicerContext, work: Callable[[float], Awaitable[Any]]
    ) -> Any:
        """Run ``work``, turning ServiceErrors into gRPC statuses; count the call under its real code."""
        received = time.perf_counter()
        code = Code.OK
        try:
            if isinstance(request, MalformedRequest):
                raise InvalidArgument("request", f"is not a valid {request.message_type} message ({request.error})")
            return await work(received)
        except ServiceError as exc:
            code = exc.code
            await abort(context, exc)
        except asyncio.CancelledError:
            # The gRPC deadline ends the call by cancelling it too: tell the two apart.
            left = context.time_remaining()
            code = Code.DEADLINE_EXCEEDED if left is not None and left <= 0 else Code.CANCELLED
            self.metrics.rejected.labels("deadline" if code is Code.DEADLINE_EXCEEDED else "cancelled").inc()
            raise
        except Exception as exc:
            code = Code.INTERNAL
            log.exception("unhandled error in gRPC %s", operation)
            await context.abort(grpc.StatusCode.INTERNAL, f"internal error: {type(exc).__name__}")
        finally:
            self.metrics.observe_request(operation, "grpc", code.value, time.perf_counter() - received)


@dataclass(frozen=True)
class MalformedRequest:
    """What the lenient deserializer hands the handler for bytes that are not the request message."""

    message_type: str
    error: str


def _lenient(message_class: Any) -> Callable[[bytes], Any]:
    """A request deserializer that returns MalformedRequest instead of raising (gRPC would answer UNKNOWN)."""

    def parse(data: bytes) -> Any:
        try:
            return message_class.FromString(data)
        except Exception as exc:  # DecodeError, and whatever else junk bytes provoke
            return MalformedRequest(message_class.DESCRIPTOR.full_name, clip(f"{type(exc).__name__}: {exc}", 200))

    return parse


def add_planner_service(service: PlannerService, server: grpc.aio.Server) -> None:
    """Register ``wmvae.v1.Planner`` as the generated code would, with lenient request parsing."""
    handlers = {}
    for method in pb.DESCRIPTOR.services_by_name["Planner"].methods:
        request_class, response_class = getattr(pb, method.input_type.name), getattr(pb, method.output_type.name)
        handler = service.job_handler(method.name) if job_operation(method.name) in JOBS else getattr(service, method.name)
        handlers[method.name] = grpc.unary_unary_rpc_method_handler(
            handler, request_deserializer=_lenient(request_class),
            response_serializer=response_class.SerializeToString,
        )
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE_NAME, handlers),))


def job_operation(method: str) -> str:
    """The job of a gRPC method name: ``Rollout`` -> ``rollout``, ``SomeThing`` -> ``some_thing``."""
    return "".join(f"_{c.lower()}" if c.isupper() else c for c in method).lstrip("_")


def _deadline_at(request: Any, received: float) -> float | None:
    # Only reached after the engine accepted the request, so deadline_s is valid here.
    return received + request.deadline_s if request.HasField("deadline_s") else None


async def abort(context: grpc.aio.ServicerContext, exc: ServiceError) -> None:
    """End the call with the error's status code, message and trailing metadata."""
    metadata: list[tuple[str, str]] = []
    if exc.field:
        metadata.append(("wmvae-field", exc.field))
    if exc.retry_after_s is not None:
        metadata.append(("retry-after", retry_after_header(exc.retry_after_s)))
        metadata.append(("grpc-retry-pushback-ms", str(int(exc.retry_after_s * 1000))))
    if metadata:
        context.set_trailing_metadata(tuple(metadata))
    await context.abort(getattr(grpc.StatusCode, exc.code.value), exc.message)


class TokenInterceptor(grpc.aio.ServerInterceptor):
    """Demands ``authorization: Bearer <token>`` metadata on every call but health and reflection."""

    def __init__(self, token: str, metrics: Metrics) -> None:
        self._expected = token.encode()
        self._metrics = metrics

        async def deny(request: Any, context: grpc.aio.ServicerContext) -> None:
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, "missing or wrong bearer token (authorization: Bearer <token>)")

        self._deny = grpc.unary_unary_rpc_method_handler(deny)

    async def intercept_service(self, continuation: Callable, details: grpc.HandlerCallDetails) -> Any:
        if details.method.startswith(OPEN_METHOD_PREFIXES) or self._authorized(details.invocation_metadata or ()):
            return await continuation(details)
        operation = details.method.rsplit("/", 1)[-1].lower()
        self._metrics.observe_request(operation, "grpc", Code.UNAUTHENTICATED.value, 0.0)
        return self._deny

    def _authorized(self, metadata: Any) -> bool:
        for key, value in metadata:
            if key == "authorization" and isinstance(value, str):
                return bearer_matches(value, self._expected)
        return False


@dataclass
class GrpcServer:
    """A built (not yet started) gRPC server and what the runtime needs of it."""

    server: grpc.aio.Server
    port: int
    health: HealthServicer

    async def set_serving(self, serving: bool) -> None:
        status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ("", SERVICE_NAME):
            await self.health.set(name, status)


def create_grpc_server(
    engine: Engine, settings: ServerSettings, metrics: Metrics | None = None, executor: Executor | None = None,
    max_connections: int = 1024,
) -> GrpcServer:
    """Build the gRPC server on ``settings.host:settings.grpc_port`` (call in the loop that will run it)."""
    metrics = metrics or engine.metrics
    interceptors = [TokenInterceptor(settings.token, metrics)] if settings.token else []
    server = grpc.aio.server(
        interceptors=interceptors,
        maximum_concurrent_rpcs=settings.max_concurrent_rpcs,
        options=[
            ("grpc.max_receive_message_length", settings.max_body_bytes),
            # Connections that never finish the HTTP/2 handshake, idle ones, and more than the
            # cap are closed, so that idle or slow clients cannot use up file descriptors.
            ("grpc.server_handshake_timeout_ms", int(settings.request_timeout_s * 1000)),
            ("grpc.max_connection_idle_ms", int(settings.keep_alive_timeout_s * 60_000)),
            ("grpc.max_allowed_incoming_connections", max_connections),
            # Off: two servers must not share a port silently (a busy port is an error).
            ("grpc.so_reuseport", 0),
        ],
    )
    add_planner_service(PlannerService(engine, settings, metrics, executor), server)
    health = HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health, server)
    reflection.enable_server_reflection((SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME), server)
    address = f"{_host_for_grpc(settings.host)}:{settings.grpc_port}"
    try:
        port = server.add_insecure_port(address)
    except RuntimeError as exc:
        raise RuntimeError(f"cannot bind gRPC to {address}: {exc}") from None
    if port == 0:
        raise RuntimeError(f"cannot bind gRPC to {address} (in use?)")
    return GrpcServer(server=server, port=port, health=health)


def _host_for_grpc(host: str) -> str:
    return f"[{host}]" if ":" in host and not host.startswith("[") else host
