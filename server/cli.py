"""``wmvae serve``: load checkpoints, warm up, serve HTTP and gRPC until SIGTERM / Ctrl-C."""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import torch

from server.affinity import parse_cpu_list, pin_current_thread
from server.auth import LOOPBACK_HOSTS
from server.budget import parse_bytes
from server.connections import HTTP_PARSERS
from server.settings import MiB, EngineSettings, Limits, ServerSettings
from wmvae.cluster import LOCAL
from wmvae.config import NOVELTY_SOURCES, PRECISIONS

if TYPE_CHECKING:
    from server.engine import Engine

log = logging.getLogger("server")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``wmvae serve``."""
    d_engine, d_server, d_limits = EngineSettings(), ServerSettings(), Limits()
    parser.add_argument("--checkpoint", action="append", required=True, type=Path, metavar="RUN_DIR",
                        help="checkpoint directory to serve, or a folder of them (repeat for several; each model is named by its scene)")
    parser.add_argument("--host", default=d_server.host, help="interface to bind (default: loopback only)")
    parser.add_argument("--http-port", type=int, default=d_server.http_port, help="HTTP port (0: any free port)")
    parser.add_argument("--grpc-port", type=int, default=d_server.grpc_port, help="gRPC port (0: any free port)")
    parser.add_argument("--token-file", type=Path, default=os.environ.get("WMVAE_TOKEN_FILE") or None,
                        help="file holding the bearer token every call but the health checks must carry "
                        "(default: $WMVAE_TOKEN_FILE, else no auth)")
    parser.add_argument("--max-batch-samples", type=int, default=d_engine.max_batch_samples,
                        help="sample budget of one world-model batch: the samples of a model's active plans sum to at most this")
    parser.add_argument("--max-queue", type=int, default=d_engine.max_queue,
                        help="plans (and, separately, rollout/novelty jobs) waiting beyond which requests get 429 / RESOURCE_EXHAUSTED")
    parser.add_argument("--no-batching", action="store_true", help="plan one request at a time (for comparisons)")
    parser.add_argument("--max-body-mib", type=float, default=d_server.max_body_bytes / MiB,
                        help="largest HTTP body / gRPC message in MiB (413 / RESOURCE_EXHAUSTED beyond)")
    parser.add_argument("--max-horizon", type=int, default=d_limits.max_horizon, help="longest plan in model steps")
    parser.add_argument("--max-iterations", type=int, default=d_limits.max_iterations, help="most CEM iterations of a plan")
    parser.add_argument("--drain-timeout", type=float, default=d_server.drain_timeout_s,
                        help="seconds in-flight requests may take to finish on SIGTERM / Ctrl-C")
    parser.add_argument("--device", default="cpu", help="torch device of the models (cpu, cuda, cuda:1, mps)")
    parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    parser.add_argument("--compute-cpus", default=None, metavar="LIST",
                        help="CPUs of the engine's compute threads, e.g. 1 or 2-7 (Linux; default: all)")
    parser.add_argument("--io-cpus", default=None, metavar="LIST",
                        help="CPUs of the event loops, gRPC and the decode pool, e.g. 0 (Linux; default: all): "
                             "a core kept for answering and refusing requests while plans compute")
    parser.add_argument("--gil-switch-ms", type=float, default=None, metavar="MS",
                        help="sys.setswitchinterval in ms (default Python's 5), for experiments: docs/benchmarks.md section 4")
    parser.add_argument("--precision", default="auto", choices=PRECISIONS,
                        help="inference dtype of rollout and novelty (auto, the default: bfloat16 where the hardware "
                             "has it, AMX / AVX512-BF16 / CUDA, else float32; float32: the trained modules exactly)")
    parser.add_argument("--inference-chunk", type=int, default=256,
                        help="most trajectories per world-model call inside a batch (bounds activation memory; "
                             "0: the whole batch in one call)")
    parser.add_argument("--novelty-source", default="vae", choices=NOVELTY_SOURCES,
                        help="what a planned step's novelty (eq. 4's L_r) is: vae, the paper's VAE reconstruction error "
                             "(the default), or dropout, the variance of --dropout-samples rollouts with the predictor's "
                             "dropout on, which tracks the model's real error (docs/world-model.md sections 19, 20); "
                             "/v1/novelty of latents alone always scores with the VAE")
    parser.add_argument("--dropout-samples", type=int, default=4, metavar="S",
                        help="rollouts per dropout disagreement score (>= 2; a candidate then costs S + 1 rollouts)")
    parser.add_argument("--memory-budget", type=parse_bytes, default=None, metavar="SIZE",
                        help="memory the request work may use on top of the loaded models, e.g. 8GiB (default: half of "
                             "the memory available once the models are loaded); plans that cannot fit it get "
                             "422 / INVALID_ARGUMENT, and plans are admitted only while their estimates fit it")
    parser.add_argument("--request-timeout", type=float, default=d_server.request_timeout_s,
                        help="seconds an HTTP request's headers and body may take to arrive (and a gRPC handshake); "
                             "slower connections are closed")
    parser.add_argument("--keep-alive-timeout", type=float, default=d_server.keep_alive_timeout_s,
                        help="seconds an idle HTTP keep-alive connection stays open (gRPC: 60x this)")
    parser.add_argument("--max-connections", type=int, default=None,
                        help="connections per transport; more are closed at once (default: what the open-file limit allows, "
                             "a quarter of it to HTTP, which evicts idle connections at its cap, the rest to gRPC, which cannot)")
    parser.add_argument("--event-loop", default=None, choices=EVENT_LOOPS,
                        help="the event loop of both transports: uvloop (C; the default where installed) or asyncio's own")
    parser.add_argument("--http-parser", default=None, choices=HTTP_PARSERS,
                        help="uvicorn's HTTP protocol: httptools (C; the default where installed) or h11 (pure Python)")
    parser.add_argument("--allowed-hosts", default=None, metavar="NAMES",
                        help="comma-separated Host header names HTTP answers to ('*': any; '.example.org': a domain); "
                             "default: the loopback names when bound to loopback, any otherwise")
    parser.add_argument("--encoder-weights", help="where to find the encoder weights, if not where the checkpoint says")
    parser.add_argument("--no-warmup", action="store_true", help="skip the warm-up plan per model (ready at once)")
    parser.add_argument("--access-log", action="store_true", help="log every HTTP request")
    parser.add_argument(
        "--ray", nargs="?", const=LOCAL, default=None, metavar="ADDRESS",
        help="serve HTTP as a Ray Serve application of --ray-replicas engines (each with its own batching) on this "
        "cluster (ADDRESS, or none: RAY_ADDRESS's, else a local one); no gRPC (server/ray_serve.py)",
    )
    parser.add_argument("--ray-replicas", type=int, default=1, metavar="N", help="with --ray: replicas, or the fewest when autoscaling")
    parser.add_argument("--ray-max-replicas", type=int, default=None, metavar="N",
                        help="with --ray: autoscale between --ray-replicas and N on the requests queued per replica")
    parser.add_argument("--ray-target-requests", type=float, default=8.0, metavar="R",
                        help="with --ray autoscaling: requests in flight per replica to scale towards (default 8)")
    parser.add_argument("--ray-replica-cpus", type=float, default=1.0, metavar="C", help="with --ray: CPUs each replica reserves (default 1)")


def read_token(path: Path) -> str:
    """The bearer token in ``path`` (surrounding whitespace stripped); refuses an empty file."""
    try:
        token = path.read_text().strip()
    except OSError as exc:
        raise ValueError(f"cannot read the token file {path}: {exc}") from None
    if not token:
        raise ValueError(f"the token file {path} is empty")
    return token


def checkpoint_dirs(paths: list[Path]) -> list[Path]:
    """Each path itself when it is a checkpoint (has config.json), else its checkpoint subfolders."""
    from wmvae.checkpoint import CONFIG_FILE

    found: list[Path] = []
    for path in paths:
        if (path / CONFIG_FILE).is_file() or not path.is_dir():
            found.append(path)  # a missing one fails in load_checkpoint with a clear message
            continue
        runs = sorted(p for p in path.iterdir() if (p / CONFIG_FILE).is_file())
        if not runs:
            raise ValueError(f"{path} is neither a checkpoint directory nor a folder of them (no {CONFIG_FILE})")
        found.extend(runs)
    return found


def load_models(run_dirs: list[Path], device: str, encoder_weights: str | None = None) -> dict:
    """Load every checkpoint, named by its scene; two checkpoints of one scene are an error."""
    from wmvae.checkpoint import load_checkpoint

    models, origin = {}, {}
    for run_dir in checkpoint_dirs(run_dirs):
        model = load_checkpoint(run_dir, device=device, encoder_weights=encoder_weights)
        name = model.config.scene
        if name in models:
            raise ValueError(
                f"checkpoints {origin[name]} and {run_dir} are both for scene {name!r}: a server serves one model per scene"
            )
        models[name], origin[name] = model, run_dir
        random = f" (RANDOM-INIT encoder: not a pretrained {model.config.encoder.name})" if model.encoder_random_init else ""
        log.info("loaded %s from %s: encoder %s%s", name, run_dir, model.config.encoder.name, random)
    return models


def _host_list(text: str | None) -> tuple[str, ...] | None:
    if text is None:
        return None
    names = tuple(n.strip().lower() for n in text.split(",") if n.strip())
    if not names:
        raise ValueError("--allowed-hosts needs at least one name ('*' for any)")
    return names


def build_engine(args: argparse.Namespace) -> tuple["Engine", ServerSettings]:
    """The started, warmed-up engine of ``wmvae serve``'s options, and the server settings."""
    from server.engine import Engine

    if getattr(args, "inference_chunk", 0) < 0:
        raise ValueError(f"--inference-chunk must be >= 0 (0: one call per batch), got {args.inference_chunk}")
    io_cpus, compute_cpus = (
        parse_cpu_list(value, option) if value is not None else None
        for value, option in ((getattr(args, "io_cpus", None), "--io-cpus"), (getattr(args, "compute_cpus", None), "--compute-cpus"))
    )
    if compute_cpus is not None:  # fail here, not later in the engine's thread, if the set is refused
        own = frozenset(os.sched_getaffinity(0))
        pin_current_thread(compute_cpus)
        pin_current_thread(own)
    pin_current_thread(io_cpus)  # before any server thread starts: they inherit it
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    switch_ms = getattr(args, "gil_switch_ms", None)
    if switch_ms is not None:
        if not 0 < switch_ms <= 1000:
            raise ValueError(f"--gil-switch-ms must be in (0, 1000], got {switch_ms}")
        sys.setswitchinterval(switch_ms / 1000.0)
    limits = Limits(max_horizon=args.max_horizon, max_iterations=args.max_iterations)
    d_server_settings = ServerSettings()
    engine_settings = EngineSettings(
        max_batch_samples=args.max_batch_samples, max_queue=args.max_queue, batching=not args.no_batching, limits=limits,
        memory_budget_bytes=getattr(args, "memory_budget", None), compute_cpus=compute_cpus,
    )
    settings = ServerSettings(
        host=args.host, http_port=args.http_port, grpc_port=args.grpc_port,
        token=read_token(Path(args.token_file)) if args.token_file else None,
        max_body_bytes=int(args.max_body_mib * MiB), drain_timeout_s=args.drain_timeout,
        request_timeout_s=getattr(args, "request_timeout", d_server_settings.request_timeout_s),
        keep_alive_timeout_s=getattr(args, "keep_alive_timeout", d_server_settings.keep_alive_timeout_s),
        max_connections=getattr(args, "max_connections", None), http_parser=getattr(args, "http_parser", None),
        allowed_hosts=_host_list(getattr(args, "allowed_hosts", None)),
    )
    if settings.host not in LOOPBACK_HOSTS and settings.token is None:
        log.warning("binding %s without --token-file: anyone who can reach it can use the server", settings.host)
    models = load_models(args.checkpoint, args.device, args.encoder_weights)
    source, dropout_samples = getattr(args, "novelty_source", "vae"), getattr(args, "dropout_samples", 4)
    for name, model in models.items():
        log.info("model %s: inference in %s", name, model.set_inference_dtype(
            getattr(args, "precision", "auto"), chunk=getattr(args, "inference_chunk", 0) or None
        ))
        try:
            model.set_novelty_source(source, dropout_samples)
        except ValueError as exc:
            raise ValueError(f"--novelty-source {source} --dropout-samples {dropout_samples}: model {name}: {exc}") from None
        if source != "vae":
            log.info("model %s: novelty scored by %s over %d rollouts", name, source, dropout_samples)
    engine = Engine(models, engine_settings).start()
    log.info("memory budget %.2f GiB (%.2f GiB for plans after the decode reserve)",
             engine.memory_budget / 2**30, engine.plan_memory_budget / 2**30)
    if args.no_warmup:
        engine.mark_ready()
    else:
        engine.warmup()
    return engine, settings


EVENT_LOOPS = ("uvloop", "asyncio")
"""The event loop both transports run on: uvloop (libuv, C; the default where installed) or
asyncio's own (pure Python selector loop)."""


def event_loop_factory(name: str | None) -> Callable[[], asyncio.AbstractEventLoop]:
    """The loop factory of ``--event-loop`` (None: uvloop where installed, else asyncio's)."""
    if name not in (None, *EVENT_LOOPS):
        raise ValueError(f"--event-loop: {name!r} is not one of {', '.join(EVENT_LOOPS)}")
    if name != "asyncio":
        try:
            import uvloop
        except ImportError:
            if name == "uvloop":
                raise ValueError("--event-loop uvloop: the uvloop package is not installed (pip install uvloop)") from None
        else:
            return uvloop.new_event_loop
    return asyncio.new_event_loop


def run_on_loop(coroutine: Any, event_loop: str | None) -> Any:
    """``asyncio.run(coroutine)`` on the loop of ``--event-loop``."""
    factory = event_loop_factory(event_loop)
    if hasattr(asyncio, "Runner"):  # Python >= 3.11
        with asyncio.Runner(loop_factory=factory) as runner:
            return runner.run(coroutine)
    loop = factory()
    try:
        asyncio.set_event_loop(loop)
        return loop.run_until_complete(coroutine)
    finally:
        asyncio.set_event_loop(None)
        loop.close()


def run(args: argparse.Namespace) -> int:
    """Serve until SIGTERM / Ctrl-C; 0 after a clean drain."""
    from server.runtime import PlannerServer

    if getattr(args, "ray", None) is not None:
        from server.ray_serve import serve_on_ray

        return serve_on_ray(args)
    engine, settings = build_engine(args)
    engine_settings = engine.settings
    server = PlannerServer(engine, settings, access_log=args.access_log)

    async def main() -> None:
        await server.start()
        log.info(
            "ready: HTTP http://%s:%d, gRPC %s:%d, models %s, batching %s (max %d samples per batch)",
            settings.host, server.http_port, settings.host, server.grpc_port, ", ".join(engine.models),
            "on" if engine_settings.batching else "off", engine_settings.max_batch_samples,
        )
        await server.serve_signals()

    try:
        run_on_loop(main(), getattr(args, "event_loop", None))
    finally:
        engine.close(drain=False, timeout_s=1.0)
    return 0
