"""Image decoding and resizing on the server's hot path: Pillow and torch (what the server
uses) against OpenCV, side by side, with the numerical difference of each OpenCV variant.

    python benchmarks/bench_image_ops.py                      # 224 / 480 / 1024 px frames -> 112 and 224
    python benchmarks/bench_image_ops.py --sides 224 --targets 112 --repeats 5   # a smoke run

Per request the server (1) decodes the PNG or JPEG of each observation with Pillow
(``server.codec.decode_image``: header checked before any pixel is decoded, large images
decoded at reduced size) and (2) resizes it to the encoder's input with the encoder's own
preprocessing (``WorldModel.preprocess``: centre crop, torch bilinear with antialiasing,
normalisation), which training used for every latent. OpenCV would replace (1) with
``cv2.imdecode`` and (2) with ``cv2.resize`` (INTER_AREA, its recommended downscale, or
INTER_LINEAR). The figures: median milliseconds per image, one thread each, and for the
resize the mean and max absolute difference from the encoder's preprocessing in grey levels
of 255 (a difference is a train/serve skew: the model saw the torch numbers).
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from timing import median_s  # noqa: E402

from server.codec import decode_image  # noqa: E402
from server.settings import Limits  # noqa: E402
from wmvae.encoders.model import IMAGE_MEAN, IMAGE_STD  # noqa: E402


def scene_like_image(side: int, seed: int = 0) -> np.ndarray:
    """uint8 (side, side, 3): smooth shading plus a heap of discs, like a rendered frame (PNG
    sizes and decode times depend on the content; pure noise would not compress at all)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:side, 0:side] / side
    img = np.stack([120 + 60 * xx, 110 + 50 * yy, 100 + 40 * (xx + yy) / 2], axis=-1)
    for _ in range(200):
        cx, cy, r = rng.uniform(0.3, 0.7), rng.uniform(0.3, 0.7), rng.uniform(0.008, 0.02)
        mask = (xx - cx) ** 2 + (yy - cy) ** 2 < r**2
        img[mask] = rng.uniform(30, 230, size=3)
    return img.clip(0, 255).astype(np.uint8)


def encode(img: np.ndarray, fmt: str) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format=fmt, **({"quality": 90} if fmt == "JPEG" else {}))
    return buf.getvalue()


def torch_preprocess(img: np.ndarray, target: int) -> np.ndarray:
    """The encoder's preprocessing (the same ops as ``DINOv2Encoder.preprocess``), in grey levels."""
    x = torch.from_numpy(img).permute(2, 0, 1)[None].to(torch.float32)
    if x.shape[-1] != target:
        x = torch.nn.functional.interpolate(x, size=(target, target), mode="bilinear", antialias=True, align_corners=False)
    return x[0].permute(1, 2, 0).numpy()


def cv2_preprocess(cv2, img: np.ndarray, target: int, interpolation: int) -> np.ndarray:
    return cv2.resize(img, (target, target), interpolation=interpolation).astype(np.float32)


def normalise(x: np.ndarray) -> np.ndarray:
    return (x / 255.0 - IMAGE_MEAN) / IMAGE_STD


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sides", default="224,480,1024", help="input image sides (square), comma-separated")
    parser.add_argument("--targets", default="112,224", help="encoder input sides, comma-separated")
    parser.add_argument("--repeats", type=int, default=50, help="timed calls per figure (median)")
    parser.add_argument("--json", default="", help="also write the rows to this JSON file")
    args = parser.parse_args(argv)
    try:
        import cv2
    except ImportError:
        print("error: opencv-python-headless is not installed (pip install -e '.[video]')", file=sys.stderr)
        return 1
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    sides = [int(s) for s in args.sides.split(",")]
    targets = [int(t) for t in args.targets.split(",")]
    limits = Limits()
    rows = []
    print(f"torch {torch.__version__}, OpenCV {cv2.__version__}, Pillow {Image.__version__}; one thread; median of {args.repeats}")
    print("\n| decode | image | Pillow (server) ms | cv2.imdecode ms | Pillow / cv2 |")
    print("|---|---|---|---|---|")
    for side in sides:
        img = scene_like_image(side)
        for fmt in ("PNG", "JPEG"):
            data = encode(img, fmt)
            buf = np.frombuffer(data, dtype=np.uint8)
            pil = median_s(lambda: decode_image(data, "observation", limits), args.repeats)
            ocv = median_s(lambda: cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB), args.repeats)
            rows.append({"op": "decode", "format": fmt, "side": side, "bytes": len(data), "pillow_ms": pil * 1e3, "cv2_ms": ocv * 1e3})
            print(f"| {fmt} | {side}^2, {len(data) / 1e3:.0f} kB | {pil * 1e3:.3f} | {ocv * 1e3:.3f} | {pil / ocv:.2f} |")
    print("\n| resize | torch antialiased bilinear (server) ms | cv2 INTER_AREA ms | ratio | diff mean / max (grey levels) | cv2 INTER_LINEAR ms | ratio | diff mean / max |")
    print("|---|---|---|---|---|---|---|---|")
    for side in sides:
        img = scene_like_image(side)
        for target in targets:
            if target >= side:
                continue
            ref = torch_preprocess(img, target)
            t_torch = median_s(lambda: normalise(torch_preprocess(img, target)), args.repeats)
            row = {"op": "resize", "side": side, "target": target, "torch_ms": t_torch * 1e3}
            cells = []
            for name, interp in (("area", cv2.INTER_AREA), ("linear", cv2.INTER_LINEAR)):
                t = median_s(lambda: normalise(cv2_preprocess(cv2, img, target, interp)), args.repeats)
                diff = np.abs(cv2_preprocess(cv2, img, target, interp) - ref)
                row.update({f"cv2_{name}_ms": t * 1e3, f"cv2_{name}_diff_mean": float(diff.mean()), f"cv2_{name}_diff_max": float(diff.max())})
                cells.append(f"{t * 1e3:.3f} | {t_torch / t:.2f} | {diff.mean():.2f} / {diff.max():.1f}")
            rows.append(row)
            print(f"| {side} -> {target} | {t_torch * 1e3:.3f} | " + " | ".join(cells) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
