"""The HDF5 data-set schema and its reader (used by training); the writer (used by collection)
is :mod:`wmvae.data.writer`.

One file holds E episodes of T frames of one scene (schema version 1):

============== ================================== ==========================================
name           type / shape                       meaning
============== ================================== ==========================================
``images``     uint8 (E, T, H, W, 3)              RGB observations; one chunk per frame,
                                                   compressed (gzip or lzf)
``actions``    float32 (E, T-1, 4)                action i leads from frame i to frame i+1:
                                                   (x_start, y_start, x_end, y_end), metres
``particles``  float32 (E, T, P, 3)               particle positions of every frame, metres
``done``       uint8 (E,)                         1 once an episode is fully written
============== ================================== ==========================================

File attributes: ``schema_version`` (int), ``scene`` (str), ``params`` (JSON: the scene's
config and the collection settings), ``seeds`` (int64 (E,): the seed every
episode was reset with; a redrawn episode's differs from the one ``spec`` planned), ``action_low`` / ``action_high`` (float32 (4,): the scene's action bounds, scene
units), ``spec`` (JSON: what the file was created for; a resumed writer must match it) and
``complete`` (bool: every episode is written and the file was finalised).

Atomicity: :class:`DatasetWriter` writes to ``PATH.partial`` and renames it to ``PATH`` only
in :meth:`DatasetWriter.finalize`, after setting ``complete``; an interrupted run leaves
only the ``.partial`` file, which a new writer with the same spec resumes (episodes whose
``done`` flag is set are kept). :func:`open_dataset` refuses files that are not complete.

This module imports neither the simulator nor torch.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterator

import h5py
import numpy as np

SCHEMA_VERSION = 1
ACTION_DIM = 4
"""Numbers in one environment action: (x_start, y_start, x_end, y_end), scene units (metres)."""
PARTIAL_SUFFIX = ".partial"


def partial_path(path: Path) -> Path:
    """Where a data set is written until it is finalised."""
    return path.with_name(path.name + PARTIAL_SUFFIX)


class DatasetError(ValueError):
    """A data-set file is missing, unreadable, incomplete or does not follow the schema."""


class DatasetMismatchError(DatasetError):
    """An existing (partial) file was created with other settings than the ones requested."""


@dataclass
class DatasetSpec:
    """Everything that fixes a data set's layout; a resumed collection must ask for the same."""

    scene: str
    episodes: int
    frames: int
    image_size: tuple  # (H, W)
    num_particles: int
    action_low: list  # 4 numbers, scene units
    action_high: list
    seeds: list  # E reset seeds
    params: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.image_size = tuple(int(v) for v in self.image_size)
        self.action_low = [float(v) for v in self.action_low]
        self.action_high = [float(v) for v in self.action_high]
        self.seeds = [int(s) for s in self.seeds]
        if self.episodes < 1 or self.frames < 1 or self.num_particles < 1:
            raise ValueError("episodes, frames and num_particles must be >= 1")
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"image_size must be (H, W), got {self.image_size}")
        if len(self.action_low) != ACTION_DIM or len(self.action_high) != ACTION_DIM:
            raise ValueError(f"action bounds must have {ACTION_DIM} numbers")
        if len(self.seeds) != self.episodes:
            raise ValueError(f"need one seed per episode: {len(self.seeds)} seeds for {self.episodes} episodes")

    def to_json(self) -> str:
        d = asdict(self)
        d["image_size"] = list(self.image_size)
        return json.dumps(d, sort_keys=True)


class Dataset:
    """A complete, validated data set opened for reading; see :func:`open_dataset`.

    Small arrays (``actions``, ``particles``) are read on first use; images stay on disk and
    are read per episode or frame. The HDF5 handle is reopened in a child process, so a
    Dataset may be handed to data-loader workers.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._file: h5py.File | None = None
        self._pid = -1
        self._actions: np.ndarray | None = None
        self._particles: np.ndarray | None = None
        self._sha256: str | None = None
        try:
            self._validate()
        except BaseException:
            self.close()
            raise

    # ---------------------------------------------------------------- opening / validation
    def _h5(self) -> h5py.File:
        if self._file is None or self._pid != os.getpid():
            self._file = h5py.File(self.path, "r")
            self._pid = os.getpid()
        return self._file

    def _validate(self) -> None:
        p = self.path
        if not p.exists():
            hint = f" (an interrupted collection left {partial_path(p).name}: re-run it to finish)" if partial_path(p).exists() else ""
            raise DatasetError(f"data set {p} does not exist{hint}")
        try:
            f = self._h5()
        except OSError as exc:
            raise DatasetError(f"{p} is not a readable HDF5 file (truncated or corrupt?): {exc}") from None
        a = f.attrs
        version = a.get("schema_version")
        if version is None:
            raise DatasetError(f"{p} has no schema_version attribute: not a WM-VAE data set")
        if int(version) != SCHEMA_VERSION:
            raise DatasetError(f"{p} has schema version {int(version)}; this reader understands version {SCHEMA_VERSION}")
        if not bool(a.get("complete", False)):
            raise DatasetError(f"{p} is incomplete (an interrupted collection?): re-run the collect command to finish it")
        missing = [k for k in ("images", "actions", "particles", "done") if k not in f]
        missing += [k for k in ("scene", "params", "seeds", "action_low", "action_high") if k not in a]
        if missing:
            raise DatasetError(f"{p} lacks {', '.join(missing)}")
        img, act, par = f["images"], f["actions"], f["particles"]
        if img.ndim != 5 or img.shape[-1] != 3 or img.dtype != np.uint8:
            raise DatasetError(f"{p}: images must be uint8 (E, T, H, W, 3), got {img.dtype} {img.shape}")
        e, t = img.shape[:2]
        if act.shape != (e, t - 1, ACTION_DIM):
            raise DatasetError(f"{p}: actions must be (E, T-1, {ACTION_DIM}) = {(e, t - 1, ACTION_DIM)}, got {act.shape}")
        if par.ndim != 4 or par.shape[:2] != (e, t) or par.shape[3] != 3:
            raise DatasetError(f"{p}: particles must be (E, T, P, 3) with E, T = {e}, {t}, got {par.shape}")
        if f["done"].shape != (e,) or not np.all(f["done"][:]):
            raise DatasetError(f"{p}: not every episode is marked done")
        seeds = np.asarray(a["seeds"])
        if seeds.shape != (e,):
            raise DatasetError(f"{p}: seeds must have one entry per episode ({e}), got shape {seeds.shape}")
        low, high = np.asarray(a["action_low"], np.float32), np.asarray(a["action_high"], np.float32)
        if low.shape != (ACTION_DIM,) or high.shape != (ACTION_DIM,) or np.any(low > high):
            raise DatasetError(f"{p}: action_low/action_high must be {ACTION_DIM} numbers with low <= high")
        try:
            self.params: dict = json.loads(a["params"])
        except (TypeError, ValueError) as exc:
            raise DatasetError(f"{p}: params is not valid JSON: {exc}") from None
        self.scene: str = str(a["scene"])
        self.schema_version = int(version)
        self.num_episodes, self.num_frames = int(e), int(t)
        self.image_shape: tuple[int, int] = (int(img.shape[2]), int(img.shape[3]))
        self.num_particles = int(par.shape[2])
        self.seeds = seeds.astype(np.int64)
        self.action_low, self.action_high = low, high

    # ---------------------------------------------------------------- access
    @property
    def attrs(self) -> dict:
        """The file's attributes as a plain dict."""
        return dict(self._h5().attrs)

    @property
    def actions(self) -> np.ndarray:
        """float32 (E, T-1, 4), scene units."""
        if self._actions is None:
            self._actions = self._h5()["actions"][:]
        return self._actions

    @property
    def particles(self) -> np.ndarray:
        """float32 (E, T, P, 3), metres."""
        if self._particles is None:
            self._particles = self._h5()["particles"][:]
        return self._particles

    def episode_images(self, episode: int) -> np.ndarray:
        """uint8 (T, H, W, 3) of one episode."""
        return self._h5()["images"][self._episode(episode)]

    def frame(self, episode: int, t: int) -> np.ndarray:
        """uint8 (H, W, 3): frame ``t`` of ``episode`` (negative t counts from the end)."""
        if not -self.num_frames <= t < self.num_frames:
            raise IndexError(f"frame {t} outside [0, {self.num_frames})")
        return self._h5()["images"][self._episode(episode), t % self.num_frames]

    def images(self) -> np.ndarray:
        """uint8 (E, T, H, W, 3): every image, read into memory."""
        return self._h5()["images"][:]

    def iter_episodes(self) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Yield (images (T, H, W, 3), actions (T-1, 4), particles (T, P, 3)) per episode."""
        for e in range(self.num_episodes):
            yield self.episode_images(e), self.actions[e], self.particles[e]

    def content_sha256(self) -> str:
        """sha256 over the arrays: shapes, actions, particles and every image, in order.

        Decompressed values are hashed, so the hash ignores compression settings and
        attributes. Cost: one pass over the images (about 2 s for 100 x 20 frames at
        224 px on one core); the result is cached.
        """
        if self._sha256 is None:
            h = hashlib.sha256()
            f = self._h5()
            h.update(json.dumps([SCHEMA_VERSION, list(f["images"].shape), list(f["particles"].shape)]).encode())
            h.update(np.ascontiguousarray(self.actions, dtype="<f4").tobytes())
            h.update(np.ascontiguousarray(self.particles, dtype="<f4").tobytes())
            for e in range(self.num_episodes):
                h.update(np.ascontiguousarray(self.episode_images(e)).tobytes())
            self._sha256 = h.hexdigest()
        return self._sha256

    def _episode(self, episode: int) -> int:
        """``episode`` as an index in [0, E) (negative counts from the end)."""
        if not -self.num_episodes <= episode < self.num_episodes:
            raise IndexError(f"episode {episode} outside [0, {self.num_episodes})")
        return episode % self.num_episodes

    def __len__(self) -> int:
        return self.num_episodes

    def __repr__(self) -> str:
        h, w = self.image_shape
        return (
            f"Dataset({str(self.path)!r}, scene={self.scene!r}, episodes={self.num_episodes}, "
            f"frames={self.num_frames}, image={h}x{w}, particles={self.num_particles})"
        )

    def close(self) -> None:
        if self._file is not None and self._pid == os.getpid():
            self._file.close()
        self._file = None

    def __enter__(self) -> "Dataset":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_file"] = None  # h5py handles do not pickle; reopened on first use
        return state


def open_dataset(path: str | os.PathLike) -> Dataset:
    """Open and validate a complete data set; raises :class:`DatasetError` with the reason."""
    return Dataset(path)
