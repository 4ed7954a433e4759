"""The HTTP transport of :class:`client.PlannerClient` (httpx, JSON bodies).

Wire format (the server's ``server/README.md`` is the reference): images are base64 PNG
strings, latents ``{data: base64 little-endian float32, shape}``, actions nested lists in
scene units. Errors come back as a JSON body whose message the client surfaces in
:class:`client.PlannerError`.
"""

from __future__ import annotations

import time
from typing import Any

import httpx

from client import wire
from client.base import DEFAULT_CONNECT_TIMEOUT_S, DEFAULT_TIMEOUT_S, Fields, PlannerClient
from client.errors import ClientError, PlannerError, PlannerTimeout, ProtocolError, ServerUnavailable
from client.results import HealthStatus, ModelInfo, Timings
from client.retry import RetryPolicy, parse_retry_after


class HttpPlannerClient(PlannerClient):
    """:class:`PlannerClient` over HTTP/1.1 with a pooled, thread-safe ``httpx.Client``.

    ``transport`` is passed to httpx (e.g. ``httpx.ASGITransport`` is async-only, so tests
    use ``httpx.WSGITransport`` or a live loopback server); ``headers`` are sent with every
    request, ``token`` as ``authorization: Bearer TOKEN``.
    """

    def __init__(
        self,
        url: str,
        *,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
        retry: RetryPolicy | None = None,
        max_connections: int = 32,
        transport: httpx.BaseTransport | None = None,
        headers: dict[str, str] | None = None,
        token: str | None = None,
    ) -> None:
        super().__init__(url.rstrip("/"), timeout_s=timeout_s, retry=retry)
        self.connect_timeout_s = float(connect_timeout_s)
        self._http = httpx.Client(
            base_url=self.url,
            timeout=httpx.Timeout(self.timeout_s, connect=self.connect_timeout_s),
            limits=httpx.Limits(max_connections=max_connections, max_keepalive_connections=max_connections),
            transport=transport,
            headers={"accept": "application/json", **({"authorization": f"Bearer {token}"} if token else {}), **(headers or {})},
        )

    # ------------------------------------------------------------------ the verbs
    def _send(self, operation: str, fields: Fields, timeout_s: float | None) -> tuple[Fields, Timings]:
        body = wire.json_body(fields, deadline_s=wire.deadline_for(self._timeout(timeout_s)))
        data, timings = self._request("POST", f"/v1/{operation}", body, timeout_s, operation)
        return wire.answer_fields(data, operation), timings

    def models(self, *, timeout_s: float | None = None) -> list[ModelInfo]:
        data, _ = self._request("GET", wire.HTTP_MODELS, None, timeout_s, "models")
        return wire.models_from_json(data)

    def health(self, *, timeout_s: float | None = None) -> HealthStatus:
        timeout = httpx.Timeout(timeout_s or 5.0, connect=min(self.connect_timeout_s, timeout_s or 5.0))
        live = self._probe(wire.HTTP_HEALTH, timeout)
        if live is None:
            return HealthStatus(live=False, ready=False)
        ready = self._probe(wire.HTTP_READY, timeout)
        detail = {"healthz": live[1], "readyz": ready[1] if ready else None}
        return HealthStatus(live=live[0], ready=bool(ready and ready[0]), detail=detail)

    def close(self) -> None:
        self._http.close()

    # ------------------------------------------------------------------ plumbing
    def _timeout(self, timeout_s: float | None) -> float:
        return self.timeout_s if timeout_s is None else float(timeout_s)

    def _probe(self, path: str, timeout: httpx.Timeout) -> tuple[bool, Any] | None:
        """(status is 2xx, body) of a GET, None when nothing answers; raises ServerUnavailable never."""
        try:
            response = self._http.get(path, timeout=timeout)
        except (httpx.TransportError, httpx.TimeoutException):
            return None
        try:
            body: Any = response.json()
        except ValueError:
            body = response.text
        return response.is_success, body

    def _request(self, method: str, path: str, body: dict | None, timeout_s: float | None, op: str) -> tuple[dict, Timings]:
        timeout = self.timeout_s if timeout_s is None else float(timeout_s)
        url = f"{self.url}{path}"
        started: list[float] = [0.0]

        def once() -> httpx.Response:
            started[0] = time.perf_counter()
            try:
                response = self._http.request(
                    method, path, json=body, timeout=httpx.Timeout(timeout, connect=min(self.connect_timeout_s, timeout))
                )
            except httpx.TimeoutException as exc:
                if isinstance(exc, httpx.ConnectTimeout):
                    raise ServerUnavailable(url, f"connect timed out after {min(self.connect_timeout_s, timeout):g} s") from exc
                raise PlannerTimeout(url, timeout, op) from exc
            except httpx.TransportError as exc:
                raise ServerUnavailable(url, _reason(exc)) from exc
            if response.is_success:
                return response
            raise _error_from_response(response, url)

        response, waited, attempts = self._with_retries(once)
        round_trip = time.perf_counter() - started[0]
        try:
            data = response.json()
        except ValueError as exc:
            raise ProtocolError(f"{op}: the server at {url} answered with non-JSON content: {response.text[:200]!r}") from exc
        if not isinstance(data, (dict, list)):
            raise ProtocolError(f"{op}: expected a JSON object from {url}, got {type(data).__name__}")
        timings = Timings(round_trip_s=round_trip, retry_wait_s=waited, attempts=attempts)
        if isinstance(data, dict):
            wire.fill_server_timings(timings, data.get("timings"))
        return data, timings  # type: ignore[return-value]


def _reason(exc: BaseException) -> str:
    # httpx wraps the OS error; its innermost message ("[Errno 111] Connection refused") is
    # the useful one.
    inner: BaseException = exc
    while inner.__cause__ is not None or inner.__context__ is not None:
        inner = inner.__cause__ or inner.__context__  # type: ignore[assignment]
    text = str(inner) or str(exc) or type(exc).__name__
    return text


def _error_from_response(response: httpx.Response, url: str) -> PlannerError:
    """A PlannerError carrying the server's own message from any of the usual error bodies."""
    code = ""
    retry_after = parse_retry_after(response.headers.get("retry-after"))
    message = response.reason_phrase or "error"
    try:
        body = response.json()
    except ValueError:
        body = None
        if response.text.strip():
            message = response.text.strip()[:500]
    if isinstance(body, dict):
        err = body.get("error", body)
        if isinstance(err, dict):
            code = str(err.get("code", "") or "")
            detail = err.get("message", err.get("detail", message))
            if err.get("field") and str(err["field"]) not in str(detail):
                detail = f"{err['field']}: {detail}"
            # The body's retry_after_s is exact; the header is rounded up to whole seconds.
            if isinstance(err.get("retry_after_s"), (int, float)):
                retry_after = float(err["retry_after_s"])
        else:
            detail = err
        if isinstance(detail, list):  # FastAPI validation errors: a list of {loc, msg}
            detail = "; ".join(
                f"{'.'.join(str(p) for p in d.get('loc', []))}: {d.get('msg', d)}" if isinstance(d, dict) else str(d) for d in detail
            )
        message = str(detail)
    from_gateway = not (isinstance(body, dict) and isinstance(body.get("error"), dict))
    return PlannerError(response.status_code, message, code=code, url=url, retry_after_s=retry_after, from_gateway=from_gateway)


__all__ = ["HttpPlannerClient", "ClientError"]
