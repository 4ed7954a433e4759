"""A live planner server on loopback for the end-to-end tests: ``wmvae serve`` as a
subprocess on an untrained tiny Granular model (random-init encoder, 56 px)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Iterator

import pytest

# The scene's physics is not under test: faster pushes and a shorter settling keep an
# episode to seconds.
FAST_SCENE = (("image_size", 56), ("lift_speed", 1.0), ("push_speed", 1.0), ("settle_steps", 40))
# What the tiny checkpoint says it was trained on (it was not trained): the wires must carry it.
TINY_TRAINING_DATA_SHA256 = "cd" * 32


def make_tiny_checkpoint(run_dir: Path, scene: str = "granular") -> Path:
    """An untrained tiny world model for ``scene`` with the scene's action bounds, saved as a checkpoint."""
    import torch

    from sim_runner.scenes import SCENES
    from wmvae.checkpoint import save_checkpoint
    from wmvae.config import tiny_config
    from wmvae.world_model import WorldModel

    torch.manual_seed(0)
    model = WorldModel.build(tiny_config(scene)).eval()
    ws = SCENES[scene].workspace
    model.set_action_bounds(ws.low.tolist(), ws.high.tolist())
    # Random pushes span the workspace: z-scoring with its half-width keeps CEM's N(0, 1) inside.
    model.set_action_stats(torch.zeros(4), torch.as_tensor((ws.high - ws.low) / 4.0))
    model.config.data_sha256 = TINY_TRAINING_DATA_SHA256
    return save_checkpoint(model, run_dir)


@pytest.fixture
def tiny_heldout(tmp_path) -> Callable[..., Path]:
    """A maker of held-out Granular data sets (episodes x frames, seed 13, the tests' fast physics) for the benchmark smoke tests."""
    from sim_runner.collect import CollectConfig, collect

    def make(episodes: int = 2, frames: int = 3) -> Path:
        path = tmp_path / "heldout.h5"
        fast = {"lift_speed": 1.0, "push_speed": 1.0, "settle_steps": 40}
        collect(CollectConfig(scene="granular", episodes=episodes, frames=frames, out=str(path), seed=13, image_size=56, scene_params=fast),
                progress=False)
        return path

    return make


@pytest.fixture(scope="session")
def fast_scene() -> tuple[tuple[str, object], ...]:
    """Scene config overrides of the end-to-end tests (small images, short settling)."""
    return FAST_SCENE


@pytest.fixture(scope="session")
def live_server(tmp_path_factory) -> Iterator[dict[str, str]]:
    """{'http': URL, 'grpc': URL, 'log': path} of a running server; stopped after the session."""
    from sim_runner.demo import serving

    root = tmp_path_factory.mktemp("e2e_server")
    run_dir = make_tiny_checkpoint(root / "granular-tiny")
    log_path = root / "server.log"
    os.environ.setdefault("WMVAE_LOG", "WARNING")
    with serving([run_dir], transport="http", timeout_s=120, log_path=log_path, extra_args=["--threads", "1"]) as urls:
        yield {"http": urls.http, "grpc": urls.grpc, "log": str(log_path), "checkpoint": str(run_dir),
               "training_data_sha256": TINY_TRAINING_DATA_SHA256}
