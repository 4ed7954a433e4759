"""``wmvae serve --ray``: the HTTP API as a Ray Serve application of engine replicas.

    wmvae serve --checkpoint runs/granular --ray HEAD:6379 --ray-replicas 2 --http-port 8000
    wmvae serve --checkpoint runs/granular --ray --ray-replicas 1 --ray-max-replicas 4   # autoscaling

Each replica is one process of the cluster that loads the checkpoints and runs one engine with
its own continuous batching, behind the same FastAPI app as ``wmvae serve`` (so the routes, the
OpenAPI document, the token auth, the host allowlist and the body limit are unchanged, and the
client works as it is). Ray Serve's proxy listens on ``--host:--http-port`` and routes each
request to a replica; with ``--ray-max-replicas`` it adds and removes replicas to keep about
``--ray-target-requests`` requests in flight per replica. A replica that dies is restarted by
Ray Serve; requests it held fail, and the client's retries resend them.

What Ray Serve does not give: gRPC (it serves gRPC only from deployments that implement each
method themselves, not an existing ``grpc.aio`` servicer with its interceptors and the standard
health and reflection services: use ``wmvae serve`` per machine for gRPC), and the connection caps
and read deadlines of ``server/connections.py`` (the proxy is Ray's).

``/metrics`` speaks for every replica through the one URL: each replica publishes its own
Prometheus text every :data:`PUBLISH_EVERY_S` seconds to a small named actor (:class:`MetricsBoard`,
started with the application), and whichever replica a scrape reaches answers with all of them,
each sample labelled ``replica="<node>:<pid>"`` (the name the ``X-Replica`` header of every
answer carries too). The answering replica's own figures are current, the others' at most that
old; a replica that stopped publishing drops out after :data:`STALE_AFTER_S`.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any, Callable

from server.cli import checkpoint_dirs
from server.metrics import merge_expositions
from wmvae.checkpoint import CONFIG_FILE
from wmvae.cluster import connect_ray

log = logging.getLogger("server")

APP_NAME = "wmvae"
REPLICA_HEADER = "X-Replica"
BOARD_NAME = "wmvae-metrics-board"
BOARD_NAMESPACE = "wmvae"
PUBLISH_EVERY_S = 1.0
STALE_AFTER_S = 10.0
BOARD_TIMEOUT_S = 5.0


class MetricsBoard:
    """A Ray actor: the latest Prometheus text of each replica, for one ``/metrics`` over all."""

    def __init__(self) -> None:
        self._texts: dict[str, tuple[float, bytes]] = {}

    def put(self, replica: str, text: bytes) -> None:
        self._texts[replica] = (time.monotonic(), text)

    def texts(self) -> dict[str, bytes]:
        """Each replica's text, without those that stopped publishing (:data:`STALE_AFTER_S`)."""
        now = time.monotonic()
        self._texts = {r: (t, text) for r, (t, text) in self._texts.items() if now - t <= STALE_AFTER_S}
        return {r: text for r, (_, text) in self._texts.items()}


class ReplicaMetrics:
    """One replica's side of the board: publishes its own text, answers scrapes with everyone's."""

    def __init__(self, replica: str, render: Callable[[], bytes]) -> None:
        self.replica = replica
        self.render = render
        self._handle: Any = None
        threading.Thread(target=self._publish_forever, name="metrics-publisher", daemon=True).start()

    def _board(self) -> Any:
        """The board's handle, looked up once (and again after a failure)."""
        if self._handle is None:
            import ray

            self._handle = ray.get_actor(BOARD_NAME, namespace=BOARD_NAMESPACE)
        return self._handle

    def _publish_forever(self) -> None:
        while True:
            try:
                self._board().put.remote(self.replica, self.render())
            except Exception as exc:  # noqa: BLE001 - the board is gone or not up yet: scrapes fall back
                self._handle = None
                log.debug("metrics board: %s", exc)
            time.sleep(PUBLISH_EVERY_S)

    def exposition(self) -> bytes:
        """Every replica's metrics, each sample labelled with its replica (this one's own if the board is gone)."""
        import ray

        own = self.render()
        try:
            texts = ray.get(self._board().texts.remote(), timeout=BOARD_TIMEOUT_S)
        except Exception as exc:  # noqa: BLE001 - a scrape still answers, for this replica alone
            self._handle = None
            log.warning("metrics board unreachable (%s): /metrics answers for this replica only", exc)
            texts = {}
        return merge_expositions({**texts, self.replica: own})


def _app_builder(args: argparse.Namespace) -> Callable[[], Any]:
    """The function each replica calls once to build its engine and app (Ray Serve takes a
    plain function as a builder; anything else callable would be taken for an ASGI app)."""

    def build_replica_app() -> Any:
        from server.cli import build_engine
        from server.http_app import create_app

        engine, settings = build_engine(args)
        replica = f"{os.uname().nodename}:{os.getpid()}"
        app = create_app(engine, settings, metrics_text=ReplicaMetrics(replica, engine.metrics.render).exposition)

        @app.middleware("http")
        async def name_the_replica(request: Any, call_next: Any) -> Any:
            response = await call_next(request)
            response.headers[REPLICA_HEADER] = replica
            return response

        return app

    return build_replica_app


def deployment_options(args: argparse.Namespace) -> dict[str, Any]:
    """The Ray Serve deployment options of the ``--ray-*`` flags; ValueError naming a bad one."""
    if args.ray_replicas < 1:
        raise ValueError(f"--ray-replicas must be >= 1, got {args.ray_replicas}")
    if args.ray_replica_cpus <= 0:
        raise ValueError(f"--ray-replica-cpus must be > 0, got {args.ray_replica_cpus}")
    options: dict[str, Any] = {"ray_actor_options": {"num_cpus": args.ray_replica_cpus}, "health_check_period_s": 2.0}
    if args.ray_max_replicas is None:
        options["num_replicas"] = args.ray_replicas
        return options
    if args.ray_max_replicas < args.ray_replicas:
        raise ValueError(f"--ray-max-replicas ({args.ray_max_replicas}) must be >= --ray-replicas ({args.ray_replicas})")
    if not args.ray_target_requests > 0:
        raise ValueError(f"--ray-target-requests must be > 0, got {args.ray_target_requests}")
    options["autoscaling_config"] = {
        "min_replicas": args.ray_replicas, "initial_replicas": args.ray_replicas, "max_replicas": args.ray_max_replicas,
        "target_ongoing_requests": args.ray_target_requests,
    }
    return options


def serve_on_ray(args: argparse.Namespace) -> int:
    """Deploy the replicas, serve until SIGTERM / Ctrl-C, then take the application down."""
    options = deployment_options(args)
    if args.http_port == 0:
        raise ValueError("--http-port 0 cannot be used with --ray: Ray Serve's proxy needs a fixed port")
    # The replicas may run in another working directory, or on another machine with the same paths.
    args = argparse.Namespace(**vars(args))
    args.checkpoint = [path.resolve() for path in checkpoint_dirs(args.checkpoint)]
    missing = [str(path) for path in args.checkpoint if not (path / CONFIG_FILE).is_file()]
    if missing:  # here, not in a replica that Ray Serve would restart over and over
        raise ValueError(f"no checkpoint at {', '.join(missing)} (no {CONFIG_FILE})")
    if args.token_file:
        args.token_file = Path(args.token_file).resolve()
    serve = connect_ray(args.ray, "ray.serve")
    import ray

    # Before deploying: a signal while the replicas still load (serve.run waits for them) must
    # take the application down as one after it, not end the process with the default action.
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    # Owned by this process: it lives as long as the application does.
    board = ray.remote(MetricsBoard).options(
        name=BOARD_NAME, namespace=BOARD_NAMESPACE, num_cpus=0, get_if_exists=True
    ).remote()
    replicas = options.get("num_replicas") or f"{args.ray_replicas}-{args.ray_max_replicas} (autoscaling)"
    log.info("deploying on Ray Serve: %s replicas, each loading its checkpoints", replicas)
    serve.start(http_options={"host": args.host, "port": args.http_port})
    deployment = serve.deployment(serve.ingress(_app_builder(args))(), name="engine", **options)
    serve.run(deployment.bind(), name=APP_NAME, route_prefix="/", blocking=False)
    log.info("ready: HTTP http://%s:%d on Ray Serve, %s replicas; no gRPC with --ray", args.host, args.http_port, replicas)
    while not stop.wait(0.5):
        pass
    log.info("stopping: deleting the Ray Serve application")
    serve.delete(APP_NAME)
    serve.shutdown()
    ray.kill(board)
    return 0
