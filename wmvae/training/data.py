"""The training view of a data set, over :func:`wmvae.data.open_dataset`.

The reader validates the file (schema, shapes, completeness) and raises
:class:`wmvae.data.DatasetError` (a ValueError naming the file) otherwise. This module only
adds what training needs on top: per-episode image access shaped like an array of episodes
(for the latent cache and the decoder targets), the content hash, and the checks that the
episodes are long and many enough to train on.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from wmvae.data import Dataset, open_dataset


class EpisodeImages:
    """``images[e]`` -> uint8 (T, H, W, 3) read from disk; ``len(images)`` = E."""

    def __init__(self, dataset: Dataset) -> None:
        self._dataset = dataset

    def __len__(self) -> int:
        return self._dataset.num_episodes

    def __getitem__(self, episode: int) -> np.ndarray:
        return self._dataset.episode_images(int(episode))


class TrainingData:
    """A validated data set opened for training (a context manager that closes the file)."""

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset
        self.path: Path = dataset.path
        self.scene: str = dataset.scene
        self.images = EpisodeImages(dataset)
        self.actions: np.ndarray = np.asarray(dataset.actions, dtype=np.float32)  # (E, T-1, 4)
        self.action_low: list[float] = [float(v) for v in dataset.action_low]
        self.action_high: list[float] = [float(v) for v in dataset.action_high]
        self._sha256: str | None = None

    @property
    def num_episodes(self) -> int:
        return self.dataset.num_episodes

    @property
    def num_frames(self) -> int:
        return self.dataset.num_frames

    @property
    def sha256(self) -> str:
        """The reader's content hash (images, actions, particles); computed once."""
        if self._sha256 is None:
            self._sha256 = self.dataset.content_sha256()
        return self._sha256

    @property
    def episode_groups(self) -> np.ndarray | None:
        """(E,) the recorded episode each episode derives from, for data sets from ``wmvae augment``
        (episode i and its mirror E0 + i share group i); None for a collected data set."""
        augment = self.dataset.params.get("augment")
        if not isinstance(augment, dict):
            return None
        source = int(augment.get("source_episodes", 0))
        if source < 1 or self.num_episodes % source:
            raise ValueError(f"data set {self.path}: params['augment'] names {source} source episodes for {self.num_episodes}")
        return np.arange(self.num_episodes) % source

    def frame(self, episode: int, t: int) -> np.ndarray:
        """uint8 (H, W, 3): one frame, read alone."""
        return self.dataset.frame(int(episode), int(t))

    def close(self) -> None:
        self.dataset.close()

    def __enter__(self) -> "TrainingData":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def open_training_data(path: str | Path) -> TrainingData:
    """Open ``path`` for training; FileNotFoundError or ValueError naming the file when it cannot be used."""
    path = Path(path).expanduser()
    if not path.exists() and not path.with_name(path.name + ".partial").exists():
        raise FileNotFoundError(f"data set {path} does not exist")
    dataset = open_dataset(path)  # DatasetError (ValueError) with the reason
    try:
        if dataset.num_episodes < 2:
            raise ValueError(f"data set {path} has {dataset.num_episodes} episode(s); training needs at least 2 (one for validation)")
        if dataset.num_frames < 2:
            raise ValueError(f"data set {path} has episodes of {dataset.num_frames} frame(s); training needs at least 2")
        return TrainingData(dataset)
    except BaseException:
        dataset.close()
        raise
