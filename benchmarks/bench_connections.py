"""The ``connections`` and ``soak`` runs of bench_reliability.py (run them through it).

connections: holds ``--idle`` idle TCP connections on each transport and ``--slow``
slowloris HTTP connections (a byte of headers every 0.5 s), reopening whatever the server
closes, while probing ``/healthz`` and the gRPC health service every 50 ms on fresh
connections; prints the probes' p50 / p99 / max and failures, and the server's
connection closures. ``--nofile N`` starts the server under ``prlimit --nofile=N``.

soak: ``--clients`` clients send small plans back to back for ``--minutes``; prints
errors, plans/s and the slope of the server's resident memory after the first fifth.
"""

from __future__ import annotations

import argparse
import shutil
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from bench_reliability import RssSampler, latent_body, mib, percentile, serving


def _hold(port: int, count: int, stop: threading.Event, slow: bool, opened: list[int]) -> None:
    """Keep ``count`` connections to ``port`` open (slowloris: trickling headers) until ``stop``."""
    request = b"GET /healthz HTTP/1.1\r\nHost: localhost\r\nX-Pad: " + b"a" * 10_000
    socks: list[tuple[socket.socket, int]] = []
    while not stop.is_set():
        while len(socks) < count and not stop.is_set():
            try:
                socks.append((socket.create_connection(("127.0.0.1", port), timeout=2), 0))
                opened[0] += 1
            except OSError:
                time.sleep(0.05)
                break
        keep = []
        for s, sent in socks:
            try:
                if slow:
                    s.send(request[sent : sent + 1])
                    sent += 1
                else:
                    s.setblocking(False)
                    if s.recv(1024) == b"":
                        raise ConnectionResetError
            except BlockingIOError:
                pass
            except OSError:
                s.close()
                continue
            keep.append((s, sent))
        socks = keep
        time.sleep(0.5)
    for s, _ in socks:
        s.close()


def run_connections(args: argparse.Namespace) -> None:
    prefix = None
    if args.nofile:
        if shutil.which("prlimit") is None:
            raise SystemExit("--nofile needs prlimit (util-linux)")
        prefix = ["prlimit", f"--nofile={args.nofile}"]
    with serving(args, prefix=prefix) as (server, _, _base):
        _flood(args, server)


def _flood(args: argparse.Namespace, server) -> None:  # noqa: ANN001 - a ServerProcess
    import grpc
    import httpx
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    stop = threading.Event()
    opened = [0]
    holders = [
        threading.Thread(target=_hold, args=(server.http_port, args.idle, stop, False, opened), daemon=True),
        threading.Thread(target=_hold, args=(server.grpc_port, args.idle, stop, False, opened), daemon=True),
        threading.Thread(target=_hold, args=(server.http_port, args.slow, stop, True, opened), daemon=True),
    ]
    try:
        for t in holders:
            t.start()
        time.sleep(min(5.0, args.seconds / 4))
        http_ms, grpc_ms, failures = [], [], {"http": 0, "grpc": 0}
        end = time.monotonic() + args.seconds
        # A fresh connection per probe, as a load balancer's health check makes.
        probe = httpx.Client(timeout=2, limits=httpx.Limits(max_keepalive_connections=0))
        while time.monotonic() < end:
            t0 = time.perf_counter()
            try:
                ok = probe.get(f"http://127.0.0.1:{server.http_port}/healthz").status_code == 200
            except httpx.HTTPError:
                ok = False
            http_ms.append((time.perf_counter() - t0) * 1e3) if ok else failures.__setitem__("http", failures["http"] + 1)
            t0 = time.perf_counter()
            try:
                with grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}") as ch:
                    reply = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(), timeout=2)
                grpc_ms.append((time.perf_counter() - t0) * 1e3) if reply.status == 1 else failures.__setitem__("grpc", failures["grpc"] + 1)
            except grpc.RpcError:
                failures["grpc"] += 1
            time.sleep(0.05)
        stop.set()
        closures = [line for line in httpx.get(f"http://127.0.0.1:{server.http_port}/metrics", timeout=10).text.splitlines()
                    if line.startswith("wmvae_connections_closed_total")]
        print(f"connections: {args.idle} idle per transport + {args.slow} slowloris HTTP for {args.seconds:.0f} s "
              f"({opened[0]} opened in all){'; nofile ' + str(args.nofile) if args.nofile else ''}")
        for name, ms in (("/healthz", http_ms), ("gRPC health", grpc_ms)):
            print(f"  {name}: {len(ms)} answered, p50 {percentile(ms, 50):.1f} ms, p99 {percentile(ms, 99):.1f} ms, "
                  f"max {max(ms, default=float('nan')):.1f} ms; failures {failures['http' if name == '/healthz' else 'grpc']}")
        print("  " + "; ".join(closures))
    finally:
        stop.set()


def run_soak(args: argparse.Namespace) -> None:
    import httpx

    with serving(args) as (server, info, base):
        sampler = RssSampler(server.process.pid, period_s=10.0)
        end = time.perf_counter() + args.minutes * 60
        done, errors = [0], []

        def client(index: int) -> None:
            nrng = np.random.default_rng(index)
            with httpx.Client(base_url=base, timeout=120) as c:
                while time.perf_counter() < end:
                    try:
                        r = c.post("/v1/plan", json=latent_body(info, nrng))
                        done[0] += r.status_code == 200
                        if r.status_code != 200:
                            errors.append(f"{r.status_code} {r.text[:100]}")
                    except httpx.HTTPError as exc:
                        errors.append(repr(exc))

        with ThreadPoolExecutor(args.clients) as pool:
            list(pool.map(client, range(args.clients)))
        samples = sampler.stop()
        warm = [(t, rss) for t, rss in samples if t >= 0.2 * args.minutes * 60]
        slope = np.polyfit([t / 60 for t, _ in warm], [mib(r) for _, r in warm], 1)[0] if len(warm) >= 3 else float("nan")
        print(f"soak: {args.clients} clients x {args.minutes:g} min: {done[0]} plans ({done[0] / (args.minutes * 60):.2f}/s), "
              f"{len(errors)} errors{' e.g. ' + errors[0] if errors else ''}; RSS {mib(samples[0][1]) if samples else 0:.0f} -> "
              f"{mib(samples[-1][1]) if samples else 0:.0f} MiB, slope after warm-up {slope:.2f} MiB/min")


CONNECTION_COMMANDS = {
    "connections": (run_connections, {"idle": (int, 1000), "slow": (int, 200), "seconds": (float, 30.0), "nofile": (int, 0)}),
    "soak": (run_soak, {"minutes": (float, 30.0), "clients": (int, 16)}),
}
"""Subcommand -> (runner, {option: (type, default)}), added to bench_reliability.py's."""
