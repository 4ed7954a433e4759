"""Where an MPC episode's time goes, and how the benchmark scales with concurrent clients.

    python benchmarks/bench_episode.py [--checkpoint RUN_DIR | --server URL] [--clients 1,2,4]
        [--transports http,grpc] [--episodes 4] [--preset cpu] [--out bench_out/episode]

Starts ``wmvae serve`` on loopback (on ``--checkpoint``, else on an untrained checkpoint of
``--preset`` built here: speed does not depend on training) unless ``--server`` is given,
then, for every transport and client count C, runs the same ``--episodes`` Granular
episodes with C in flight (``sim_runner.bench``, figures off, a fresh results folder each
time) and prints one Markdown table: benchmark wall time, episodes per minute, speed-up
over C = 1, and the mean episode split into simulation, planning (server time) and
transport (client round trip minus server time). Raw numbers go to OUT/episode_bench.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_runner.bench import BenchConfig, quiet_http_logs, run_bench  # noqa: E402
from wmvae.config import PRECISIONS  # noqa: E402
from sim_runner.demo import serving  # noqa: E402
from sim_runner.episode_spec import PlannerSettings  # noqa: E402


def untrained_checkpoint(preset: str, scene: str, run_dir: Path) -> Path:
    """An untrained ``preset`` world model for ``scene`` (random-init encoder) saved as a checkpoint."""
    import torch

    from sim_runner.scenes import SCENES
    from wmvae.checkpoint import save_checkpoint
    from wmvae.presets import world_model_preset
    from wmvae.world_model import WorldModel

    torch.manual_seed(0)
    model = WorldModel.build(world_model_preset(preset, scene=scene, encoder_weights="random")).eval()
    ws = SCENES[scene].workspace
    model.set_action_bounds(ws.low.tolist(), ws.high.tolist())
    model.set_action_stats(torch.zeros(4), torch.as_tensor((ws.high - ws.low) / 4.0))
    return save_checkpoint(model, run_dir)


def measure(url: str, clients: int, args: argparse.Namespace, settings: PlannerSettings, scene_kwargs: tuple) -> dict:
    out = Path(tempfile.mkdtemp(prefix=f"episode-bench-c{clients}-"))
    try:
        cfg = BenchConfig(
            server=url, out=out, scenes=(args.scene,), weights=(args.weight,), episodes=args.episodes, seed=args.seed,
            clients=clients, settings=settings, scene_kwargs=scene_kwargs, figures=False,
            baselines=False,  # throughput of MPC episodes only, as before the baselines existed
        )
        t0 = time.perf_counter()
        run_bench(cfg)
        wall = time.perf_counter() - t0
        timing = json.loads((out / "summary.json").read_text())["timing"]
        return {"clients": clients, "wall_s": wall, **timing}
    finally:
        shutil.rmtree(out, ignore_errors=True)


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--server", help="use this running server (http:// or grpc://) instead of starting one")
    parser.add_argument("--checkpoint", type=Path, help="serve this run directory (default: an untrained --preset model)")
    parser.add_argument("--preset", default="cpu", choices=("tiny", "cpu", "paper"))
    parser.add_argument("--scene", default="granular")
    parser.add_argument("--clients", default="1,2,4", help="comma-separated client counts C")
    parser.add_argument("--transports", default="http,grpc", help="comma-separated: http, grpc (ignored with --server)")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--weight", type=float, default=0.25)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizon", type=int, default=3)
    parser.add_argument("--samples", type=int, default=48)
    parser.add_argument("--topk", type=int, default=6)
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--actions-per-plan", type=int, default=2)
    parser.add_argument("--budget", type=int, default=4)
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--server-threads", type=int, default=0, help="torch threads of the started server (0: its default)")
    parser.add_argument("--server-precision", default="auto", choices=PRECISIONS,
                        help="--precision of the started server")
    parser.add_argument("--out", type=Path, default=Path("bench_out/episode"))
    return parser.parse_args()


def sweep_all(args: argparse.Namespace, settings: PlannerSettings, scene_kwargs: tuple, counts: list[int]) -> list[dict]:
    """One row per (transport, C): on ``--server``, or on every transport of a server started here."""
    rows: list[dict] = []

    def sweep(url: str, transport: str) -> None:
        for c in counts:
            row = {"transport": transport, **measure(url, c, args, settings, scene_kwargs)}
            rows.append(row)
            print(f"{transport} C={c}: {row['wall_s']:.1f} s, {row['episodes_per_min']:.2f} episodes/min", flush=True)

    if args.server:
        sweep(args.server, args.server.split("://")[0])
    else:
        tmp = Path(tempfile.mkdtemp(prefix="episode-bench-"))
        try:
            run_dir = args.checkpoint or untrained_checkpoint(args.preset, args.scene, tmp / "model")
            extra = ["--threads", str(args.server_threads)] if args.server_threads else []
            extra += ["--precision", args.server_precision]
            with serving([run_dir], timeout_s=600, log_path=tmp / "server.log", extra_args=extra) as urls:
                for transport in args.transports.split(","):
                    sweep(urls.for_transport(transport), transport)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return rows


def print_table(args: argparse.Namespace, settings: PlannerSettings, rows: list[dict], counts: list[int]) -> None:
    """The Markdown table of the rows, speed-ups against the first client count of each transport."""
    base = {r["transport"]: r["wall_s"] for r in rows if r["clients"] == counts[0]}
    print(
        f"\n{args.episodes} {args.scene} episodes; CEM horizon {settings.horizon}, {settings.samples} samples, "
        f"top-{settings.topk}, {settings.iterations} iterations; {settings.actions_per_plan} actions per plan, "
        f"{settings.budget} per episode; {os.cpu_count()} CPUs ({platform.machine()})\n"
    )
    print("| transport | C | wall (s) | episodes/min | speed-up | episode wall (s) | simulation | planning (server) | of it queued | transport | plan round trip (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        queued = r["plan_queue_s"] * r["plans"] / max(1, r["episodes"])
        print(
            f"| {r['transport']} | {r['clients']} | {r['wall_s']:.1f} | {r['episodes_per_min']:.2f} | {base[r['transport']] / r['wall_s']:.2f}x | "
            f"{r['episode_wall_s']:.2f} | {r['episode_simulation_s']:.2f} | {r['episode_planning_s']:.2f} | {queued:.2f} | "
            f"{r['episode_transport_s']:.3f} | {r['plan_round_trip_s']:.2f} |"
        )


def main() -> int:
    args = parse_args()
    quiet_http_logs()
    settings = PlannerSettings(args.horizon, args.samples, args.topk, args.iterations, args.actions_per_plan, args.budget)
    scene_kwargs = (("image_size", args.image_size),)
    counts = [int(c) for c in args.clients.split(",")]
    rows = sweep_all(args, settings, scene_kwargs, counts)
    print_table(args, settings, rows, counts)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "episode_bench.json").write_text(json.dumps({"settings": asdict(settings), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
