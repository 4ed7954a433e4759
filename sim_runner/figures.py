"""Figures of the benchmark: the per-episode strip of Fig. 6 and the CD-against-w plot of Fig. 5.

The strip is composed with Pillow (no matplotlib start-up per episode); the plot uses
matplotlib's Agg backend, so nothing needs a display.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw

TILE = 128
"""Side of one frame in the strip, pixels: true frames (224 px) and decoded ones (the
model's size) are resized to one size so the rows line up."""
PAD = 4
LABEL_H = 14
BACKGROUND = (255, 255, 255)


def _tile(image: np.ndarray | None, size: int) -> Image.Image:
    if image is None:
        return Image.new("RGB", (size, size), (235, 235, 235))
    return Image.fromarray(np.asarray(image, dtype=np.uint8)).convert("RGB").resize((size, size), Image.BILINEAR)


def episode_strip(
    true_frames: Sequence[np.ndarray],
    predicted_frames: Sequence[np.ndarray | None],
    goal: np.ndarray,
    *,
    title: str = "",
    labels: Sequence[str] | None = None,
    tile: int = TILE,
) -> Image.Image:
    """Fig. 6: top row the observed states, bottom row the decoded predictions, goal last.

    ``true_frames`` are the start and the state after each executed action (K + 1 frames);
    ``predicted_frames`` the decoded predictions of the same K + 1 states (None where there
    is no prediction, e.g. the start). Both rows end with the goal image.
    """
    cols = max(len(true_frames), len(predicted_frames)) + 1
    width = cols * (tile + PAD) + PAD + 40
    title_h = LABEL_H + PAD if title else 0
    height = title_h + 2 * (tile + PAD) + LABEL_H + PAD
    canvas = Image.new("RGB", (width, height), BACKGROUND)
    draw = ImageDraw.Draw(canvas)
    if title:
        draw.text((PAD, PAD // 2), title, fill=(0, 0, 0))
    rows = [("true", list(true_frames)), ("pred", list(predicted_frames))]
    for r, (name, frames) in enumerate(rows):
        y = title_h + r * (tile + PAD) + PAD
        draw.text((PAD, y + tile // 2 - 6), name, fill=(0, 0, 0))
        for c in range(cols):
            x = 40 + c * (tile + PAD) + PAD
            image = goal if c == cols - 1 else (frames[c] if c < len(frames) else None)
            canvas.paste(_tile(image, tile), (x, y))
            if c == cols - 1:
                draw.rectangle([x - 1, y - 1, x + tile, y + tile], outline=(200, 30, 30), width=2)
    y = title_h + 2 * (tile + PAD) + PAD // 2
    names = list(labels) if labels is not None else ["start"] + [f"a{i}" for i in range(1, cols - 1)]
    names = names[: cols - 1] + ["goal"]
    for c, name in enumerate(names):
        draw.text((40 + c * (tile + PAD) + PAD + 2, y), name, fill=(60, 60, 60))
    return canvas


def _side_by_side(
    true_frames: Sequence[np.ndarray], predicted_frames: Sequence[np.ndarray | None], goal: np.ndarray, tile: int
) -> list[Image.Image]:
    """One canvas per step: the true state, the prediction and the goal side by side."""
    frames = []
    for t in range(len(true_frames)):
        canvas = Image.new("RGB", (3 * tile + 4 * PAD, tile + 2 * PAD + LABEL_H), BACKGROUND)
        draw = ImageDraw.Draw(canvas)
        pred = predicted_frames[t] if t < len(predicted_frames) else None
        for c, (name, image) in enumerate((("true", true_frames[t]), ("pred", pred), ("goal", goal))):
            x = PAD + c * (tile + PAD)
            canvas.paste(_tile(image, tile), (x, PAD))
            draw.text((x + 2, tile + PAD + 1), f"{name} t={t}" if c < 2 else name, fill=(0, 0, 0))
        frames.append(canvas)
    return frames


def episode_gif(
    true_frames: Sequence[np.ndarray], predicted_frames: Sequence[np.ndarray | None], goal: np.ndarray, path: Path, *, tile: int = TILE, ms: int = 600
) -> Path:
    """An animation: each frame shows the true state, the prediction and the goal side by side."""
    frames = _side_by_side(true_frames, predicted_frames, goal, tile)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=ms, loop=0)
    return path


VIDEO_FPS = 10
VIDEO_HOLD_S = 0.6
"""Seconds each step is shown (the GIF's 600 ms)."""


def episode_video(
    true_frames: Sequence[np.ndarray], predicted_frames: Sequence[np.ndarray | None], goal: np.ndarray, path: Path, *, tile: int = TILE
) -> Path:
    """The GIF's side-by-side frames as a WebM (VP9) video, which browsers play; needs
    opencv-python-headless (``pip install -e ".[video]"``). Its pip wheels cannot encode
    H.264, so MP4 / H.264 is out; VP9 in WebM is what they can write and Chromium plays."""
    try:
        import cv2
    except ImportError:
        raise RuntimeError('episode videos need opencv-python-headless: pip install -e ".[video]"') from None
    frames = _side_by_side(true_frames, predicted_frames, goal, tile)
    width, height = frames[0].size
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"VP90"), VIDEO_FPS, (width, height))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write a VP9 WebM video to {path}")
    try:
        hold = max(1, round(VIDEO_FPS * VIDEO_HOLD_S))
        for frame in frames:
            bgr = np.asarray(frame)[:, :, ::-1]  # OpenCV's channel order
            for _ in range(hold):
                writer.write(np.ascontiguousarray(bgr))
    finally:
        writer.release()
    return path


def plot_cd_against_weight(
    per_scene: dict[str, list[tuple[float, float, float, float, int]]],
    path: Path,
    *,
    title: str,
    units: str = "mm",
) -> Path:
    """Fig. 5: mean Chamfer distance against the novelty weight w, one panel per scene.

    ``per_scene[scene]`` is a list of (w, mean, ci_low, ci_high, n) rows; the error bars are
    the 95% confidence interval (none where n < 2).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(per_scene)
    fig, axes = plt.subplots(1, max(1, len(scenes)), figsize=(4.2 * max(1, len(scenes)), 3.6), squeeze=False)
    for ax, scene in zip(axes[0], scenes):
        rows = sorted(per_scene[scene])
        w = np.array([r[0] for r in rows])
        mean = np.array([r[1] for r in rows])
        lo = np.array([r[2] for r in rows])
        hi = np.array([r[3] for r in rows])
        err = np.vstack([np.where(np.isfinite(lo), mean - lo, 0.0), np.where(np.isfinite(hi), hi - mean, 0.0)])
        ax.errorbar(w, mean, yerr=err, marker="o", capsize=3)
        best = int(np.argmin(mean)) if len(mean) else 0
        if len(mean):
            ax.plot([w[best]], [mean[best]], marker="*", markersize=14, color="tab:red", linestyle="none", label="best w")
            ax.legend(loc="best", fontsize=8)
        ax.set_title(f"{scene.capitalize()} (n = {min(r[4] for r in rows) if rows else 0} episodes)")
        ax.set_xlabel("novelty weight w")
        ax.set_ylabel(f"Chamfer distance ({units})")
        ax.grid(alpha=0.3)
    import textwrap

    fig.suptitle(textwrap.fill(title, width=int(52 * max(1, len(scenes)))), fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
