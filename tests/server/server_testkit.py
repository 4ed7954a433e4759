"""Test kit of the server tests: images, tensors, a gated planner, engines, polling.

``GatedPlanner`` lets a test hold the engine inside a CEM iteration (:func:`hold`) so
that queues fill, deadlines pass and cancellations happen at a known moment, without
relying on how fast the machine is.
"""

from __future__ import annotations

import base64
import io
import threading
import time
from typing import Callable

import numpy as np
from PIL import Image
from prometheus_client.parser import text_string_to_metric_families

from server.engine import Engine
from server.settings import EngineSettings
from wmvae.planning import CEMPlanner

TOKEN = "test-token-0123456789"
# Small CEM settings: a plan takes milliseconds on the tiny model.
SMALL_PLAN = {"horizon": 3, "samples": 16, "topk": 4, "iterations": 3}
GATE_TIMEOUT_S = 30.0


class GatedPlanner(CEMPlanner):
    """A CEM planner whose every step waits for ``gate`` (bounded, so a broken test cannot hang)."""

    def __init__(self, model, gate: threading.Event, step_delay_s: float = 0.0) -> None:  # noqa: ANN001
        super().__init__(model)
        self.gate = gate
        self.step_delay_s = step_delay_s
        self.entered = threading.Event()

    def step(self, states) -> None:  # noqa: ANN001
        self.entered.set()
        if not self.gate.wait(GATE_TIMEOUT_S):
            raise RuntimeError("test gate never opened")
        if self.step_delay_s:
            time.sleep(self.step_delay_s)
        super().step(states)


def make_engine(model, gate: threading.Event | None = None, step_delay_s: float = 0.0, **settings) -> Engine:
    """A started, ready engine over ``model``; with ``gate``, its planner waits on it each step."""
    factory: Callable | None = None
    if gate is not None or step_delay_s:
        gate = gate or _open_gate()
        factory = lambda m, cls: GatedPlanner(m, gate, step_delay_s) if cls is CEMPlanner else cls(m)  # noqa: E731
    engine = Engine({"test": model}, EngineSettings(**settings), planner_factory=factory).start()
    engine.mark_ready()
    return engine


def _open_gate() -> threading.Event:
    gate = threading.Event()
    gate.set()
    return gate


def png_bytes(seed: int = 0, size: int = 64, mode: str = "RGB") -> bytes:
    rng = np.random.default_rng(seed)
    channels = {"RGB": 3, "RGBA": 4}.get(mode)
    shape = (size, size, channels) if channels else (size, size)
    buf = io.BytesIO()
    Image.fromarray(rng.integers(0, 256, shape, dtype=np.uint8), mode=mode).save(buf, format="PNG")
    return buf.getvalue()


def jpeg_bytes(seed: int = 0, size: int = 64) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.random.default_rng(seed).integers(0, 256, (size, size, 3), dtype=np.uint8)).save(buf, format="JPEG")
    return buf.getvalue()


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def latent_json(array: np.ndarray) -> dict:
    array = np.ascontiguousarray(array, dtype="<f4")
    return {"data": b64(array.tobytes()), "shape": list(array.shape)}


def huge_png_header(width: int = 20000, height: int = 20000) -> bytes:
    """A PNG whose header claims ``width`` x ``height`` pixels but whose data is a few bytes."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 16)) + chunk(b"IEND", b"")


def hold(engine: Engine, gate: threading.Event) -> threading.Event:
    """Close ``gate``: the engine's next CEM step waits. Returns the event set once it does."""
    gate.clear()
    planner = engine.planners["test"][CEMPlanner]
    planner.entered.clear()
    return planner.entered


def wait_until(predicate: Callable[[], bool], timeout_s: float = 30.0) -> bool:
    """Poll ``predicate`` until true (bounded); returns its last value."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def histogram(metrics_text: str, name: str) -> dict[str, float]:
    """Histogram ``name`` from Prometheus text: bucket counts by upper bound, ``_count`` and ``_sum``."""
    out = {}
    for family in text_string_to_metric_families(metrics_text):
        for s in family.samples:
            if s.name.startswith(name):
                out[s.labels.get("le", s.name[len(name):])] = s.value
    return out
