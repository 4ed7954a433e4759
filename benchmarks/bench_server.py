"""Model-server throughput and latency: concurrent clients, batching on and off, HTTP and gRPC.

    python benchmarks/bench_server.py [--checkpoint DIR] [--clients 1,2,4,8,16] [--plans-per-client 1]
        [--horizon 3] [--samples 16] [--topk 4] [--iterations 3] [--novelty-weight 0.5]
        [--threads 2] [--repeats 1]
        [--transports http,grpc] [--images] [--json out.json]

Two ``wmvae serve`` processes run side by side on loopback, one with iteration-level
batching and one with ``--no-batching`` (one plan at a time); the cells of the two alternate
so that other load on the machine affects both alike. Without ``--checkpoint`` a world model
of the ``cpu`` preset is built with random weights and saved to a temporary folder (only
speed is measured). Each cell runs C client threads, each sending ``--plans-per-client``
plans back to back (random start and goal latents, or PNG images with ``--images``, a
different seed each). Per cell it prints, as medians over ``--repeats``: plans per second
(all plans / wall time of the cell), p50 and p99 latency as the client sees it (with few
plans per cell, p99 is close to the maximum), the mean number of plans per world-model
batch (from the server's ``wmvae_step_requests`` histogram) and the server's CPU seconds
per plan (less sensitive than wall time to other load on a shared machine).
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import platform
import re
import shlex
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from wmvae.config import PRECISIONS

ROOT = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 600.0


@dataclass
class Cell:
    """One measurement: ``clients`` concurrent clients on one transport and batching mode."""

    transport: str
    batching: bool
    clients: int
    plans: int
    wall_s: float
    plans_per_s: float
    p50_ms: float
    p99_ms: float
    plans_per_batch: float
    server_cpu_s_per_plan: float
    errors: int


def _proc_cpu_seconds(stat: Path) -> float:
    """User + system CPU seconds from a /proc ``stat`` file (NaN where there is none)."""
    try:
        fields = stat.read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


class ServerProcess:
    """``wmvae serve`` in a subprocess on free loopback ports."""

    def __init__(self, checkpoint: Path, args: argparse.Namespace, batching: bool, extra: list[str] | None = None,
                 prefix: list[str] | None = None) -> None:
        command = [
            *(prefix or []), sys.executable, "-m", "wmvae.cli", "serve", "--checkpoint", str(checkpoint), "--http-port", "0",
            "--grpc-port", "0", "--threads", str(args.threads), "--max-queue", "256", "--precision", args.precision,
            *(extra or []),
        ]
        if not batching:
            command.append("--no-batching")
        env = {**os.environ, "WMVAE_LOG": "INFO", "PYTHONUNBUFFERED": "1"}
        self.batching = batching
        self.process = subprocess.Popen(command, cwd=ROOT, env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
        self.http_port, self.grpc_port = self._wait_ready()
        # Keep reading the log so that the server never blocks on a full pipe.
        threading.Thread(target=lambda: [None for _ in self.process.stderr], daemon=True).start()

    def _wait_ready(self) -> tuple[int, int]:
        end = time.monotonic() + START_TIMEOUT_S
        lines = []
        while time.monotonic() < end:
            line = self.process.stderr.readline()
            if not line and self.process.poll() is not None:
                break
            lines.append(line)
            match = re.search(r"ready: HTTP http://127\.0\.0\.1:(\d+), gRPC 127\.0\.0\.1:(\d+)", line)
            if match:
                return int(match.group(1)), int(match.group(2))
        self.process.kill()
        raise RuntimeError("the server did not start:\n" + "".join(lines[-30:]))

    def cpu_seconds(self) -> float:
        """User + system CPU seconds of the server process so far (Linux; NaN elsewhere)."""
        return _proc_cpu_seconds(Path(f"/proc/{self.process.pid}/stat"))

    def thread_cpu_seconds(self, tid: int | None = None) -> float:
        """User + system CPU seconds of one of the server's threads (default its main thread; Linux; NaN elsewhere)."""
        return _proc_cpu_seconds(Path(f"/proc/{self.process.pid}/task/{tid or self.process.pid}/stat"))

    def batch_stats(self) -> tuple[float, float]:
        """(sum, count) of the server's plans-per-world-model-batch histogram."""
        import httpx

        text = httpx.get(f"http://127.0.0.1:{self.http_port}/metrics", timeout=30).text
        total = count = 0.0
        for line in text.splitlines():
            if line.startswith("wmvae_step_requests_sum"):
                total += float(line.split()[-1])
            elif line.startswith("wmvae_step_requests_count"):
                count += float(line.split()[-1])
        return total, count

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.process.kill()


def make_checkpoint(folder: Path, preset: str = "cpu") -> Path:
    """A world model of ``preset`` (``cpu`` by default) with random weights, saved as a checkpoint."""
    import torch

    from wmvae.checkpoint import save_checkpoint
    from wmvae.presets import world_model_preset
    from wmvae.world_model import WorldModel

    torch.manual_seed(0)
    model = WorldModel.build(world_model_preset(preset, scene="bench", encoder_weights="random")).eval()
    return save_checkpoint(model, folder / "bench")


def model_info(server: ServerProcess) -> dict:
    import httpx

    return httpx.get(f"http://127.0.0.1:{server.http_port}/v1/models", timeout=30).json()["models"][0]


# --- clients ---------------------------------------------------------------------------------------
def _png(rng: np.random.Generator, size: int) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(rng.integers(0, 256, (size, size, 3), dtype=np.uint8)).save(buffer, format="PNG")
    return buffer.getvalue()


def _inputs(info: dict, seed: int, images: bool) -> tuple:
    """(start, goal): PNG bytes, or float32 latents (N, D)."""
    rng = np.random.default_rng(seed)
    if images:
        return _png(rng, info["image_size"]), _png(rng, info["image_size"])
    n, d = info["latent_shape"]
    return rng.normal(size=(n, d)).astype("<f4"), rng.normal(size=(n, d)).astype("<f4")


def _settings(args: argparse.Namespace, seed: int) -> dict:
    return {
        "horizon": args.horizon, "samples": args.samples, "topk": args.topk, "iterations": args.iterations,
        "novelty_weight": args.novelty_weight, "seed": seed,
    }


def http_caller(server: ServerProcess, info: dict, args: argparse.Namespace):
    import httpx

    client = httpx.Client(base_url=f"http://127.0.0.1:{server.http_port}", timeout=3600)

    def call(seed: int) -> None:
        start, goal = _inputs(info, seed, args.images)
        body = _settings(args, seed)
        for name, value in (("start", start), ("goal", goal)):
            if args.images:
                body[f"{name}_image"] = base64.b64encode(value).decode()
            else:
                body[f"{name}_latent"] = {"data": base64.b64encode(value.tobytes()).decode(), "shape": list(value.shape)}
        response = client.post("/v1/plan", json=body)
        response.raise_for_status()

    return call, client.close


def grpc_caller(server: ServerProcess, info: dict, args: argparse.Namespace):
    import grpc

    from protos.grpc_gen import planner_pb2 as pb
    from protos.grpc_gen import planner_pb2_grpc as pb_grpc

    channel = grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}")
    stub = pb_grpc.PlannerStub(channel)

    def call(seed: int) -> None:
        start, goal = _inputs(info, seed, args.images)
        request = pb.PlanRequest(**_settings(args, seed))
        if args.images:
            request.start_image, request.goal_image = start, goal
        else:
            request.start_latent.CopyFrom(pb.Tensor(shape=list(start.shape), data=start.tobytes(), dtype="float32"))
            request.goal_latent.CopyFrom(pb.Tensor(shape=list(goal.shape), data=goal.tobytes(), dtype="float32"))
        stub.Plan(request, timeout=3600)

    return call, channel.close


CALLERS = {"http": http_caller, "grpc": grpc_caller}


def run_cell(server: ServerProcess, info: dict, transport: str, clients: int, args: argparse.Namespace, seed0: int) -> Cell:
    """``clients`` threads, each sending ``plans_per_client`` plans back to back."""
    latencies: list[float] = []
    errors: list[BaseException] = []
    lock = threading.Lock()
    barrier = threading.Barrier(clients + 1)

    def client(index: int) -> None:
        call, close = CALLERS[transport](server, info, args)
        try:
            barrier.wait()
            for k in range(args.plans_per_client):
                t0 = time.perf_counter()
                try:
                    call(seed0 + index * args.plans_per_client + k)
                except Exception as exc:  # counted and reported; the cell goes on
                    with lock:
                        errors.append(exc)
                    continue
                with lock:
                    latencies.append(time.perf_counter() - t0)
        finally:
            close()

    threads = [threading.Thread(target=client, args=(i,), daemon=True) for i in range(clients)]
    for t in threads:
        t.start()
    batches0, cpu0 = server.batch_stats(), server.cpu_seconds()
    barrier.wait()
    start = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    batches1, cpu1 = server.batch_stats(), server.cpu_seconds()
    if errors:
        print(f"  {len(errors)} failed plans, first: {errors[0]!r}", file=sys.stderr)
    done = len(latencies)
    ms = np.asarray(latencies) * 1000 if latencies else np.asarray([np.nan])
    steps = batches1[1] - batches0[1]
    return Cell(
        transport=transport, batching=server.batching, clients=clients, plans=done, wall_s=wall,
        plans_per_s=done / wall if wall > 0 else float("nan"),
        p50_ms=float(np.percentile(ms, 50)), p99_ms=float(np.percentile(ms, 99)),
        plans_per_batch=(batches1[0] - batches0[0]) / steps if steps else float("nan"),
        server_cpu_s_per_plan=(cpu1 - cpu0) / done if done else float("nan"), errors=len(errors),
    )


def median_cell(cells: list[Cell]) -> Cell:
    """Field-wise medians of the repeats of one cell."""
    first = cells[0]
    numeric = {k: statistics.median(getattr(c, k) for c in cells) for k in ("wall_s", "plans_per_s", "p50_ms", "p99_ms", "plans_per_batch", "server_cpu_s_per_plan")}
    return Cell(transport=first.transport, batching=first.batching, clients=first.clients, plans=first.plans,
                errors=sum(c.errors for c in cells), **numeric)


def machine() -> str:
    import torch

    load = os.getloadavg() if hasattr(os, "getloadavg") else ("?",) * 3
    return (
        f"{platform.platform()}, {platform.processor() or platform.machine()}, {os.cpu_count()} logical CPUs, "
        f"Python {platform.python_version()}, torch {torch.__version__}, load average {load[0]:.1f}/{load[1]:.1f}/{load[2]:.1f}"
    )


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, help="checkpoint to serve (default: cpu preset, random weights)")
    parser.add_argument("--clients", default="1,2,4,8,16", help="concurrency levels, comma-separated")
    parser.add_argument("--plans-per-client", type=int, default=1)
    parser.add_argument("--transports", default="http,grpc")
    parser.add_argument("--horizon", type=int, default=3)
    parser.add_argument("--samples", type=int, default=16)
    parser.add_argument("--topk", type=int, default=4)
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--novelty-weight", type=float, default=0.5, help="w of eq. 4 (0 skips the VAE during planning)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads of each server")
    parser.add_argument("--precision", default="auto", choices=PRECISIONS, help="the servers' --precision")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--images", action="store_true", help="send PNG images (encoded by the server) instead of latents")
    parser.add_argument("--json", type=Path, help="also write the results here")
    return parser.parse_args(argv)


def measure(args: argparse.Namespace, levels: list[int], transports: list[str]) -> list[Cell]:
    """Every (transport, clients) cell on the batching and the non-batching server, the two
    alternating within each cell; the medians over ``--repeats``."""
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = args.checkpoint or make_checkpoint(Path(tmp))
        servers = [ServerProcess(checkpoint, args, batching=True), ServerProcess(checkpoint, args, batching=False)]
        try:
            info = model_info(servers[0])
            what = "checkpoint " + str(args.checkpoint) if args.checkpoint else "cpu preset, random weights"
            print(
                f"model: {info['name']} ({what}), encoder {info['encoder']} at {info['image_size']} px, latent "
                f"{info['latent_shape']}; plans: horizon {args.horizon}, samples {args.samples}, top-k {args.topk}, "
                f"iterations {args.iterations}, w {args.novelty_weight}, {'images' if args.images else 'latents'} in; "
                f"{args.plans_per_client} plans per client, {args.repeats} repeat(s), {args.threads} torch threads per server"
            )
            results: dict[tuple, list[Cell]] = {}
            seed = 0
            for _ in range(args.repeats):
                for transport in transports:
                    for clients in levels:
                        for server in servers:  # alternate on / off within each cell
                            cell = run_cell(server, info, transport, clients, args, seed)
                            seed += clients * args.plans_per_client
                            results.setdefault((transport, server.batching, clients), []).append(cell)
                            print(f"  ... {transport} batching={'on' if server.batching else 'off'} clients={clients}: "
                                  f"{cell.plans_per_s:.3f} plans/s", file=sys.stderr, flush=True)
        finally:
            for server in servers:
                server.stop()
    return [median_cell(v) for v in results.values()]


def print_results(cells: list[Cell], transports: list[str], levels: list[int]) -> None:
    """The Markdown table of the cells, then batching's throughput gain per (transport, clients)."""
    print("| transport | batching | clients | plans | plans/s | p50 ms | p99 ms | plans per WM batch | server CPU s/plan |")
    print("|---|---|---|---|---|---|---|---|---|")
    for c in sorted(cells, key=lambda c: (c.transport, not c.batching, c.clients)):
        print(
            f"| {c.transport} | {'on' if c.batching else 'off'} | {c.clients} | {c.plans} | {c.plans_per_s:.3f} | "
            f"{c.p50_ms:.0f} | {c.p99_ms:.0f} | {c.plans_per_batch:.2f} | {c.server_cpu_s_per_plan:.2f} |"
        )
    print()
    for transport in transports:
        for clients in levels:
            on = next(c for c in cells if (c.transport, c.batching, c.clients) == (transport, True, clients))
            off = next(c for c in cells if (c.transport, c.batching, c.clients) == (transport, False, clients))
            print(f"{transport} clients={clients}: batching on/off throughput x{on.plans_per_s / off.plans_per_s:.2f}")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    levels = [int(c) for c in args.clients.split(",")]
    transports = [t.strip() for t in args.transports.split(",")]

    print("command: python benchmarks/bench_server.py " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:])))
    print(f"machine: {machine()}")
    cells = measure(args, levels, transports)
    print(f"machine at the end: load average {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else "")
    print()
    print_results(cells, transports, levels)
    if args.json:
        args.json.write_text(json.dumps([asdict(c) for c in cells], indent=2))
    return 0 if all(c.errors == 0 for c in cells) else 1


if __name__ == "__main__":
    sys.exit(main())
