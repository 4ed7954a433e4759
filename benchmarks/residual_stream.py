"""What a trained predictor's residual stream carries: after the input and after every block,
the token's root mean square and the part of it that varies from frame to frame; then the
predicted change against the true one. A predictor that has collapsed to copying shows a stream
that is almost all one constant vector and a predicted change near zero.

    python benchmarks/residual_stream.py runs/rope --data data/rope-heldout-24x20.h5 [--frames 240] [--cache-dir DIR]

The frames are the first of every held-out transition (up to ``--frames``), each with its
recorded action, run in float32 through the module itself (not the planning copy).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from wmvae.checkpoint import load_checkpoint  # noqa: E402
from wmvae.training.cache import cached_latents  # noqa: E402
from wmvae.training.data import open_training_data  # noqa: E402
from wmvae.training.windows import step_actions  # noqa: E402


def stream_rows(run_dir: str, data_path: str, frames: int, cache_dir: str | None = None) -> list[tuple[str, float, float]]:
    """(name, token rms, rms of the frame-to-frame part) after the input, every block and the final norm."""
    model = load_checkpoint(run_dir, parts=("transition",)).eval()
    net, f = model.transition, model.config.frameskip
    if model.config.history != 1:
        raise SystemExit(f"error: {run_dir}: this probe reads one-frame predictors (history {model.config.history})")
    with open_training_data(data_path) as data:
        latents, _ = cached_latents(
            model.encoder, data.images, data_sha256=data.sha256, cache_dir=cache_dir, precision="auto", progress=False
        )
        acts = model.normalize_actions(torch.as_tensor(step_actions(data.actions, f), dtype=torch.float32))
    steps = acts.shape[1]
    z = latents[:, :steps].reshape(-1, 1, *latents.shape[2:])[:frames]  # (B, 1, N, D)
    z_next = latents[:, f : f + steps].reshape(-1, 1, *latents.shape[2:])[:frames]
    a = acts.reshape(-1, 1, acts.shape[-1])[:frames]  # (B, 1, A)

    def row(name: str, x: torch.Tensor) -> tuple[str, float, float]:  # x (B, L, C)
        return name, float(x.pow(2).mean().sqrt()), float(x.var(0).mean().sqrt())

    rows = []
    with torch.no_grad():
        x = net.input_tokens(z, a)
        rows.append(row("input", x))
        for i, block in enumerate(net.blocks):
            x = block(x, None)
            rows.append(row(f"block {i}", x))
        rows.append(row("final norm", net.norm(x)))
        predicted = net(z, a) - z
    true = z_next - z
    rows.append(("predicted change", float(predicted.pow(2).mean().sqrt()), float(predicted.var(0).mean().sqrt())))
    rows.append(("true change", float(true.pow(2).mean().sqrt()), float(true.var(0).mean().sqrt())))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir")
    parser.add_argument("--data", required=True, help="held-out HDF5 data set of the run's scene")
    parser.add_argument("--frames", type=int, default=240, help="transitions to run (default 240)")
    parser.add_argument("--cache-dir", default=None, help="latent cache (default: wmvae's)")
    args = parser.parse_args()
    if args.frames < 2:
        raise SystemExit(f"error: --frames must be >= 2 (a spread over frames), got {args.frames}")
    print(f"{args.run_dir} on {args.data}")
    print("| where | token rms | frame-to-frame rms | varying share of the energy |")
    print("|---|---|---|---|")
    for name, rms, varying in stream_rows(args.run_dir, args.data, args.frames, args.cache_dir):
        print(f"| {name} | {rms:.4g} | {varying:.4g} | {(varying / rms) ** 2 if rms else 0:.2g} |")


if __name__ == "__main__":
    main()
