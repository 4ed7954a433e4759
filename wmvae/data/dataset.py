"""The HDF5 data-set schema: writer (used by collection) and reader (used by training).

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
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import h5py
import numpy as np

SCHEMA_VERSION = 1
ACTION_DIM = 4
"""Numbers in one environment action: (x_start, y_start, x_end, y_end), scene units (metres)."""
PARTIAL_SUFFIX = ".partial"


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


def _partial_path(path: Path) -> Path:
    return path.with_name(path.name + PARTIAL_SUFFIX)


def _spec_diff(a: dict, b: dict) -> list[str]:
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


class DatasetWriter:
    """Write a data set episode by episode, resumably and atomically (see the module docstring).

    ``DatasetWriter(path, spec)`` creates ``path.partial`` or reopens it when its spec matches
    (else :class:`DatasetMismatchError`). If ``path`` itself already exists it must be a
    complete data set of the same spec: the writer is then ``finished`` and writes nothing.
    """

    def __init__(self, path: str | os.PathLike, spec: DatasetSpec, compression: str = "gzip") -> None:
        if compression not in ("gzip", "lzf"):
            raise ValueError(f"compression must be 'gzip' or 'lzf', got {compression!r}")
        self.path = Path(path)
        self.partial = _partial_path(self.path)
        self.spec = spec
        self.finished = False
        self.discarded_partial = ""  # why an unreadable partial file was started over, if it was
        self._file: h5py.File | None = None
        want = json.loads(spec.to_json())
        if self.path.exists():
            try:
                with open_dataset(self.path) as ds:
                    have = json.loads(ds.attrs.get("spec", "{}"))
            except DatasetError as exc:
                raise DatasetError(f"{self.path} exists and is not a valid data set ({exc}); remove it or choose another path") from None
            diff = _spec_diff(have, want)
            if diff:
                raise DatasetMismatchError(
                    f"{self.path} already exists with other settings (differs in: {', '.join(diff)}); "
                    "remove it or choose another path"
                )
            self.finished = True
            self.done = np.ones(spec.episodes, dtype=bool)
            return
        if self.partial.exists():
            self._reopen(want)
        if self._file is None:
            self._create(compression)

    # ---------------------------------------------------------------- lifecycle
    def _create(self, compression: str) -> None:
        s = self.spec
        h, w = s.image_size
        e, t, p = s.episodes, s.frames, s.num_particles
        self.partial.parent.mkdir(parents=True, exist_ok=True)  # `--out data/x.h5` on a fresh checkout
        f = h5py.File(self.partial, "w")
        opts = {"compression": compression}
        if compression == "gzip":
            opts["compression_opts"] = 4
        # One chunk per frame: a training sample reads exactly the chunks it needs.
        f.create_dataset("images", shape=(e, t, h, w, 3), dtype=np.uint8, chunks=(1, 1, h, w, 3), **opts)
        f.create_dataset("actions", shape=(e, t - 1, ACTION_DIM), dtype=np.float32)
        f.create_dataset("particles", shape=(e, t, p, 3), dtype=np.float32, chunks=(1, t, p, 3))
        f.create_dataset("done", shape=(e,), dtype=np.uint8, fillvalue=0)
        f.attrs["schema_version"] = SCHEMA_VERSION
        f.attrs["scene"] = s.scene
        f.attrs["params"] = json.dumps(s.params, sort_keys=True)
        f.attrs["seeds"] = np.asarray(s.seeds, dtype=np.int64)
        f.attrs["action_low"] = np.asarray(s.action_low, dtype=np.float32)
        f.attrs["action_high"] = np.asarray(s.action_high, dtype=np.float32)
        f.attrs["spec"] = s.to_json()
        f.attrs["complete"] = False
        f.flush()
        self._file = f
        self.done = np.zeros(e, dtype=bool)

    def _reopen(self, want: dict) -> None:
        try:
            f = h5py.File(self.partial, "r+")
        except BlockingIOError:  # HDF5's file lock: another writer holds it
            raise DatasetError(f"{self.partial} is being written by another process") from None
        except OSError as exc:
            # Killed in the middle of a write: HDF5 files are not crash-safe. Start over.
            self.discarded_partial = f"{self.partial} was unreadable ({exc}); starting over"
            self.partial.unlink()
            return
        have = json.loads(f.attrs.get("spec", "{}"))
        diff = _spec_diff(have, want)
        if diff:
            f.close()
            raise DatasetMismatchError(
                f"{self.partial} is an interrupted collection with other settings (differs in: {', '.join(diff)}); "
                "re-run with the same settings to resume it, or remove it to start over"
            )
        try:
            done = f["done"][:].astype(bool)
            for i in np.flatnonzero(done):  # episodes marked done must read back in full
                f["images"][i]
                f["particles"][i]
        except (OSError, KeyError, RuntimeError) as exc:
            f.close()
            self.discarded_partial = f"{self.partial} was damaged ({exc}); starting over"
            self.partial.unlink()
            return
        self._file = f
        self.done = done

    @property
    def pending(self) -> list[int]:
        """Indices of the episodes still to write."""
        return [int(i) for i in np.flatnonzero(~self.done)]

    def write_episode(
        self, index: int, images: np.ndarray, actions: np.ndarray, particles: np.ndarray, seed: int | None = None
    ) -> None:
        """Store episode ``index``: images uint8 (T, H, W, 3), actions (T-1, 4), particles (T, P, 3).

        ``seed``: the seed the episode was actually reset with, when it is not the planned
        one of the spec (a redrawn episode); it replaces that entry of the ``seeds`` attribute.
        """
        if self._file is None:
            raise RuntimeError("writer is closed or finished")
        s = self.spec
        h, w = s.image_size
        checks = [
            ("images", images, (s.frames, h, w, 3)),
            ("actions", actions, (s.frames - 1, ACTION_DIM)),
            ("particles", particles, (s.frames, s.num_particles, 3)),
        ]
        for name, arr, shape in checks:
            if tuple(np.shape(arr)) != shape:
                raise ValueError(f"episode {index}: {name} must have shape {shape}, got {tuple(np.shape(arr))}")
        if not 0 <= index < s.episodes:
            raise IndexError(f"episode index {index} outside [0, {s.episodes})")
        f = self._file
        f["images"][index] = np.asarray(images, dtype=np.uint8)
        f["actions"][index] = np.asarray(actions, dtype=np.float32)
        f["particles"][index] = np.asarray(particles, dtype=np.float32)
        if seed is not None and int(seed) != int(f.attrs["seeds"][index]):
            seeds = np.asarray(f.attrs["seeds"], dtype=np.int64)
            seeds[index] = int(seed)
            f.attrs["seeds"] = seeds
        f.flush()  # the data is on disk before its done flag is
        f["done"][index] = 1
        f.flush()
        self.done[index] = True

    def finalize(self) -> Path:
        """Mark the file complete and move it to its final path; every episode must be written."""
        if self.finished:
            return self.path
        if self._file is None:
            raise RuntimeError("writer is closed")
        missing = self.pending
        if missing:
            raise RuntimeError(f"cannot finalise: {len(missing)} episodes not written (first: {missing[0]})")
        self._file.attrs["complete"] = True
        self._file.close()
        self._file = None
        os.replace(self.partial, self.path)  # atomic on one file system
        self.finished = True
        return self.path

    def close(self) -> None:
        """Close without finalising: the ``.partial`` file stays for a later resume."""
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


EpisodeSource = Callable[[int], "tuple[np.ndarray, np.ndarray, np.ndarray, int]"]
"""Episode index -> (images (T, H, W, 3), actions (T-1, 4), particles (T, P, 3), reset seed)."""


def write_data_set(path: str | os.PathLike, spec: DatasetSpec, episode: EpisodeSource, progress: bool = True) -> Path:
    """Write (or resume, or confirm) the data set ``spec`` at ``path``, one ``episode(i)`` per
    pending index, in one process; returns the final path."""
    from tqdm import tqdm

    writer = DatasetWriter(path, spec)
    try:
        if writer.finished:
            print(f"{path} is already complete ({spec.episodes} episodes); nothing to do", file=sys.stderr)
            return writer.path
        pending = writer.pending
        bar = tqdm(total=spec.episodes, initial=spec.episodes - len(pending), unit="episode", disable=not progress, file=sys.stderr)
        for index in pending:
            images, actions, particles, seed = episode(index)
            writer.write_episode(index, images, actions, particles, seed=seed)
            bar.update(1)
        bar.close()
        return writer.finalize()
    finally:
        writer.close()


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
            hint = f" (an interrupted collection left {_partial_path(p).name}: re-run it to finish)" if _partial_path(p).exists() else ""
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
