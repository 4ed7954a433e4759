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
health and reflection services: use ``wmvae serve`` per machine for gRPC), the connection caps
and read deadlines of ``server/connections.py`` (the proxy is Ray's), and one ``/metrics`` for
all: each scrape is answered by one replica with its own queue depth and batch sizes, named by
the ``X-Replica`` header of every answer.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import threading
from pathlib import Path
from typing import Any, Callable

from server.cli import checkpoint_dirs
from wmvae.checkpoint import CONFIG_FILE
from wmvae.cluster import connect_ray

log = logging.getLogger("server")

APP_NAME = "wmvae"
REPLICA_HEADER = "X-Replica"


def _app_builder(args: argparse.Namespace) -> Callable[[], Any]:
    """The function each replica calls once to build its engine and app (Ray Serve takes a
    plain function as a builder; anything else callable would be taken for an ASGI app)."""

    def build_replica_app() -> Any:
        from server.cli import build_engine
        from server.http_app import create_app

        engine, settings = build_engine(args)
        app = create_app(engine, settings)
        replica = f"{os.uname().nodename}:{os.getpid()}"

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
    serve.start(http_options={"host": args.host, "port": args.http_port})
    deployment = serve.deployment(serve.ingress(_app_builder(args))(), name="engine", **options)
    serve.run(deployment.bind(), name=APP_NAME, route_prefix="/", blocking=False)
    replicas = options.get("num_replicas") or f"{args.ray_replicas}-{args.ray_max_replicas} (autoscaling)"
    log.info("ready: HTTP http://%s:%d on Ray Serve, %s replicas; no gRPC with --ray", args.host, args.http_port, replicas)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.5):
        pass
    log.info("stopping: deleting the Ray Serve application")
    serve.delete(APP_NAME)
    serve.shutdown()
    return 0
