"""How much of the scene can be read out of the frozen encoder's latents, by readout depth.

    python benchmarks/encoder_probe.py --data DATA.h5 --heldout HELDOUT.h5 [--layers -1,4,2,0]
        [--encoder dinov2_vits14] [--weights random] [--image-size 112] [--grid 8] [--json OUT.json]

A world model can only predict, and a planner only aim at, what the latents hold. For each
readout depth (``encoder.layers``: -1 the full encoder, 0 the patch embedding alone), the
frames of DATA and HELDOUT are encoded (through the latent cache of ``wmvae train``) and a
ridge-regression probe maps a latent (N x D, flattened) to the particles' occupancy grid
(``--grid`` x ``--grid`` cells over the scene's workspace, the share of particles in each).
The probe is fit on DATA and scored on HELDOUT: R^2 of the occupancy (1: read out exactly,
0: no better than the mean grid). The ridge strength is picked on a tenth of DATA.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch

from wmvae.training.cache import cached_latents
from wmvae.training.data import open_training_data
from wmvae.world_model import encoder_from_config
from wmvae.config import EncoderConfig, WorldModelConfig


def occupancy(particles: np.ndarray, low: np.ndarray, high: np.ndarray, grid: int) -> np.ndarray:
    """(M, P, 3) metres -> (M, grid * grid): share of the particles in each cell of the workspace."""
    xy = (particles[..., :2] - low) / (high - low)
    cell = np.clip((xy * grid).astype(np.int64), 0, grid - 1)
    flat = cell[..., 0] * grid + cell[..., 1]
    out = np.zeros((particles.shape[0], grid * grid))
    for m in range(particles.shape[0]):
        np.add.at(out[m], flat[m], 1.0)
    return out / particles.shape[1]


def ridge_fit_predict(x: np.ndarray, y: np.ndarray, x_test: np.ndarray, alpha: float) -> np.ndarray:
    """Ridge regression in its dual form (samples << features): predictions for x_test."""
    mean_x, mean_y = x.mean(0), y.mean(0)
    xc, xt = x - mean_x, x_test - mean_x
    gram = xc @ xc.T
    coef = np.linalg.solve(gram + alpha * np.trace(gram) / len(gram) * np.eye(len(gram)), y - mean_y)
    return xt @ (xc.T @ coef) + mean_y


def r2(pred: np.ndarray, y: np.ndarray) -> float:
    return float(1.0 - ((pred - y) ** 2).sum() / ((y - y.mean(0)) ** 2).sum())


def load(path: str, encoder, grid: int) -> tuple[np.ndarray, np.ndarray]:
    with open_training_data(path) as data:
        latents, _ = cached_latents(encoder, data.images, data_sha256=data.sha256, precision="auto")
        particles = np.asarray(data.dataset.particles, dtype=np.float64)
        low = np.asarray(data.action_low[:2], dtype=np.float64)
        high = np.asarray(data.action_high[:2], dtype=np.float64)
    e, t = latents.shape[:2]
    x = latents.reshape(e * t, -1).double().numpy()
    return x, occupancy(particles.reshape(e * t, *particles.shape[2:]), low, high, grid)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True)
    p.add_argument("--heldout", required=True)
    p.add_argument("--layers", default="-1,4,2,0")
    p.add_argument("--encoder", default="dinov2_vits14")
    p.add_argument("--weights", default="random")
    p.add_argument("--image-size", type=int, default=112)
    p.add_argument("--grid", type=int, default=8)
    p.add_argument("--json", default="")
    args = p.parse_args()
    torch.manual_seed(0)
    rows = []
    for layers in [int(v) for v in args.layers.split(",")]:
        cfg = WorldModelConfig(encoder=EncoderConfig(name=args.encoder, weights=args.weights, image_size=args.image_size, layers=layers))
        encoder = encoder_from_config(cfg, "cpu")
        x, y = load(args.data, encoder, args.grid)
        x_test, y_test = load(args.heldout, encoder, args.grid)
        cut = len(x) * 9 // 10  # the data is episode-major: the last tenth is whole episodes
        alphas = [1e-3, 1e-2, 1e-1, 1.0]
        best = max(alphas, key=lambda a: r2(ridge_fit_predict(x[:cut], y[:cut], x[cut:], a), y[cut:]))
        score = r2(ridge_fit_predict(x, y, x_test, best), y_test)
        rows.append({"layers": layers, "readout": encoder.readout_name, "r2_heldout": round(score, 4), "ridge_alpha": best})
        print(f"{encoder.readout_name:<20} occupancy R^2 on held-out frames {score:.3f} (ridge alpha {best:g})", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"encoder": args.encoder, "weights": args.weights, "image_size": args.image_size, "grid": args.grid, "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
