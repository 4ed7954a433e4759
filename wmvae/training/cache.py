"""The latent cache: every frame of a data set encoded once by the frozen encoder.

The encoder never trains, so its latents are a pure function of (data set content, encoder
identity, image size, precision). They are computed once, batched under ``torch.no_grad``,
and stored as one safetensors file per key::

    <cache dir>/<key>.safetensors     tensor "latents" float32 (E, T, N, D) + JSON metadata

``key`` is a sha256 over the data set's content hash, the encoder's name and weights
sha256, the image size and the encoding precision. The cache directory is
``$WMVAE_CACHE`` or ``~/.cache/wmvae/latents`` unless given. Files are written to a
temporary name and renamed, so a reader never sees a half-written file and two runs
racing to build the same entry both end with a valid one.

A new data set often repeats episodes the cache already holds: a merge of two collections,
a mirrored copy, a collection with the planner's own episodes added. Each entry records the
sha256 of every episode's frames, and a data set that misses the cache takes the latents of
such episodes from the entries of the same encoder, image size and precision; only the
episodes never seen are encoded.

Encoding in bfloat16 (CPU autocast) is used only where the CPU has native bf16 matmuls
(AMX or avx512_bf16) and a sample of frames encodes within ``BF16_TOLERANCE`` relative
error of float32; otherwise float32.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from tqdm.auto import tqdm

from wmvae.world_model import fast_bf16_available

log = logging.getLogger(__name__)

CACHE_FORMAT_VERSION = 1
BF16_TOLERANCE = 1e-2
# Frames encoded in both precisions to decide whether bfloat16 is close enough.
BF16_CHECK_FRAMES = 16


def default_cache_dir() -> Path:
    """``$WMVAE_CACHE`` if set, else ``~/.cache/wmvae/latents``."""
    env = os.environ.get("WMVAE_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "wmvae" / "latents"


def cpu_has_bf16() -> bool:
    """True when this CPU runs bfloat16 matmuls natively (AMX-BF16 or AVX512-BF16)."""
    return fast_bf16_available("cpu")


def autocast_context(precision: str, device: torch.device | str = "cpu"):
    """``torch.autocast`` in bfloat16 for precision 'bfloat16', else a no-op context."""
    if precision == "bfloat16":
        return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def cache_key(data_sha256: str, encoder_name: str, weights_sha256: str, image_size: int, precision: str) -> str:
    """Hex key of one cache entry: data content, encoder identity, image size and precision."""
    ident = json.dumps(
        {
            "format": CACHE_FORMAT_VERSION,
            "data_sha256": data_sha256,
            "encoder": encoder_name,
            "weights_sha256": weights_sha256,
            "image_size": int(image_size),
            "precision": precision,
        },
        sort_keys=True,
    )
    return hashlib.sha256(ident.encode()).hexdigest()[:32]


@dataclass
class CacheInfo:
    """Where a run's latents came from."""

    path: str
    key: str
    precision: str
    hit: bool
    encode_seconds: float = 0.0
    bf16_relative_error: float | None = None
    reused_episodes: int = 0
    """Episodes of a missed data set whose latents came from other entries (not encoded again)."""


def episode_sha256(frames: np.ndarray) -> str:
    """sha256 of one episode's frames (T, H, W, 3) uint8: what its latents are a function of
    (with the encoder, image size and precision that key the entry)."""
    return hashlib.sha256(np.ascontiguousarray(frames, dtype=np.uint8).tobytes()).hexdigest()


def bf16_relative_error(encoder: torch.nn.Module, frames: np.ndarray, batch_size: int) -> float:
    """||z_bf16 - z_fp32|| / ||z_fp32|| on ``frames`` (B, H, W, 3) uint8."""
    with torch.no_grad():
        ref = encoder.encode_images(frames, batch_size=batch_size).float()
        with autocast_context("bfloat16", getattr(encoder, "device", "cpu")):
            low = encoder.encode_images(frames, batch_size=batch_size).float()
    return float((low - ref).norm() / ref.norm().clamp_min(1e-12))


class LatentCache:
    """A directory of cached latents keyed by :func:`cache_key`."""

    def __init__(self, root: str | Path | None = None) -> None:
        self.root = Path(root).expanduser() if root else default_cache_dir()

    def path(self, key: str) -> Path:
        return self.root / f"{key}.safetensors"

    def load(self, key: str) -> tuple[torch.Tensor, dict[str, Any]] | None:
        """The latents (E, T, N, D) and metadata stored under ``key``, or None if absent or unreadable."""
        path = self.path(key)
        if not path.is_file():
            return None
        try:
            with safe_open(str(path), framework="pt") as handle:
                meta = json.loads((handle.metadata() or {}).get("wmvae", "{}"))
                latents = handle.get_tensor("latents")
        except (SafetensorError, OSError, ValueError, RuntimeError, json.JSONDecodeError) as exc:
            # A damaged entry is rebuilt rather than trusted.
            log.warning("latent cache entry %s is unreadable (%s); re-encoding", path, exc)
            return None
        return latents, meta

    def episode_rows(self, encoder_name: str, weights_sha256: str, image_size: int, precision: str) -> dict[str, tuple[Path, int]]:
        """Every episode the entries of this encoder, image size and precision hold, by its
        :func:`episode_sha256`: (entry path, row). Reads the entries' headers only."""
        want = {"format": CACHE_FORMAT_VERSION, "encoder": encoder_name, "weights_sha256": weights_sha256, "image_size": int(image_size), "precision": precision}
        rows: dict[str, tuple[Path, int]] = {}
        for path in sorted(self.root.glob("*.safetensors")) if self.root.is_dir() else []:
            try:
                with safe_open(str(path), framework="pt") as handle:
                    meta = json.loads((handle.metadata() or {}).get("wmvae", "{}"))
            except (SafetensorError, OSError, ValueError, RuntimeError, json.JSONDecodeError):
                continue
            if any(meta.get(k) != v for k, v in want.items()):
                continue
            for row, digest in enumerate(meta.get("episode_sha256") or []):
                rows.setdefault(str(digest), (path, row))
        return rows

    def load_row(self, path: Path, row: int) -> torch.Tensor | None:
        """Row ``row`` (T, N, D) of the entry at ``path``, or None if it cannot be read."""
        try:
            with safe_open(str(path), framework="pt") as handle:
                return handle.get_slice("latents")[row : row + 1][0].float()
        except (SafetensorError, OSError, ValueError, RuntimeError, IndexError) as exc:
            log.warning("latent cache entry %s is unreadable (%s); encoding its episode again", path, exc)
            return None

    def save(self, key: str, latents: torch.Tensor, meta: dict[str, Any]) -> Path:
        """Store ``latents`` (E, T, N, D) atomically under ``key``."""
        self.root.mkdir(parents=True, exist_ok=True)
        path = self.path(key)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        try:
            save_file({"latents": latents.float().contiguous()}, str(tmp), metadata={"wmvae": json.dumps(meta, sort_keys=True)})
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        return path


def cached_latents(
    encoder: torch.nn.Module,
    images: Sequence[np.ndarray] | np.ndarray,
    *,
    data_sha256: str,
    cache_dir: str | Path | None = None,
    precision: str = "auto",
    batch_size: int = 32,
    progress: bool = False,
) -> tuple[torch.Tensor, CacheInfo]:
    """Latents (E, T, N, D) float32 of every frame of ``images``, from the cache or encoded once.

    ``precision``: 'float32', 'bfloat16', or 'auto' (reuse an entry of either precision,
    preferring float32; else bfloat16 when the CPU supports it and the check passes).
    """
    cache = LatentCache(cache_dir)
    # The readout depth changes the latents, so it is part of the name the cache is keyed by.
    name = str(getattr(encoder, "readout_name", encoder.name))
    sha = str(encoder.weights_sha256)
    size = int(encoder.image_size)
    candidates = ["float32", "bfloat16"] if precision == "auto" else [precision]
    for candidate in candidates:
        key = cache_key(data_sha256, name, sha, size, candidate)
        found = cache.load(key)
        if found is not None:
            latents, meta = found
            if latents.ndim == 4 and latents.shape[:2] == (len(images), np.asarray(images[0]).shape[0]):
                log.info("latent cache hit: %s (%s)", cache.path(key), candidate)
                return latents, CacheInfo(str(cache.path(key)), key, candidate, True, 0.0, meta.get("bf16_relative_error"))
            log.warning("latent cache entry %s has shape %s, not this data set's; re-encoding", cache.path(key), tuple(latents.shape))

    chosen, rel_err = _encode_precision(encoder, images, precision, batch_size)
    key = cache_key(data_sha256, name, sha, size, chosen)
    t0 = time.perf_counter()
    known = cache.episode_rows(name, sha, size, chosen)
    latents, digests, reused = _encode_new_episodes(encoder, images, cache, known, batch_size=batch_size, precision=chosen, progress=progress)
    seconds = time.perf_counter() - t0
    meta = {
        "format": CACHE_FORMAT_VERSION,
        "data_sha256": data_sha256,
        "encoder": name,
        "weights_sha256": sha,
        "weights_source": str(getattr(encoder, "weights_source", "")),
        "image_size": size,
        "precision": chosen,
        "bf16_relative_error": rel_err,
        "shape": list(latents.shape),
        "encode_seconds": round(seconds, 3),
        "episode_sha256": digests,
        "reused_episodes": reused,
    }
    path = cache.save(key, latents, meta)
    frames = (latents.shape[0] - reused) * latents.shape[1]
    log.info("encoded %d frames in %.1f s (%s; %d of %d episodes taken from other entries) -> %s", frames, seconds, chosen, reused, latents.shape[0], path)
    return latents, CacheInfo(str(path), key, chosen, False, seconds, rel_err, reused)


def _encode_new_episodes(
    encoder: torch.nn.Module,
    images: Sequence[np.ndarray] | np.ndarray,
    cache: LatentCache,
    known: dict[str, tuple[Path, int]],
    *,
    batch_size: int,
    precision: str,
    progress: bool,
) -> tuple[torch.Tensor, list[str], int]:
    """Latents (E, T, N, D) float32 of ``images``, each episode read once: hashed, then taken from
    ``known`` (see :meth:`LatentCache.episode_rows`) or encoded. Returns the latents, every
    episode's sha256 and how many episodes were taken from other entries."""
    out: list[torch.Tensor] = []
    digests: list[str] = []
    reused = 0
    bar = tqdm(total=len(images), desc=f"encoding latents ({precision})", unit="episode", disable=not progress, leave=False)
    with torch.no_grad(), autocast_context(precision, getattr(encoder, "device", "cpu")):
        for e in range(len(images)):
            frames = np.asarray(images[e])
            digest = episode_sha256(frames)
            digests.append(digest)
            row = cache.load_row(*known[digest]) if digest in known else None
            if row is not None and row.shape[0] == frames.shape[0]:
                out.append(row)
                reused += 1
            else:
                out.append(encoder.encode_images(frames, batch_size=batch_size).float().cpu())
            bar.update(1)
    bar.close()
    return torch.stack(out), digests, reused


def _encode_precision(
    encoder: torch.nn.Module, images: Sequence[np.ndarray] | np.ndarray, precision: str, batch_size: int
) -> tuple[str, float | None]:
    """The precision to encode ``images`` in for ``precision`` ('float32', 'bfloat16' or 'auto'),
    and the relative error of the bfloat16 check on the first episode's frames (None if not run).

    Raises ``ValueError`` when bfloat16 is asked for but the device lacks it or the check fails.
    """
    rel_err: float | None = None
    chosen = precision
    device = torch.device(getattr(encoder, "device", "cpu"))
    if precision in ("auto", "bfloat16"):
        if not fast_bf16_available(device):
            if precision == "bfloat16":
                raise ValueError(f"encode_precision=bfloat16 needs native bf16 on {device} (AMX / AVX512-BF16 on a CPU); use float32 or auto")
            chosen = "float32"
        else:
            first = np.asarray(images[0])
            sample = first[: min(BF16_CHECK_FRAMES, first.shape[0])]
            rel_err = bf16_relative_error(encoder, sample, batch_size)
            ok = rel_err < BF16_TOLERANCE
            if precision == "bfloat16" and not ok:
                raise ValueError(
                    f"bfloat16 latents differ from float32 by {rel_err:.2e} relative (> {BF16_TOLERANCE}); use float32"
                )
            chosen = "bfloat16" if ok else "float32"
            log.info("bfloat16 encoding check: relative error %.2e (tolerance %.0e) -> %s", rel_err, BF16_TOLERANCE, chosen)
    return chosen, rel_err
