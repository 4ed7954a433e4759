"""Fixtures of the server tests: a tiny world model, its checkpoint, engines and servers on loopback."""

from __future__ import annotations

import threading
from typing import Iterator

import pytest
import torch

from server.engine import Engine
from server.runtime import PlannerServer
from server.settings import ServerSettings
from server_testkit import TOKEN


@pytest.fixture(scope="session")
def world_model():
    """An untrained tiny world model (16 patches x 32 channels) with action bounds [-1, 1]."""
    from wmvae.config import tiny_config
    from wmvae.world_model import WorldModel

    torch.manual_seed(0)
    model = WorldModel.build(tiny_config("test")).eval()
    model.set_action_bounds([-1.0] * 4, [1.0] * 4)
    return model


@pytest.fixture(scope="session")
def checkpoint_dir(world_model, tmp_path_factory):
    from wmvae.checkpoint import save_checkpoint

    return save_checkpoint(world_model, tmp_path_factory.mktemp("ckpt") / "test")


@pytest.fixture(scope="module")
def engine(world_model) -> Iterator[Engine]:
    """A shared engine with default settings (metrics accumulate: compare deltas)."""
    engine = Engine({"test": world_model}).start()
    engine.warmup()
    yield engine
    engine.close(drain=False)


@pytest.fixture
def gate() -> Iterator[threading.Event]:
    """Open unless a test clears it; opened again at teardown."""
    g = threading.Event()
    g.set()
    yield g
    g.set()


@pytest.fixture(scope="module")
def running_server(engine) -> Iterator[PlannerServer]:
    """The shared engine served over HTTP and gRPC on free loopback ports, with a token."""
    server = PlannerServer(engine, ServerSettings(http_port=0, grpc_port=0, token=TOKEN)).start_background()
    yield server
    server.stop_background()
