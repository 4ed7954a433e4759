"""Writing a data set (:mod:`wmvae.data.dataset` has the schema): episode by episode, resumably
and atomically. Collection, mirror augmentation and merging write through it.

This module imports neither the simulator nor torch.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any, Callable

import h5py
import numpy as np

from wmvae.data.dataset import ACTION_DIM, SCHEMA_VERSION, DatasetError, DatasetMismatchError, DatasetSpec, open_dataset, partial_path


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
        self.partial = partial_path(self.path)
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
