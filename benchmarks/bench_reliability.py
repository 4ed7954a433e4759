"""Reliability runs against a ``wmvae serve`` subprocess on loopback; each prints its figures.

    python benchmarks/bench_reliability.py fuzz [--requests 50000] [--grpc-messages 2000]
    python benchmarks/bench_reliability.py overload [--seconds 60] [--clients 16,64] [--deadline 2]
    python benchmarks/bench_reliability.py refusal-cost [--requests 1000]
    python benchmarks/bench_reliability.py memory [--images 64 (0: the plans alone)] [--image-side 4096] [--plans 4096x64,1024x64] [--plan-timeout 3600]
    python benchmarks/bench_reliability.py connections [--idle 1000] [--slow 200] [--seconds 30] [--nofile 1024]
    python benchmarks/bench_reliability.py soak [--minutes 30] [--clients 16]
    options before the command: [--checkpoint DIR] [--preset cpu|tiny] [--threads 2] [--precision auto]
        [--server-arg=--max-queue=8 ...] (extra `wmvae serve` arguments)

Without ``--checkpoint`` a world model of ``--preset`` (default ``cpu``, the demo's size)
is built with random weights (only the server's behaviour is measured). The targets these
runs check are listed in docs/benchmarks.md; ``connections`` and ``soak`` live in bench_connections.py.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import itertools
import json
import multiprocessing
import random
import sys
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path
from typing import Iterator

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_server import ServerProcess, make_checkpoint, model_info  # noqa: E402

SMALL_PLAN = {"horizon": 3, "samples": 16, "topk": 4, "iterations": 3}


# --- the server and what it uses -------------------------------------------------------------
class RssSampler:
    """Samples a process's resident memory every ``period_s`` in a thread."""

    def __init__(self, pid: int, period_s: float = 0.2) -> None:
        self.pid, self.period_s, self.samples = pid, period_s, []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def rss(self) -> int:
        for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
        return 0

    def _run(self) -> None:
        start = time.monotonic()
        while not self._stop.wait(self.period_s):
            try:
                self.samples.append((time.monotonic() - start, self.rss()))
            except OSError:
                return

    def stop(self) -> list[tuple[float, int]]:
        self._stop.set()
        self._thread.join(5)
        return self.samples


def start_server(args: argparse.Namespace, extra: list[str] | None = None, prefix: list[str] | None = None) -> ServerProcess:
    checkpoint = args.checkpoint or make_checkpoint(Path(tempfile.mkdtemp(prefix="wmvae-rel-")), args.preset)
    return ServerProcess(checkpoint, args, batching=True, extra=[*args.server_arg, *(extra or [])], prefix=prefix)


@contextlib.contextmanager
def serving(args: argparse.Namespace, prefix: list[str] | None = None) -> Iterator[tuple[ServerProcess, dict, str]]:
    """(server, its model's info, its HTTP base URL) while the block runs; stopped after."""
    server = start_server(args, prefix=prefix)
    try:
        yield server, model_info(server), f"http://127.0.0.1:{server.http_port}"
    finally:
        server.stop()


def latent_body(info: dict, rng: np.random.Generator, **settings) -> dict:
    n, d = info["latent_shape"]

    def latent() -> dict:
        return {"data": base64.b64encode(rng.normal(size=(n, d)).astype("<f4").tobytes()).decode(), "shape": [n, d]}

    return {"start_latent": latent(), "goal_latent": latent(), **SMALL_PLAN, "seed": int(rng.integers(2**31)), **settings}


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def mib(nbytes: float) -> float:
    return nbytes / 2**20


# --- fuzz ------------------------------------------------------------------------------------------
JUNK_VALUES = [None, True, False, 0, -1, 2**63, 1e308, -0.0, "", "16", "x" * 1000, [], [1, "a"], {}, {"a": [None]}, 1.5]


def fuzz_body(info: dict, rng: random.Random, nrng: np.random.Generator) -> tuple[str, str, bytes, str]:
    """(method, path, body, content type) of one fuzzed request (about 4 % valid plans)."""
    kind = rng.random()
    if kind < 0.04:
        return "POST", "/v1/plan", json.dumps(latent_body(info, nrng, samples=8, iterations=1)).encode(), "application/json"
    path = rng.choice(["/v1/plan", "/v1/rollout", "/v1/novelty", "/v1/models", "/healthz", "/nope"])
    if kind < 0.15:
        return rng.choice(["GET", "PUT", "DELETE", "POST"]), path, b"", rng.choice(["", "application/json", "text/plain"])
    if kind < 0.3:
        return "POST", path, bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 400))), "application/json"
    body = latent_body(info, nrng, samples=4, iterations=1)
    for _ in range(rng.randint(1, 3)):
        key = rng.choice([*body, "warm_start", "novelty_weight", "deadline_s", "model", "actions", "latents", "images", "zz"])
        body[key] = rng.choice(JUNK_VALUES)
    return "POST", path, json.dumps(body).encode(), "application/json" if rng.random() < 0.95 else "text/plain"


def run_fuzz(args: argparse.Namespace) -> None:
    import grpc
    import httpx

    with serving(args) as (server, info, base):
        doc = httpx.get(f"{base}/openapi.json", timeout=30).json()
        documented = {(p, m.upper()): {int(s) for s in op["responses"]} for p, ops in doc["paths"].items() for m, op in ops.items()}
        counts: dict[int, int] = {}
        problems: list[str] = []
        valid_ok, timed_out = [0], [0]
        lock = threading.Lock()

        def worker(index: int) -> None:
            rng, nrng = random.Random(index), np.random.default_rng(index)
            with httpx.Client(base_url=base, timeout=60) as c:
                for _ in range(args.requests // args.workers):
                    method, path, body, ctype = fuzz_body(info, rng, nrng)
                    headers = {"content-type": ctype} if ctype else {}
                    r = c.request(method, path, content=body, headers=headers)
                    allowed = documented.get((path, method), {400, 404, 405, 415})
                    with lock:
                        counts[r.status_code] = counts.get(r.status_code, 0) + 1
                        if r.status_code == 200 and path == "/v1/plan":
                            valid_ok[0] += 1
                        if r.status_code in (503, 504) and r.status_code in allowed:
                            timed_out[0] += 1  # a documented deadline or drain answer, not a failure
                        elif r.status_code >= 500 or (r.status_code not in allowed and r.status_code not in (404, 405)):
                            problems.append(f"{method} {path} -> {r.status_code}: {r.text[:200]}")

        t0 = time.perf_counter()
        with ThreadPoolExecutor(args.workers) as pool:
            list(pool.map(worker, range(args.workers)))
        wall = time.perf_counter() - t0
        invalid = 0
        with grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}") as ch:
            rng = random.Random(0)
            for i in range(args.grpc_messages):
                call = ch.unary_unary(f"/wmvae.v1.Planner/{rng.choice(['Plan', 'Rollout', 'Novelty'])}")
                try:
                    call(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 2048))), timeout=30)
                except grpc.RpcError as exc:
                    invalid += exc.code() == grpc.StatusCode.INVALID_ARGUMENT
        print(f"fuzz: {sum(counts.values())} HTTP requests in {wall:.0f} s; statuses {dict(sorted(counts.items()))}")
        print(f"  valid plans answered 200: {valid_ok[0]}; documented 503 / 504 (deadline, drain): {timed_out[0]}; "
              f">= 500 otherwise, or undocumented: {len(problems)}")
        for line in problems[:10]:
            print("   ", line)
        print(f"  malformed gRPC messages: {invalid} / {args.grpc_messages} INVALID_ARGUMENT "
              f"({100.0 * invalid / max(1, args.grpc_messages):.1f} %); server alive: {server.process.poll() is None}")


# --- overload --------------------------------------------------------------------------------------
CLIENTS_PER_PROCESS = 8
"""Load-generator threads per process: with 64 threads in one process, a refused client waits
for that process's GIL behind the others, and the clock would count it as the server's time."""

FIRST_BURST_S = 1.0
"""The first second of a run, when every client's first plan arrives together."""


def overload_clients(base: str, info: dict, indices: list[int], deadline_s: float, start_at: float,
                     seconds: float) -> tuple[list[float], list[tuple[float, float]], list[float], int]:
    """Clients ``indices`` (threads of this process) post small plans from ``start_at`` (epoch s)
    for ``seconds``; 429s back off as the client library would. Returns the latencies (s) of the
    completed plans, (sent at s after ``start_at``, latency s) of the 429s, the latencies of the
    other errors, and the count of client timeouts."""
    import httpx

    from client.retry import RetryPolicy, parse_retry_after

    policy = RetryPolicy()
    ok, refused, late, timeouts = [], [], [], [0]

    def client(index: int) -> None:
        nrng = np.random.default_rng(index)
        bodies = [json.dumps(latent_body(info, nrng, deadline_s=deadline_s)).encode() for _ in range(4)]
        time.sleep(max(0.0, start_at - time.time()))
        end = time.perf_counter() + seconds
        with httpx.Client(base_url=base, timeout=deadline_s + 10) as c:
            for body in itertools.cycle(bodies):
                if time.perf_counter() >= end:
                    break
                t0, sent_at = time.perf_counter(), time.time() - start_at
                try:
                    r = c.post("/v1/plan", content=body, headers={"content-type": "application/json"})
                except httpx.TimeoutException:
                    timeouts[0] += 1
                    continue
                dt = time.perf_counter() - t0
                if r.status_code == 200:
                    ok.append(dt)
                elif r.status_code == 429:
                    refused.append((sent_at, dt))
                    time.sleep(policy.backoff(1, parse_retry_after(r.headers.get("retry-after"))))
                else:
                    late.append(dt)

    with ThreadPoolExecutor(len(indices)) as pool:
        list(pool.map(client, indices))
    return ok, refused, late, timeouts[0]


def run_overload(args: argparse.Namespace) -> None:
    import httpx

    with serving(args) as (_, info, base):
        seen_refusals: dict[float, float] = {}
        for clients in args.clients:
            groups = [list(range(i, min(i + CLIENTS_PER_PROCESS, clients))) for i in range(0, clients, CLIENTS_PER_PROCESS)]
            start_at = time.time() + 2.0  # every process is up and has encoded its bodies by then
            ok, refused, late, timeouts = [], [], [], 0
            with ProcessPoolExecutor(len(groups), mp_context=multiprocessing.get_context("spawn")) as pool:
                parts = [pool.submit(overload_clients, base, info, group, args.deadline, start_at, args.seconds) for group in groups]
                for part in parts:
                    o, r, la, t = part.result()
                    ok, refused, late, timeouts = ok + o, refused + r, late + la, timeouts + t
            refused_at, refused = [at for at, _ in refused], [dt for _, dt in refused]
            print(f"overload {clients} clients ({len(groups)} processes), {args.seconds:.0f} s, deadline {args.deadline} s: "
                  f"{len(ok) / args.seconds:.2f} plans/s completed (p50 {percentile(ok, 50) * 1e3:.0f} ms, "
                  f"p99 {percentile(ok, 99) * 1e3:.0f} ms); {len(refused)} x 429 (p50 {percentile(refused, 50) * 1e3:.1f} ms, "
                  f"p99 {percentile(refused, 99) * 1e3:.1f} ms); {len(late)} other errors "
                  f"(504 for deadlines, p50 {percentile(late, 50) * 1e3:.0f} ms); {timeouts} client timeouts")
            # Bursts of plans sent at the same instant (every client's first; a batch answered
            # together) are answered one after another by the loop: their refusals queue.
            slow = [at for at, dt in zip(refused_at, refused) if dt > 0.05]
            steady = [dt for at, dt in zip(refused_at, refused) if at >= FIRST_BURST_S]
            print(f"  429s over 50 ms: {len(slow)}, {sum(at < FIRST_BURST_S for at in slow)} of them sent in the first "
                  f"{FIRST_BURST_S:.0f} s (the clients' simultaneous first plans); 429 p99 of those sent later "
                  f"{percentile(steady, 99) * 1e3:.1f} ms ({len(steady)})")
            metrics = httpx.get(f"{base}/metrics", timeout=30).text
            reasons = [line for line in metrics.splitlines() if line.startswith("wmvae_engine_rejected_total")]
            print("  server, so far: " + "; ".join(reasons))
            # Where a slow refusal lost its time: the server's own clock starts when the request
            # reaches the app, so a client-side tail that the server does not see lay before that
            # (connection accept, the event loop's turn, the client's own scheduling).
            counts = refusal_latency_counts(metrics)
            fresh = {le: n - seen_refusals.get(le, 0) for le, n in counts.items()}
            seen_refusals = counts
            total = fresh.get(float("inf"), 0)
            if total:
                print(f"  server-side, this run: {total:.0f} x 429 over HTTP, {total - fresh.get(0.05, 0):.0f} of them over 50 ms "
                      f"and {total - fresh.get(0.1, 0):.0f} over 100 ms from reaching the app to the answer")


def run_refusal_cost(args: argparse.Namespace) -> None:
    """The event loop's CPU per refused plan: two clients keep the engine busy with long plans,
    a third sends small plans with 2 s deadlines, one at a time, each refused (429) as late."""
    import httpx

    with serving(args) as (server, info, base):
        small = json.dumps(latent_body(info, np.random.default_rng(0), deadline_s=2.0)).encode()
        long_plan = {**latent_body(info, np.random.default_rng(1)), "samples": 1024, "topk": 64, "horizon": 5, "iterations": 30}
        stop = threading.Event()

        def keep_busy() -> None:
            with httpx.Client(base_url=base, timeout=600) as c:
                while not stop.is_set():
                    try:
                        c.post("/v1/plan", json=long_plan)
                    except httpx.HTTPError:  # the server stops at the end of the run
                        return

        busy = [threading.Thread(target=keep_busy, daemon=True) for _ in range(2)]
        for thread in busy:
            thread.start()
        time.sleep(5)  # the long plans are admitted and the engine's rate is measured
        codes: dict[int, int] = {}
        latencies = []
        with httpx.Client(base_url=base, timeout=30) as c:
            for _ in range(50):  # warm-up: connection, code paths
                c.post("/v1/plan", content=small, headers={"content-type": "application/json"})
            loop_cpu = server.thread_cpu_seconds()  # the main thread runs both transports' event loop
            for _ in range(args.requests):
                t0 = time.perf_counter()
                r = c.post("/v1/plan", content=small, headers={"content-type": "application/json"})
                latencies.append(time.perf_counter() - t0)
                codes[r.status_code] = codes.get(r.status_code, 0) + 1
            loop_cpu = server.thread_cpu_seconds() - loop_cpu
        stop.set()
        print(f"refusal cost, {args.requests} sequential small plans behind long ones: statuses {codes}; client p50 "
              f"{percentile(latencies, 50) * 1e3:.2f} ms, p99 {percentile(latencies, 99) * 1e3:.2f} ms; event-loop thread CPU "
              f"{loop_cpu / args.requests * 1e3:.2f} ms per request")


def refusal_latency_counts(metrics_text: str) -> dict[float, float]:
    """le -> cumulative count of the server's latency histogram for HTTP plans answered 429
    (counted under the code RESOURCE_EXHAUSTED)."""
    from prometheus_client.parser import text_string_to_metric_families

    out: dict[float, float] = {}
    for family in text_string_to_metric_families(metrics_text):
        if family.name != "wmvae_request_latency_seconds":
            continue
        for sample in family.samples:
            labels = sample.labels
            if (sample.name.endswith("_bucket") and labels.get("code") == "RESOURCE_EXHAUSTED" and labels.get("operation") == "plan"
                    and labels.get("transport") == "http"):
                out[float(labels["le"])] = sample.value
    return out


# --- memory ----------------------------------------------------------------------------------------
def run_memory(args: argparse.Namespace) -> None:
    import httpx

    from PIL import Image

    with serving(args) as (server, info, base):
        sampler = RssSampler(server.process.pid)
        baseline = sampler.rss()
        metrics = httpx.get(f"{base}/metrics", timeout=30).text
        budget = next(float(line.split()[-1]) for line in metrics.splitlines() if line.startswith("wmvae_memory_budget_bytes"))
        print(f"memory: baseline RSS {mib(baseline):.0f} MiB, budget {mib(budget):.0f} MiB on top of it")
        nrng = np.random.default_rng(0)
        for samples, horizon in args.plans:
            first = len(sampler.samples)
            t0 = time.perf_counter()
            try:
                r = httpx.post(f"{base}/v1/plan", json=latent_body(info, nrng, samples=samples, horizon=horizon, iterations=2, topk=30),
                               timeout=args.plan_timeout)
                outcome = f"HTTP {r.status_code}" + ("" if r.status_code == 200 else ": " + r.text[:200])
            except httpx.TimeoutException:
                outcome = f"no answer within the client's {args.plan_timeout:g} s (the peak is of that time)"
            peak = max((rss for _, rss in sampler.samples[first:]), default=sampler.rss())
            print(f"  plan {samples} samples x {horizon} steps x 2 iterations: {time.perf_counter() - t0:.1f} s, peak RSS "
                  f"{mib(peak):.0f} MiB ({mib(peak - baseline):.0f} MiB over the baseline); {outcome}", flush=True)
        if args.images == 0:  # the plans alone (``--images 0``)
            sampler.stop()
            return
        import io

        buffer = io.BytesIO()
        Image.new("RGB", (args.image_side, args.image_side), (90, 120, 150)).save(buffer, format="PNG")
        image = base64.b64encode(buffer.getvalue()).decode()
        body = {"start_image": image, "goal_image": image, **SMALL_PLAN}
        first = len(sampler.samples)
        t0 = time.perf_counter()
        with ThreadPoolExecutor(args.images) as pool:
            codes = list(pool.map(lambda _: httpx.post(f"{base}/v1/plan", json=body, timeout=600).status_code, range(args.images)))
        peak = max((rss for _, rss in sampler.stop()[first:]), default=baseline)
        time.sleep(3)
        after = RssSampler(server.process.pid).rss()
        print(f"  {args.images} concurrent plans with two {args.image_side}^2 PNGs ({len(buffer.getvalue()) // 1024} KiB each): "
              f"statuses {dict((c, codes.count(c)) for c in set(codes))} in {time.perf_counter() - t0:.1f} s; peak RSS "
              f"{mib(peak):.0f} MiB ({mib(peak - baseline):.0f} over the baseline, budget {mib(budget):.0f}); "
              f"{mib(after - baseline):.0f} MiB over the baseline 3 s later")


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",")]


def _plan_sizes(text: str) -> list[tuple[int, int]]:
    """'4096x64,1024x64' -> [(samples, horizon), ...]; '' -> none."""
    sizes = []
    for item in filter(None, (v.strip() for v in text.split(","))):
        samples, sep, horizon = item.partition("x")
        if not (sep and samples.isdigit() and horizon.isdigit()):
            raise argparse.ArgumentTypeError(f"plan sizes are SAMPLESxHORIZON separated by commas, got {item!r}")
        sizes.append((int(samples), int(horizon)))
    return sizes


COMMANDS = {
    "fuzz": (run_fuzz, {"requests": (int, 50_000), "grpc-messages": (int, 2_000), "workers": (int, 8)}),
    "overload": (run_overload, {"seconds": (float, 60.0), "clients": (_ints, [16, 64]), "deadline": (float, 2.0)}),
    "memory": (run_memory, {"images": (int, 64), "image-side": (int, 4096), "plans": (_plan_sizes, [(4096, 64), (1024, 64)]),
                            "plan-timeout": (float, 3600.0)}),
    "refusal-cost": (run_refusal_cost, {"requests": (int, 1000)}),
}
"""Subcommand -> (runner, {option: (type, default)})."""


def main(argv: list[str] | None = None) -> int:
    from bench_connections import CONNECTION_COMMANDS

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path)
    parser.add_argument("--preset", default="cpu", choices=["cpu", "tiny"])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--precision", default="auto")
    parser.add_argument("--server-arg", action="append", default=[], help="extra wmvae serve argument (repeatable)")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (run, options) in {**COMMANDS, **CONNECTION_COMMANDS}.items():
        command = sub.add_parser(name)
        for option, (kind, default) in options.items():
            command.add_argument(f"--{option}", type=kind, default=default)
        command.set_defaults(run=run)
    args = parser.parse_args(argv)
    args.run(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
