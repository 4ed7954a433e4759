"""Both transports over one engine, in one asyncio loop.

The event loop runs the uvicorn HTTP server and the grpc.aio server side by side; the
engine's worker thread does all model work, and a small thread pool decodes requests
(base64, PNG) off the loop. Signals belong to the runtime, not to uvicorn: on SIGTERM or
Ctrl-C it stops taking requests (``/readyz`` and the gRPC health service turn NOT_SERVING,
new requests get 503 / UNAVAILABLE), lets the queued and running ones finish (up to
``drain_timeout_s``), then closes both servers. A second signal skips the wait.

:class:`PlannerServer` is used by ``wmvae serve`` (:meth:`PlannerServer.serve_signals`) and,
in a background thread, by the tests and the benchmark (:meth:`PlannerServer.start_background`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Iterator

import uvicorn

from server.connections import default_max_connections, guarded_protocol, install_accept_error_filter, raise_open_file_limit
from server.engine import Engine
from server.errors import Unavailable
from server.grpc_service import GrpcServer, create_grpc_server
from server.http_app import create_app
from server.settings import ServerSettings

log = logging.getLogger(__name__)


class _Uvicorn(uvicorn.Server):
    """uvicorn without its own signal handling (the runtime drains the engine first)."""

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        yield

    def install_signal_handlers(self) -> None:  # older uvicorn versions
        return None


class PlannerServer:
    """An engine served over HTTP and gRPC.

    Args:
        engine: a started (and usually warmed-up) engine.
        settings: host, ports (0 picks free ones), token, body limit, drain timeout.
        access_log: log every HTTP request (uvicorn's access log).
    """

    def __init__(self, engine: Engine, settings: ServerSettings, *, access_log: bool = False) -> None:
        self.engine = engine
        self.settings = settings
        self.access_log = access_log
        self.http_port: int | None = None
        self.grpc_port: int | None = None
        # One small decode pool for both transports: its size bounds the images decoded at once.
        self._executor = ThreadPoolExecutor(max_workers=engine.settings.decode_threads, thread_name_prefix="wmvae-decode")
        self._http: _Uvicorn | None = None
        self._http_task: asyncio.Task | None = None
        self._grpc: GrpcServer | None = None
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None

    # --- in the loop ----------------------------------------------------------------------------
    async def start(self) -> None:
        """Bind and start both servers; returns once both listen."""
        self._loop = asyncio.get_running_loop()
        self._loop.set_default_executor(self._executor)
        install_accept_error_filter(self._loop)
        if self.settings.max_connections:
            http_connections = grpc_connections = self.settings.max_connections
        else:
            http_connections, grpc_connections = default_max_connections(raise_open_file_limit())
        self._stop = asyncio.Event()
        self._grpc = create_grpc_server(self.engine, self.settings, executor=self._executor, max_connections=grpc_connections)
        self.grpc_port = self._grpc.port
        await self._grpc.server.start()
        await self._grpc.set_serving(self.engine.ready)
        config = uvicorn.Config(
            create_app(self.engine, self.settings, executor=self._executor), host=self.settings.host, port=self.settings.http_port,
            log_config=None, access_log=self.access_log, lifespan="off", timeout_graceful_shutdown=5,
            timeout_keep_alive=self.settings.keep_alive_timeout_s,
            http=guarded_protocol(self.settings.request_timeout_s, http_connections, self._count_closed, self.settings.http_parser),
        )
        self._http = _Uvicorn(config)
        self._http_task = asyncio.create_task(self._http.serve(), name="wmvae-http")
        while not self._http.started:
            if self._http_task.done():  # bind failed: uvicorn logs why and exits
                await self._grpc.server.stop(None)
                raise RuntimeError(f"cannot start HTTP on {self.settings.host}:{self.settings.http_port} (in use?)")
            await asyncio.sleep(0.01)
        self.http_port = self._http.servers[0].sockets[0].getsockname()[1]

    def _count_closed(self, reason: str) -> None:
        self.engine.metrics.connections_closed.labels("http", reason).inc()

    async def wait_stopped(self) -> None:
        """Block until :meth:`request_stop` (or a signal) asks to stop, then drain and close."""
        assert self._stop is not None
        await self._stop.wait()
        await self.shutdown()

    def request_stop(self) -> None:
        """Ask the server to drain and stop (thread-safe); a second call skips the drain."""
        loop = self._loop
        if loop is None or self._stop is None:
            return
        if self._stop.is_set():
            self.engine.cancel_all(Unavailable("the server is shutting down"))
        else:
            loop.call_soon_threadsafe(self._stop.set)

    async def shutdown(self) -> None:
        """Drain the engine, then close gRPC and HTTP."""
        assert self._grpc is not None and self._http is not None and self._http_task is not None
        await self._grpc.set_serving(False)
        loop = asyncio.get_running_loop()
        pending = self.engine.in_flight()
        if pending:
            log.info("draining %d request(s) (up to %g s)", pending, self.settings.drain_timeout_s)
        drained = await loop.run_in_executor(None, lambda: self.engine.close(drain=True, timeout_s=self.settings.drain_timeout_s))
        if not drained:
            log.warning("drain timed out: the remaining requests were ended with UNAVAILABLE")
        # The answers of the drained requests are on their way out: give them a moment.
        await self._grpc.server.stop(grace=2.0)
        self._http.should_exit = True
        await self._http_task
        self._executor.shutdown(wait=False, cancel_futures=True)
        log.info("server stopped")

    async def serve_signals(self) -> None:
        """After :meth:`start`: serve until SIGINT / SIGTERM, drain, return when closed."""
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):  # not the main thread / Windows
                loop.add_signal_handler(sig, self._on_signal, sig)
        try:
            await self.wait_stopped()
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(NotImplementedError, RuntimeError):
                    loop.remove_signal_handler(sig)

    def _on_signal(self, sig: int) -> None:
        log.info("%s received: %s", signal.Signals(sig).name, "stopping now" if self._stop.is_set() else "draining")
        self.request_stop()

    # --- from another thread (tests, benchmark) ------------------------------------------------------
    def start_background(self, timeout_s: float = 30.0) -> "PlannerServer":
        """Run the servers in a daemon thread with its own loop; returns once both listen."""
        started = threading.Event()
        failure: list[BaseException] = []

        async def main() -> None:
            try:
                await self.start()
            except BaseException as exc:  # reported to the caller below
                failure.append(exc)
                started.set()
                return
            started.set()
            await self.wait_stopped()

        self._thread = threading.Thread(target=lambda: asyncio.run(main()), name="wmvae-server", daemon=True)
        self._thread.start()
        if not started.wait(timeout_s):
            raise RuntimeError(f"the server did not start within {timeout_s} s")
        if failure:
            raise failure[0]
        return self

    def stop_background(self, timeout_s: float = 60.0) -> None:
        """Drain and stop a server started with :meth:`start_background`."""
        self.request_stop()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise RuntimeError(f"the server did not stop within {timeout_s} s")
