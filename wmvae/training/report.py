"""What a training run shows: per-epoch metrics, curves and a strip of decoded frames.

    RUN_DIR/metrics.jsonl       one JSON object per finished epoch: {"stage", "epoch", ...}
    RUN_DIR/curves.png          training and validation curves of the three stages
    RUN_DIR/val_rollout.png     a validation episode: its frames, the decoded true latents and,
                                under them, the decoded open-loop predictions
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

METRICS_FILE = "metrics.jsonl"
CURVES_FILE = "curves.png"
STRIP_FILE = "val_rollout.png"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only: no display on servers and in tests
    import matplotlib.pyplot as plt

    return plt


def _savefig(fig: Any, path: Path) -> None:
    # Rename into place so a viewer never opens a half-written PNG.
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)


class MetricsLog:
    """Append-only ``metrics.jsonl``; a resumed run appends, readers keep the last record per epoch."""

    def __init__(self, run_dir: str | Path) -> None:
        self.path = Path(run_dir) / METRICS_FILE

    def append(self, record: dict[str, Any]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a") as handle:
            handle.write(json.dumps(record, sort_keys=True) + "\n")
            handle.flush()
            os.fsync(handle.fileno())

    def truncate(self, stage: str, epochs: int) -> None:
        """Drop ``stage``'s records after epoch ``epochs``: logged by an earlier run whose state was
        not saved (a crash right after logging) or was deleted to retrain the stage."""
        if not self.path.is_file():
            return
        kept, dropped = [], 0
        for line in self.path.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                dropped += 1
                continue
            if record.get("stage") == stage and int(record.get("epoch", 0)) > epochs:
                dropped += 1
                continue
            kept.append(line)
        if dropped:
            tmp = self.path.with_name(f"{self.path.name}.{os.getpid()}.tmp")
            tmp.write_text("".join(line + "\n" for line in kept))
            os.replace(tmp, self.path)

    def records(self) -> list[dict[str, Any]]:
        """Every epoch's record in order; an epoch logged twice (a crash after logging) keeps its last."""
        if not self.path.is_file():
            return []
        latest: dict[tuple[str, int], dict[str, Any]] = {}
        for line in self.path.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut short by a crash
            latest[(record.get("stage", ""), int(record.get("epoch", 0)))] = record
        return list(latest.values())


def plot_curves(records: list[dict[str, Any]], path: str | Path) -> Path:
    """One panel per stage with its training loss and validation metrics (log scale)."""
    plt = _pyplot()
    panels = [
        ("transition", "transition model (latent MSE)", ["train_loss", "val_one_step_mse", "val_rollout_mse_last"]),
        ("vae", "novelty VAE", ["train_loss", "train_recon", "val_recon"]),
        ("decoder", "decoder (pixel MSE)", ["train_loss", "val_pixel_mse"]),
    ]
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8), layout="constrained")
    for ax, (stage, title, keys) in zip(axes, panels):
        rows = sorted((r for r in records if r.get("stage") == stage), key=lambda r: r["epoch"])
        for key in keys:
            points = [(r["epoch"], r[key]) for r in rows if isinstance(r.get(key), (int, float)) and r[key] > 0]
            if points:
                x, y = zip(*points)
                ax.plot(x, y, marker="o" if len(points) < 20 else None, label=key)
        ax.set_title(title)
        ax.set_xlabel("epoch")
        if any(line.get_ydata().size for line in ax.get_lines()):
            ax.set_yscale("log")
            ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    path = Path(path)
    _savefig(fig, path)
    plt.close(fig)
    return path


def save_strip(
    images: np.ndarray,
    decoded_true: np.ndarray,
    decoded_pred: np.ndarray,
    path: str | Path,
    *,
    history: int = 1,
    title: str = "",
) -> Path:
    """A (3 x T) grid: frames (T, S, S, 3) uint8, their decoded latents, and the decoded predictions.

    ``decoded_pred`` has T - history frames (predictions start after the observed history);
    the first ``history`` cells of that row show the decoded observed frames the rollout
    starts from.
    """
    plt = _pyplot()
    t = images.shape[0]
    fig, axes = plt.subplots(3, t, figsize=(1.6 * t, 5.2), squeeze=False, layout="constrained")
    rows = [
        ("frames", list(images)),
        ("decoded true z", list(decoded_true)),
        ("decoded predicted z", list(decoded_true[:history]) + list(decoded_pred)),
    ]
    for r, (label, frames) in enumerate(rows):
        for c in range(t):
            ax = axes[r][c]
            ax.imshow(frames[c])
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(label, fontsize=8)
            if r == 0:
                ax.set_title("observed" if c < history else f"step {c - history + 1}", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    path = Path(path)
    _savefig(fig, path)
    plt.close(fig)
    return path


def finite_or_none(value: float) -> float | None:
    """JSON has no NaN: map non-finite numbers to null."""
    return float(value) if math.isfinite(value) else None
