"""The gRPC transport of :class:`client.PlannerClient` (service ``wmvae.v1.Planner``).

The generated message classes come from ``protos/grpc_gen`` (regenerated from
``protos/wmvae/v1/planner.proto``); they import only grpc and protobuf, never the
server's engine or torch. Readiness uses the standard ``grpc.health.v1`` service.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import grpc
import numpy as np

from client.base import DEFAULT_CONNECT_TIMEOUT_S, DEFAULT_TIMEOUT_S, EncodedState, Fields, Matrix, PlannerClient
from client.codec import latent_from_bytes, latent_to_bytes
from client.errors import PlannerError, PlannerTimeout, ProtocolError, ServerUnavailable
from client.results import HealthStatus, ModelInfo, Timings
from client.retry import RetryPolicy, parse_retry_after
from client.wire import SERVER_TIMING_KEYS, model_info_from_dict
from protos.grpc_gen import planner_pb2 as pb
from protos.grpc_gen import planner_pb2_grpc as pb_grpc

SERVICE_NAME = "wmvae.v1.Planner"
MAX_MESSAGE_BYTES = 64 * 1024 * 1024

# gRPC status -> the HTTP status that means the same, so that callers handle one number.
HTTP_STATUS: dict[grpc.StatusCode, int] = {
    # 422 as the HTTP app answers a request that fails validation.
    grpc.StatusCode.INVALID_ARGUMENT: 422,
    grpc.StatusCode.FAILED_PRECONDITION: 400,
    grpc.StatusCode.OUT_OF_RANGE: 422,
    grpc.StatusCode.UNAUTHENTICATED: 401,
    grpc.StatusCode.PERMISSION_DENIED: 403,
    grpc.StatusCode.NOT_FOUND: 404,
    grpc.StatusCode.ABORTED: 409,
    grpc.StatusCode.ALREADY_EXISTS: 409,
    grpc.StatusCode.RESOURCE_EXHAUSTED: 429,
    grpc.StatusCode.CANCELLED: 499,
    grpc.StatusCode.UNKNOWN: 500,
    grpc.StatusCode.INTERNAL: 500,
    grpc.StatusCode.DATA_LOSS: 500,
    grpc.StatusCode.UNIMPLEMENTED: 501,
    grpc.StatusCode.UNAVAILABLE: 503,
    grpc.StatusCode.DEADLINE_EXCEEDED: 504,
}
RETRYABLE = (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.RESOURCE_EXHAUSTED)
# Details of an UNAVAILABLE that gRPC itself raised because nothing listens at the target.
_CONNECT_FAILURE_MARKERS = ("failed to connect", "connection refused", "dns resolution failed", "connect failed", "no address")


class GrpcPlannerClient(PlannerClient):
    """:class:`PlannerClient` over gRPC on one shared, thread-safe channel.

    ``url`` is ``grpc://host:port`` (or a bare ``host:port``); ``token`` is sent as
    ``authorization: Bearer TOKEN`` metadata when the server requires one.
    """

    def __init__(
        self,
        url: str,
        *,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
        retry: RetryPolicy | None = None,
        options: list[tuple[str, Any]] | None = None,
        token: str | None = None,
    ) -> None:
        target = url.split("://", 1)[1] if "://" in url else url
        super().__init__(f"grpc://{target.rstrip('/')}", timeout_s=timeout_s, retry=retry)
        self.target = target.rstrip("/")
        self.connect_timeout_s = float(connect_timeout_s)
        opts = [
            ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
            # gRPC's own retry machinery would hide attempts from our backoff and Retry-After.
            ("grpc.enable_retries", 0),
            *(options or []),
        ]
        self._channel = grpc.insecure_channel(self.target, options=opts)
        self._stub = pb_grpc.PlannerStub(self._channel)
        self._metadata = (("authorization", f"Bearer {token}"),) if token else None

    # ------------------------------------------------------------------ the verbs
    def _send(self, operation: str, fields: Fields, timeout_s: float | None) -> tuple[Fields, Timings]:
        method = "".join(part.capitalize() for part in operation.split("_"))
        req = getattr(pb, f"{method}Request")()
        for name, value in fields.items():
            if value is None:
                continue
            if isinstance(value, EncodedState):
                _set_state(req, name, value)
            elif isinstance(value, (Matrix, np.ndarray)):
                getattr(req, name).CopyFrom(_tensor_pb(value.array if isinstance(value, Matrix) else value))
            elif isinstance(value, list):
                getattr(req, name).extend(value)
            elif isinstance(value, dict):
                getattr(req, name).update(value)
            else:
                setattr(req, name, value)
        resp, timings = self._call(getattr(self._stub, method), req, timeout_s, operation)
        return _answer_fields(resp, operation), timings

    def models(self, *, timeout_s: float | None = None) -> list[ModelInfo]:
        resp, _ = self._call(self._stub.Models, pb.ModelsRequest(), timeout_s, "models")
        # Every field by its proto name, as the JSON answer has them: one parser for both wires.
        return [
            model_info_from_dict({f.name: list(getattr(m, f.name)) if f.is_repeated else getattr(m, f.name) for f in m.DESCRIPTOR.fields})
            for m in resp.models
        ]

    def health(self, *, timeout_s: float | None = None) -> HealthStatus:
        # Imported here: only health checks need grpcio-health-checking.
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        stub = health_pb2_grpc.HealthStub(self._channel)
        timeout = timeout_s or 5.0
        status: dict[str, str] = {}
        for service in ("", SERVICE_NAME):
            try:
                resp = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=timeout, wait_for_ready=False)
                status[service or "server"] = health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)
            except grpc.RpcError as exc:
                code = exc.code()
                if code in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED) and not status:
                    return HealthStatus(live=False, ready=False, detail={"error": exc.details() or code.name})
                status[service or "server"] = code.name
        live = bool(status)
        ready = status.get(SERVICE_NAME) == "SERVING" or (status.get("server") == "SERVING" and status.get(SERVICE_NAME) == "NOT_FOUND")
        return HealthStatus(live=live, ready=ready, detail=status)

    def close(self) -> None:
        self._channel.close()

    # ------------------------------------------------------------------ plumbing
    def _call(self, method: Callable, request: Any, timeout_s: float | None, op: str) -> tuple[Any, Timings]:
        timeout = self.timeout_s if timeout_s is None else float(timeout_s)
        started: list[float] = [0.0]

        def once() -> Any:
            started[0] = time.perf_counter()
            try:
                return method(request, timeout=timeout, metadata=self._metadata)
            except grpc.RpcError as exc:
                raise self._error(exc, timeout, op) from None

        resp, waited, attempts = self._with_retries(once)
        timings = Timings(round_trip_s=time.perf_counter() - started[0], retry_wait_s=waited, attempts=attempts)
        if "timings" in resp.DESCRIPTOR.fields_by_name and resp.HasField("timings"):
            timings.server = {k: float(getattr(resp.timings, k)) for k in SERVER_TIMING_KEYS}
            timings.server_total_s = timings.server["total_s"]
        return resp, timings

    def _error(self, exc: grpc.RpcError, timeout: float, op: str) -> Exception:
        code = exc.code() if hasattr(exc, "code") else grpc.StatusCode.UNKNOWN
        details = (exc.details() if hasattr(exc, "details") else "") or ""
        if code == grpc.StatusCode.DEADLINE_EXCEEDED:
            return PlannerTimeout(self.url, timeout, op)
        if code == grpc.StatusCode.UNAVAILABLE and any(m in details.lower() for m in _CONNECT_FAILURE_MARKERS):
            return ServerUnavailable(self.url, details)
        meta = {}
        try:
            meta = {k.lower(): v for k, v in (exc.trailing_metadata() or ())}
        except Exception:  # noqa: BLE001 - an RpcError without metadata is still an error to report
            pass
        retry_after = parse_retry_after(meta.get("retry-after"))
        try:
            # The pushback is in milliseconds, the Retry-After rounded up to whole seconds.
            retry_after = float(meta["grpc-retry-pushback-ms"]) / 1000.0
        except (KeyError, ValueError):
            pass
        field = meta.get("wmvae-field", "")
        message = details or code.name
        status = HTTP_STATUS.get(code, 500)
        if code == grpc.StatusCode.RESOURCE_EXHAUSTED and retry_after is None and "larger than" in details.lower():
            # gRPC's own "message larger than max": too large, not overloaded; 413 as over
            # HTTP, so that it is not retried.
            status = 413
        if field and field not in message:
            message = f"{message} (field {field})"
        return PlannerError(status, message, code=code.name, url=self.url, retry_after_s=retry_after)


def _set_state(req: Any, prefix: str, state: EncodedState) -> None:
    if state.kind == "image":
        setattr(req, f"{prefix}_image", state.data)
    else:
        getattr(req, f"{prefix}_latent").CopyFrom(pb.Tensor(shape=list(state.shape), data=state.data, dtype="float32"))


def _tensor_pb(array: np.ndarray) -> Any:
    data, shape = latent_to_bytes(np.asarray(array, dtype=np.float32))
    return pb.Tensor(shape=shape, data=data, dtype="float32")


def _answer_fields(msg: Any, op: str) -> Fields:
    """An answer message as fields: tensors as arrays (an unset one left out), repeated fields
    as lists, maps as dicts; the timings are the transport's (see ``_call``)."""
    out: Fields = {}
    for f in msg.DESCRIPTOR.fields:
        value = getattr(msg, f.name)
        if f.message_type is pb.Tensor.DESCRIPTOR:
            if msg.HasField(f.name) and value.shape:
                out[f.name] = _tensor_np(value, f"{op}.{f.name}")
        elif f.message_type is not None and f.message_type.GetOptions().map_entry:
            out[f.name] = dict(value)
        elif f.is_repeated:
            out[f.name] = list(value)
        elif f.message_type is None:
            out[f.name] = value
    return out


def _tensor_np(t: Any, what: str) -> np.ndarray:
    if t.dtype not in ("", "float32"):
        raise ProtocolError(f"{what}: unsupported dtype {t.dtype!r} (float32 only)")
    return latent_from_bytes(t.data, list(t.shape), what)
