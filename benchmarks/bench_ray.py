"""What a plan costs through Ray Serve (``wmvae serve --ray``) against the plain server.

Starts ``wmvae serve`` and ``wmvae serve --ray --ray-replicas 1`` (a local Ray instance) on the
same checkpoint (the cpu preset with random weights unless ``--checkpoint``), then sends the same
small latent plans to each, one at a time and alternating between the two, so that both see the
same machine. Prints the median and p90 round trip of each and their ratio.

    python benchmarks/bench_ray.py --plans 40
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_reliability import latent_body  # noqa: E402
from bench_server import ROOT, ServerProcess, make_checkpoint  # noqa: E402

START_TIMEOUT_S = 600.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_ray_serve(checkpoint: Path, args: argparse.Namespace) -> tuple[subprocess.Popen, str]:
    import httpx

    port = _free_port()
    cmd = [sys.executable, "-m", "wmvae.cli", "serve", "--checkpoint", str(checkpoint), "--ray", "--ray-replicas", "1",
           "--http-port", str(port), "--threads", str(args.threads), "--precision", args.precision]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    end = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"wmvae serve --ray exited with {proc.returncode}")
        try:
            if httpx.get(f"{url}/readyz", timeout=5).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        time.sleep(1)
    proc.kill()
    raise RuntimeError("wmvae serve --ray did not become ready")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plans", type=int, default=40, help="plans sent to each server (after 3 warm-up plans)")
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--precision", default="float32")
    args = ap.parse_args()
    if args.plans < 1:
        raise SystemExit("--plans must be >= 1")
    import httpx

    checkpoint = args.checkpoint or make_checkpoint(Path(tempfile.mkdtemp(prefix="wmvae-ray-")), args.preset)
    plain = ServerProcess(checkpoint, args, batching=True)
    ray_proc = None
    try:
        ray_proc, ray_url = _start_ray_serve(checkpoint, args)
        urls = {"plain": f"http://127.0.0.1:{plain.http_port}", "ray serve": ray_url}
        info = httpx.get(f"{urls['plain']}/v1/models", timeout=30).json()["models"][0]
        rng = np.random.default_rng(0)
        times: dict[str, list[float]] = {name: [] for name in urls}
        with httpx.Client(timeout=120) as c:
            for i in range(args.plans + 3):
                body = latent_body(info, rng)
                for name, url in urls.items():
                    t0 = time.perf_counter()
                    r = c.post(f"{url}/v1/plan", json=body)
                    elapsed = time.perf_counter() - t0
                    if r.status_code != 200:
                        raise RuntimeError(f"{name}: {r.status_code} {r.text[:200]}")
                    if i >= 3:
                        times[name].append(elapsed * 1e3)
        p50 = {name: float(np.median(v)) for name, v in times.items()}
        for name, v in times.items():
            print(f"{name}: {len(v)} plans, round trip p50 {p50[name]:.1f} ms, p90 {np.percentile(v, 90):.1f} ms")
        print(f"ray serve / plain (p50): {p50['ray serve'] / p50['plain']:.2f}x, +{p50['ray serve'] - p50['plain']:.1f} ms per plan")
    finally:
        plain.stop()
        if ray_proc is not None:
            ray_proc.send_signal(signal.SIGTERM)  # it takes the application down, then its local Ray
            try:
                ray_proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                pass
            try:
                os.killpg(ray_proc.pid, signal.SIGKILL)  # whatever of the local Ray is left
            except ProcessLookupError:
                pass


if __name__ == "__main__":
    main()
