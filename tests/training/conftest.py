"""Tiny synthetic data sets for the training tests (written with the data package's writer)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from wmvae.data import DatasetSpec, DatasetWriter


def write_tiny_dataset(path: Path, *, episodes: int = 4, frames: int = 4, size: int = 56, scene: str = "test", seed: int = 0) -> Path:
    """A disc pushed around a dark square: images uint8 (E, T, size, size, 3), 4-number actions."""
    rng = np.random.default_rng(seed)
    spec = DatasetSpec(
        scene=scene,
        episodes=episodes,
        frames=frames,
        image_size=(size, size),
        num_particles=1,
        action_low=[-1.0] * 4,
        action_high=[1.0] * 4,
        seeds=list(range(episodes)),
        params={"synthetic": True},
    )
    yy, xx = np.mgrid[:size, :size]
    with DatasetWriter(path, spec, compression="lzf") as writer:
        for e in range(episodes):
            pos = rng.uniform(10, size - 10, 2)
            actions = rng.uniform(-1, 1, (frames - 1, 4)).astype(np.float32)
            images = np.empty((frames, size, size, 3), np.uint8)
            particles = np.zeros((frames, 1, 3), np.float32)
            for t in range(frames):
                images[t] = 40
                images[t][(yy - pos[0]) ** 2 + (xx - pos[1]) ** 2 < 64] = (200, 120, 60)
                particles[t, 0, :2] = pos
                if t < frames - 1:
                    pos = np.clip(pos + 6 * (actions[t, 2:] - actions[t, :2]), 8, size - 8)
            writer.write_episode(e, images, actions, particles)
        writer.finalize()
    return path


@pytest.fixture(scope="session")
def tiny_h5(tmp_path_factory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("data") / "tiny.h5")


@pytest.fixture(scope="session")
def other_scene_h5(tmp_path_factory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("data") / "other.h5", scene="other", seed=1)


@pytest.fixture
def cache_dir(tmp_path, monkeypatch) -> Path:
    """A private latent cache (also through $WMVAE_CACHE, so nothing touches the user's cache)."""
    path = tmp_path / "latents"
    monkeypatch.setenv("WMVAE_CACHE", str(path))
    return path


@pytest.fixture(scope="session")
def make_dataset():
    """``make_dataset(path, **kwargs)`` writes a tiny data set (see write_tiny_dataset)."""
    return write_tiny_dataset
