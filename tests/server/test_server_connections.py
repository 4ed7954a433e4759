"""Connection floods on loopback: idle and slowloris connections are timed out, the cap holds,
and the health checks of both transports keep answering meanwhile."""

from __future__ import annotations

import socket
import threading
import time

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from server.connections import HTTP_PARSERS, guarded_protocol
from server.runtime import PlannerServer
from server.settings import ServerSettings
from server_testkit import make_engine

pytestmark = pytest.mark.integration
IDLE = 150
SLOW = 50


def _open(port: int, count: int) -> list[socket.socket]:
    socks = []
    for _ in range(count):
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
        socks.append(s)
    return socks


def _closed_by_server(s: socket.socket, timeout_s: float) -> bool:
    """Whether the server closes ``s`` within ``timeout_s`` (whatever it sends first, e.g. gRPC's SETTINGS and GOAWAY)."""
    end = time.monotonic() + timeout_s
    try:
        while time.monotonic() < end:
            s.settimeout(max(0.01, end - time.monotonic()))
            if s.recv(4096) == b"":
                return True
    except ConnectionResetError:
        return True
    except socket.timeout:
        return False
    return False


@pytest.fixture(params=HTTP_PARSERS)
def server(world_model, request):
    engine = make_engine(world_model)
    settings = ServerSettings(http_port=0, grpc_port=0, request_timeout_s=1.5, keep_alive_timeout_s=1.0, max_connections=1024,
                              http_parser=request.param)
    srv = PlannerServer(engine, settings).start_background()
    yield srv
    srv.stop_background()
    engine.close(drain=False)


def test_idle_and_slowloris_connections_are_closed_while_health_checks_answer(server):
    idle = _open(server.http_port, IDLE) + _open(server.grpc_port, IDLE)
    slow = _open(server.http_port, SLOW)
    stop = threading.Event()

    def trickle() -> None:  # one byte of headers or body at a time, never finishing
        request = b"POST /v1/plan HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\nContent-Length: 999\r\n\r\n{"
        for i in range(len(request) * 10):
            if stop.is_set():
                return
            for s in slow:
                try:
                    s.send(request[i % len(request) : i % len(request) + 1] if i < len(request) else b" ")
                except OSError:
                    pass
            time.sleep(0.1)

    trickler = threading.Thread(target=trickle, daemon=True)
    trickler.start()
    try:
        latencies = []
        with grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}") as ch:
            health = health_pb2_grpc.HealthStub(ch)
            for _ in range(20):
                t0 = time.perf_counter()
                assert httpx.get(f"http://127.0.0.1:{server.http_port}/healthz", timeout=5).status_code == 200
                latencies.append(time.perf_counter() - t0)
                reply = health.Check(health_pb2.HealthCheckRequest(service=""), timeout=5)
                assert reply.status == health_pb2.HealthCheckResponse.SERVING
        latencies.sort()
        assert latencies[-1] < 1.0  # p99 well under 100 ms on a quiet machine; bounded for a busy CI
        # Past the read deadline, the server has closed every HTTP connection that sent no
        # complete request, trickling or not.
        http_idle = idle[:IDLE]
        assert all(_closed_by_server(s, 5.0) for s in http_idle + slow)
        # gRPC closes connections that never complete the HTTP/2 handshake.
        assert all(_closed_by_server(s, 5.0) for s in idle[IDLE:])
        closed = server.engine.metrics.connections_closed.labels("http", "read_timeout")._value.get()
        assert closed >= IDLE + SLOW
    finally:
        stop.set()
        for s in idle + slow:
            s.close()


@pytest.mark.parametrize("parser", HTTP_PARSERS)
def test_over_the_cap_a_new_connection_evicts_the_oldest_idle_one(world_model, parser):
    engine = make_engine(world_model)
    settings = ServerSettings(http_port=0, grpc_port=0, request_timeout_s=30.0, max_connections=20, http_parser=parser)
    server = PlannerServer(engine, settings).start_background()
    try:
        held = _open(server.http_port, 20)
        time.sleep(0.2)  # let the server register them all, oldest first
        # The cap is full of idle connections, and a health probe is still answered.
        assert _healthz_ok(server.http_port)
        assert _closed_by_server(held[0], 5.0)  # the oldest made room
        assert server.engine.metrics.connections_closed.labels("http", "evicted")._value.get() >= 1
        for s in held:
            s.close()
    finally:
        server.stop_background()
        engine.close(drain=False)


def _healthz_ok(port: int) -> bool:
    try:
        return httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


def test_a_kept_alive_connection_serves_several_requests_and_then_times_out(server):
    with socket.create_connection(("127.0.0.1", server.http_port), timeout=5) as s:
        for _ in range(3):
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\n\r\n")
            s.settimeout(5)
            data = b""
            while not data.endswith(b'{"status":"ok"}'):
                chunk = s.recv(4096)
                assert chunk, data
                data += chunk
            assert data.startswith(b"HTTP/1.1 200"), data[:100]
        assert _closed_by_server(s, 5.0)  # keep-alive timeout of 1 s


def test_the_default_caps_give_grpc_which_cannot_evict_the_larger_share():
    from server.connections import FD_RESERVE, MAX_CONNECTIONS_CAP, default_max_connections

    http, grpc_cap = default_max_connections(1024)
    assert (http, grpc_cap) == (192, 576) and http + grpc_cap == 1024 - FD_RESERVE
    assert default_max_connections(200) == (64, 64)  # a floor, whatever the limit
    assert default_max_connections(1_000_000) == (MAX_CONNECTIONS_CAP, MAX_CONNECTIONS_CAP)


def test_an_unknown_or_missing_http_parser_is_a_clear_error(monkeypatch):
    import server.connections as connections

    with pytest.raises(ValueError, match="--http-parser: 'picohttp' is not one of httptools, h11"):
        guarded_protocol(1.0, 8, parser="picohttp")
    monkeypatch.setattr(connections, "HttpToolsProtocol", None)
    assert connections.default_http_parser() == "h11"
    with pytest.raises(ValueError, match="httptools package is not installed"):
        guarded_protocol(1.0, 8, parser="httptools")
