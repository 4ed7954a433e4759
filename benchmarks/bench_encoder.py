"""Latency and throughput of the frozen DINOv2 encoder.

    python benchmarks/bench_encoder.py [--names dinov2_vits14] [--sizes 224,112] [--batches 1,16]
                                       [--repeats 10] [--device cpu] [--dtype float32]

For each encoder, image size and batch, prints the median wall time of ``patch_tokens`` on
normalised input and of ``encode_images`` on uint8 frames (which adds the resize), and the
images per second. Weights are random (seeded): only speed is measured.
"""

from __future__ import annotations

import argparse
import logging
import platform
import statistics
import time
from typing import Callable

import numpy as np
import torch

from wmvae import encoders


def median_ms(fn: Callable[[], object], repeats: int, device: torch.device) -> float:
    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    fn()  # warm-up: allocations and the cached position-embedding table
    sync()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--names", default="dinov2_vits14", help="comma-separated encoder names")
    parser.add_argument("--sizes", default="224,112", help="comma-separated image sizes (multiples of 14)")
    parser.add_argument("--batches", default="1,16", help="comma-separated batch sizes")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args()
    logging.getLogger("wmvae.encoders").setLevel(logging.ERROR)  # the random-weights warning is expected here
    torch.set_num_threads(args.threads)
    device, dtype = torch.device(args.device), getattr(torch, args.dtype)
    cpu = platform.processor() or platform.machine()
    print(f"# {cpu}, torch {torch.__version__}, {args.threads} threads, {device}, {args.dtype}")
    print(f"{'encoder':22s} {'size':>5s} {'batch':>5s} {'patch_tokens ms':>16s} {'encode_images ms':>17s} {'images/s':>9s}")
    rng = np.random.default_rng(0)
    for name in args.names.split(","):
        for size in (int(s) for s in args.sizes.split(",")):
            enc = encoders.load(name, weights="random", image_size=size, device=device, dtype=dtype)
            for batch in (int(b) for b in args.batches.split(",")):
                x = torch.randn(batch, 3, size, size, device=device, dtype=dtype)
                frames = rng.integers(0, 256, size=(batch, size + 32, size + 32, 3), dtype=np.uint8)
                with torch.no_grad():
                    t_tokens = median_ms(lambda: enc.patch_tokens(x), args.repeats, device)
                t_images = median_ms(lambda: enc.encode_images(frames, batch_size=batch), args.repeats, device)
                print(f"{name:22s} {size:5d} {batch:5d} {t_tokens:16.1f} {t_images:17.1f} {1e3 * batch / t_tokens:9.1f}")


if __name__ == "__main__":
    main()
