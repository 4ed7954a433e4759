"""``wmvae demo``: the main job end to end on one machine, offline.

    collect  a small data set per scene, and held-out episodes (another seed)
                                             DEMO/data/SCENE-....h5    (reused when present)
    train    the cpu preset on it            DEMO/runs/SCENE-...       (reused when finished)
    eval     the world model on the held-out episodes (skill, action ranks)
                                             DEMO/runs/SCENE-.../eval-...
    serve    the checkpoints, as a subprocess on free loopback ports (always stopped after)
    bench    MPC episodes for w = 0 and w > 0, and the baselines (no action, random policy,
             the recorded actions), on reachable goals: frame K of the held-out episodes
                                             DEMO/bench/               (resumable)

and prints the evaluation's summary, the benchmark's table, whether the planner beats doing
nothing, the paths of its figures and of the results page (DEMO/bench/report/index.html,
``wmvae report``). ``--goals teleport`` benchmarks on the paper's
teleported goals instead. The encoder is the official
DINOv2 ViT-S/14 when its weights are on this machine (the torch hub cache, or
``--encoder-weights PATH``); otherwise a seeded random-init encoder, which every table
and plot then names. Nothing is downloaded.

Sizes default to what fits about 30 minutes on 2 CPU cores from scratch; a rerun reuses
the data and the checkpoints and takes minutes. ``--quick`` shrinks everything (tiny
preset, a handful of frames) for smoke tests.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from sim_runner.bench import (
    PAPER_WEIGHTS,
    BenchConfig,
    add_settings_arguments,
    print_report,
    quiet_http_logs,
    run_bench,
    settings_from_args,
)
from sim_runner.episode_spec import PlannerSettings
from wmvae.presets import PRESETS

log = logging.getLogger(__name__)

OFFICIAL_ENCODER = "dinov2_vits14"


@dataclass
class DemoConfig:
    """Sizes and places of a demo run (the CLI options, typed)."""

    out: Path = Path("demo_out")
    scenes: tuple[str, ...] = ("granular",)
    episodes: int = 40
    """Collected episodes per scene (the paper: Granular 100)."""
    frames: int = 10
    """Frames per collected episode (the paper: 20)."""
    image_size: int = 224
    """Rendered size of the data and of the benchmark's observations (the encoder resizes to its own)."""
    preset: str = "cpu"
    epochs: int | None = 20
    """Epochs of every training stage, overriding the preset's (cpu: 40 / 40 / 20), so that
    training fits the demo's budget; None keeps the preset's."""
    encoder_weights: str = "auto"
    """'auto': official weights if found on this machine, else 'random'; or 'random', or a path."""
    bench_episodes: int = 8
    """Start/goal pairs per (scene, w); with episode goals at most ``heldout_episodes``."""
    heldout_episodes: int = 8
    """Held-out episodes per scene (collected with seed + 1): the evaluation's data and the goals."""
    goals: str = "episode"
    """'episode': reachable goals, frame ``goal_steps`` of a held-out episode; 'teleport': the paper's."""
    goal_steps: int = 3
    weights: tuple[float, ...] = (0.0, 0.25)
    clients: int = 2
    transport: str = "http"
    settings: PlannerSettings = field(default_factory=lambda: PlannerSettings(horizon=3, samples=48, topk=6, iterations=4, actions_per_plan=2, budget=4))
    workers: int = 2
    seed: int = 0
    server_start_timeout_s: float = 300.0
    figures: bool = True


@dataclass
class DemoReport:
    data: dict[str, Path]
    runs: dict[str, Path]
    bench_dir: Path
    encoder_weights: str
    stage_seconds: dict[str, float]


# ---------------------------------------------------------------------- helpers
def free_port() -> int:
    """A loopback TCP port that was free a moment ago (the server binds it right after)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def resolve_encoder_weights(choice: str) -> str:
    """'official' when the official ViT-S/14 weights are on this machine, else 'random' (or the path given)."""
    if choice not in ("auto", "official"):
        if choice != "random" and not Path(choice).expanduser().is_file():
            raise FileNotFoundError(f"--encoder-weights {choice}: no such file")
        return choice if choice == "random" else str(Path(choice).expanduser().resolve())
    # torch.hub's cache directory without importing torch: $TORCH_HOME/hub, else ~/.cache/torch/hub.
    torch_home = Path(os.environ.get("TORCH_HOME", Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "torch"))
    cached = torch_home / "hub" / "checkpoints" / f"{OFFICIAL_ENCODER}_pretrain.pth"
    if cached.is_file():
        return "official"
    if choice == "official":
        raise FileNotFoundError(f"official encoder weights not found at {cached} (the demo downloads nothing)")
    log.warning(
        "official DINOv2 weights not found at %s: training on a seeded RANDOM-INIT encoder; every table and plot will say so", cached
    )
    return "random"


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "wmvae.cli", *args]


def _run_stage(name: str, cmd: list[str]) -> float:
    """Run one stage's CLI in a subprocess (its own torch threads and memory); seconds taken."""
    log.info("%s: %s", name, " ".join(cmd[2:]))
    t0 = time.perf_counter()
    proc = subprocess.run(cmd)
    if proc.returncode != 0:
        raise RuntimeError(f"demo stage '{name}' failed (exit code {proc.returncode}): {' '.join(cmd[2:])}")
    return time.perf_counter() - t0


def _collect(cfg: DemoConfig, scene: str, *, episodes: int, seed: int, tag: str) -> tuple[Path, float]:
    """``episodes`` episodes of ``scene`` collected with ``seed``, unless a complete file of them is there."""
    path = cfg.out / "data" / f"{scene}{tag}-e{episodes}-f{cfg.frames}-px{cfg.image_size}-s{seed}.h5"
    if path.is_file():
        log.info("collect: reusing %s", path)
        return path, 0.0
    path.parent.mkdir(parents=True, exist_ok=True)
    cmd = _cli(
        "collect", "--scene", scene, "--episodes", str(episodes), "--frames", str(cfg.frames), "--out", str(path),
        "--seed", str(seed), "--workers", str(cfg.workers), "--image-size", str(cfg.image_size),
    )
    return path, _run_stage(f"collect{tag.replace('-', ' ')} {scene}", cmd)


def collect_data(cfg: DemoConfig, scene: str) -> tuple[Path, float]:
    """The scene's training data set."""
    return _collect(cfg, scene, episodes=cfg.episodes, seed=cfg.seed, tag="")


def collect_heldout(cfg: DemoConfig, scene: str) -> tuple[Path, float]:
    """Held-out episodes of the scene (seed + 1): the evaluation's data and the benchmark's goals."""
    return _collect(cfg, scene, episodes=cfg.heldout_episodes, seed=cfg.seed + 1, tag="-heldout")


def train_model(cfg: DemoConfig, scene: str, data: Path, weights: str) -> tuple[Path, float]:
    """The scene's checkpoint, trained unless a finished run of the same request is there."""
    tag = "official" if weights == "official" else ("random" if weights == "random" else "file")
    # No epochs in the name: asking for more epochs resumes and extends the same run.
    run_dir = cfg.out / "runs" / f"{scene}-{cfg.preset}-{tag}-{data.stem}"
    args = ["train", "--data", str(data), "--out", str(run_dir), "--preset", cfg.preset, "--encoder.weights", weights]
    if cfg.epochs:
        args += ["--epochs", str(cfg.epochs), "--vae-epochs", str(cfg.epochs), "--decoder-epochs", str(cfg.epochs)]
    marker = run_dir / "demo_train.json"
    if marker.is_file() and (run_dir / "config.json").is_file():
        try:
            if json.loads(marker.read_text()).get("args") == args:
                log.info("train: reusing %s", run_dir)
                return run_dir, 0.0
        except json.JSONDecodeError:
            pass
    seconds = _run_stage(f"train {scene}", _cli(*args))
    marker.write_text(json.dumps({"args": args, "seconds": seconds}))
    return run_dir, seconds


@dataclass(frozen=True)
class ServerURLs:
    """Where a started server answers."""

    http: str
    grpc: str
    pid: int

    def for_transport(self, transport: str) -> str:
        return self.http if transport == "http" else self.grpc


@contextlib.contextmanager
def serving(
    run_dirs: list[Path], *, timeout_s: float, log_path: Path, transport: str = "http", extra_args: list[str] | None = None
) -> Iterator[ServerURLs]:
    """``wmvae serve`` on free loopback ports as a subprocess, ready when this yields.

    The server is stopped on leaving, whatever happened (error, Ctrl-C): SIGINT first (it
    drains), SIGKILL if it has not exited after a grace period. Readiness is polled on
    ``transport``'s health check.
    """
    import client

    http_port, grpc_port = free_port(), free_port()
    cmd = _cli("serve", *[a for d in run_dirs for a in ("--checkpoint", str(d))], "--host", "127.0.0.1",
               "--http-port", str(http_port), "--grpc-port", str(grpc_port), *(extra_args or []))
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log.info("serve: %s (log %s)", " ".join(cmd[2:]), log_path)
    with open(log_path, "ab") as log_file:
        # Its own process group, so that a Ctrl-C in this terminal reaches it only through us.
        proc = subprocess.Popen(cmd, stdout=log_file, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            urls = ServerURLs(f"http://127.0.0.1:{http_port}", f"grpc://127.0.0.1:{grpc_port}", proc.pid)
            probe = client.connect(urls.for_transport(transport), retry=client.NO_RETRY)
            deadline = time.monotonic() + timeout_s
            try:
                while not probe.health(timeout_s=2.0).ready:
                    if proc.poll() is not None:
                        tail = log_path.read_text(errors="replace")[-2000:]
                        raise RuntimeError(f"the server exited with code {proc.returncode} before it was ready; its log ends:\n{tail}")
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"the server was not ready within {timeout_s:g} s (log: {log_path})")
                    time.sleep(0.5)
            finally:
                probe.close()
            log.info("serve: ready at %s and %s", urls.http, urls.grpc)
            yield urls
        finally:
            stop_process(proc)


def stop_process(proc: subprocess.Popen, grace_s: float = 30.0) -> None:
    """SIGINT, wait ``grace_s``, then SIGKILL: the process is gone when this returns."""
    if proc.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
        proc.wait(timeout=10)


# ---------------------------------------------------------------------- the job
def run_demo(cfg: DemoConfig) -> DemoReport:
    t0 = time.perf_counter()
    cfg.out.mkdir(parents=True, exist_ok=True)
    weights = resolve_encoder_weights(cfg.encoder_weights)
    seconds: dict[str, float] = {}
    data: dict[str, Path] = {}
    runs: dict[str, Path] = {}
    heldout: dict[str, Path] = {}
    for scene in cfg.scenes:
        data[scene], seconds[f"collect_{scene}"] = collect_data(cfg, scene)
        heldout[scene], seconds[f"collect_heldout_{scene}"] = collect_heldout(cfg, scene)
    for scene in cfg.scenes:
        runs[scene], seconds[f"train_{scene}"] = train_model(cfg, scene, data[scene], weights)
    for scene in cfg.scenes:
        # The world model's health check before planning: prints its summary.
        seconds[f"eval_{scene}"] = _run_stage(f"eval {scene}", _cli("eval", str(runs[scene]), "--data", str(heldout[scene])))
    episodes = min(cfg.bench_episodes, cfg.heldout_episodes) if cfg.goals == "episode" else cfg.bench_episodes
    bench_dir = cfg.out / "bench"
    t1 = time.perf_counter()
    with serving(list(runs.values()), transport=cfg.transport, timeout_s=cfg.server_start_timeout_s, log_path=cfg.out / "server.log") as urls:
        url = urls.for_transport(cfg.transport)
        seconds["serve_start"] = time.perf_counter() - t1
        t2 = time.perf_counter()
        bench = BenchConfig(
            server=url, out=bench_dir, scenes=cfg.scenes, weights=cfg.weights, episodes=episodes, seed=cfg.seed,
            clients=cfg.clients, settings=cfg.settings, scene_kwargs=(("image_size", cfg.image_size),), figures=cfg.figures,
            goals=cfg.goals, goal_data=tuple(heldout[s] for s in cfg.scenes) if cfg.goals == "episode" else (),
            goal_steps=cfg.goal_steps,
        )
        report = run_bench(bench)
        seconds["bench"] = time.perf_counter() - t2
    from sim_runner.report_page import write_page

    page = write_page(bench_dir, list(runs.values()))
    seconds["total"] = time.perf_counter() - t0
    print_report(report)
    print("stage seconds: " + ", ".join(f"{k} {v:.0f}" for k, v in seconds.items()))
    for scene in cfg.scenes:
        print(f"  data     {data[scene]}\n  held-out {heldout[scene]}\n  run      {runs[scene]}")
    print(f"results page (offline HTML): {page}")
    return DemoReport(data, runs, bench_dir, weights, seconds)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = DemoConfig()
    parser.add_argument("--out", type=Path, default=d.out, help=f"working folder: data, runs, bench results (default {d.out})")
    parser.add_argument("--scenes", default=",".join(d.scenes), help="comma-separated scenes to collect, train and benchmark (default granular)")
    parser.add_argument("--episodes", type=int, default=d.episodes, help=f"collected episodes per scene (default {d.episodes})")
    parser.add_argument("--frames", type=int, default=d.frames, help=f"frames per collected episode (default {d.frames})")
    parser.add_argument("--image-size", type=int, default=d.image_size, help=f"rendered image size of data and benchmark (default {d.image_size})")
    parser.add_argument("--preset", default=d.preset, choices=PRESETS, help=f"model preset (default {d.preset})")
    parser.add_argument("--epochs", type=int, default=d.epochs, help=f"epochs of every training stage (default {d.epochs}; 0: the preset's)")
    parser.add_argument("--encoder-weights", default=d.encoder_weights, help="auto (official if on this machine, else random), official, random, or a file")
    parser.add_argument("--bench-episodes", type=int, default=d.bench_episodes, help=f"start/goal pairs per (scene, w) (default {d.bench_episodes})")
    parser.add_argument("--heldout-episodes", type=int, default=d.heldout_episodes, help=f"held-out episodes per scene: evaluation data and goals (default {d.heldout_episodes})")
    parser.add_argument("--goals", choices=("episode", "teleport"), default=d.goals, help="episode: reachable goals from the held-out episodes (default); teleport: the paper's")
    parser.add_argument("--goal-steps", type=int, default=d.goal_steps, help=f"episode goals: the goal is frame K of a held-out episode (default {d.goal_steps})")
    parser.add_argument("--weights", default=",".join(f"{w:g}" for w in d.weights), help="comma-separated novelty weights (default 0,0.25)")
    parser.add_argument("--clients", type=int, default=d.clients, help=f"episodes in flight at once (default {d.clients})")
    parser.add_argument("--transport", choices=("http", "grpc"), default=d.transport, help="how the benchmark talks to the server (default http)")
    add_settings_arguments(parser, d.settings)
    parser.add_argument("--workers", type=int, default=d.workers, help=f"collection processes (default {d.workers})")
    parser.add_argument("--seed", type=int, default=d.seed, help="seed of collection, training split and benchmark (default 0)")
    parser.add_argument("--no-figures", action="store_true", help="skip the per-episode strips")
    parser.add_argument("--quick", action="store_true", help="smoke-test sizes: tiny preset, 4 episodes x 3 frames, 1 epoch, 1 bench episode, 1 plan")


def config_from_args(args: argparse.Namespace) -> DemoConfig:
    scenes = tuple(s.strip() for s in args.scenes.split(",") if s.strip())
    weights = tuple(float(w) for w in args.weights.split(",") if w.strip())
    if not scenes or not weights:
        raise ValueError("--scenes and --weights need at least one entry each")
    if any(w < 0 for w in weights):
        raise ValueError(f"--weights must be >= 0, got {args.weights}")
    if args.heldout_episodes < 1:
        raise ValueError(f"--heldout-episodes must be >= 1, got {args.heldout_episodes}")
    if args.goal_steps < 1:
        raise ValueError(f"--goal-steps must be >= 1, got {args.goal_steps}")
    settings = settings_from_args(args)
    cfg = DemoConfig(
        out=args.out, scenes=scenes, episodes=args.episodes, frames=args.frames, image_size=args.image_size, preset=args.preset,
        epochs=args.epochs or None, encoder_weights=args.encoder_weights, bench_episodes=args.bench_episodes, weights=weights,
        heldout_episodes=args.heldout_episodes, goals=args.goals, goal_steps=args.goal_steps,
        clients=args.clients, transport=args.transport, settings=settings, workers=args.workers, seed=args.seed,
        figures=not args.no_figures,
    )
    if args.quick:
        # The tiny preset's encoder reads 56 px images; one short plan per episode.
        cfg.preset, cfg.episodes, cfg.frames, cfg.image_size = "tiny", 4, 3, 56
        cfg.epochs = 1
        cfg.bench_episodes = cfg.heldout_episodes = 2
        cfg.goal_steps = min(cfg.goal_steps, cfg.frames - 1)
        cfg.settings = PlannerSettings(horizon=2, samples=8, topk=2, iterations=1, actions_per_plan=1, budget=1)
    if cfg.goals == "episode" and not 1 <= cfg.goal_steps <= cfg.frames - 1:
        raise ValueError(f"--goal-steps {cfg.goal_steps} must be in [1, {cfg.frames - 1}] for episodes of --frames {cfg.frames}")
    return cfg


def run(args: argparse.Namespace) -> int:
    import client

    quiet_http_logs()
    cfg = config_from_args(args)
    try:
        run_demo(cfg)
    except client.ClientError as exc:
        print(f"wmvae demo: error: {exc}", file=sys.stderr)
        return 2
    return 0


__all__ = ["DemoConfig", "DemoReport", "run_demo", "PAPER_WEIGHTS"]
