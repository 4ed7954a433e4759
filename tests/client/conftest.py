"""Fake planner servers for the client tests: an HTTP app under uvicorn and a gRPC servicer,
both on loopback ports, whose answers (and failures) the test scripts.

They speak the wire format of ``server/README.md`` and ``protos/wmvae/v1/planner.proto``
but compute nothing: the client's encoding, decoding, retries and errors are tested apart
from the engine's timing.
"""

from __future__ import annotations

import base64
import io
import socket
import threading
import time
from concurrent import futures
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np
import pytest
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from PIL import Image

N_PATCH, D_LAT = 4, 3


@dataclass
class Script:
    """What the fake servers do: fail the first ``fail`` calls with ``status``, then answer."""

    fail: int = 0
    status: int = 429
    retry_after: str | None = None
    message: str = "engine queue is full"
    calls: list[tuple[float, str]] = field(default_factory=list)
    requests: list[Any] = field(default_factory=list)
    delay_s: float = 0.0
    plain: bool = False
    """HTTP: fail with a plain-text body, as a proxy in front of the server does."""

    def should_fail(self, path: str) -> bool:
        self.calls.append((time.monotonic(), path))
        if self.delay_s:
            time.sleep(self.delay_s)
        if self.fail > 0:
            self.fail -= 1
            return True
        return False


def _png(image: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return buf.getvalue()


def _image_shape(data: bytes) -> list[int]:
    with Image.open(io.BytesIO(data)) as img:
        return [img.height, img.width, 3]


def _tensor_json(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a, dtype="<f4")
    return {"data": base64.b64encode(a.tobytes()).decode(), "shape": list(a.shape)}


def _tensor_from_json(obj: dict) -> np.ndarray:
    return np.frombuffer(base64.b64decode(obj["data"]), dtype="<f4").reshape(obj["shape"])


def fake_plan_actions(horizon: int, warm: np.ndarray | None) -> np.ndarray:
    """The fake's plan: the warm start padded with a fixed action, so tests can check it arrived."""
    out = np.tile(np.array([[0.01, 0.02, 0.03, 0.04]], dtype=np.float32), (horizon, 1))
    if warm is not None:
        k = min(horizon, len(warm))
        out[:k] = warm[:k]
    return out


TIMINGS = {"queue_s": 0.001, "encode_s": 0.002, "compute_s": 0.003, "total_s": 0.01}
MODEL = {
    "name": "granular",
    "encoder": "dinov2_tiny",
    "encoder_weights_source": "random(seed=0)",
    "encoder_weights_sha256": "ab" * 32,
    "encoder_random_init": True,
    "image_size": 56,
    "latent_shape": [N_PATCH, D_LAT],
    "action_dim": 4,
    "step_action_dim": 4,
    "action_low": [-0.3] * 4,
    "action_high": [0.3] * 4,
    "history": 1,
    "frameskip": 1,
    "novelty_train_mean": 0.5,
}


def make_http_app(script: Script):
    app = FastAPI()

    def failure() -> Response:
        headers = {"retry-after": script.retry_after} if script.retry_after is not None else {}
        if script.plain:
            return PlainTextResponse("Internal Server Error", status_code=script.status)
        code = "RESOURCE_EXHAUSTED" if script.status == 429 else "UNAVAILABLE"
        return JSONResponse({"error": {"code": code, "message": script.message}}, status_code=script.status, headers=headers)

    @app.post("/v1/plan")
    async def plan(request: Request):
        body = await request.json()
        script.requests.append(body)
        if script.should_fail("plan"):
            return failure()
        if body.get("samples") == 0:
            return JSONResponse({"error": {"code": "INVALID_ARGUMENT", "message": "samples must be in [1, 4096], got 0", "field": "samples"}}, status_code=422)
        horizon = int(body.get("horizon", 5))
        warm = np.asarray(body["warm_start"], np.float32) if "warm_start" in body else None
        start = _image_shape(base64.b64decode(body["start_image"])) if "start_image" in body else body["start_latent"]["shape"]
        return {
            "model": body.get("model") or "granular",
            "actions": fake_plan_actions(horizon, warm).tolist(),
            "total_cost": 1.5,
            "goal_cost": 1.0,
            "novelty_cost": 0.5,
            "novelty": [0.1] * horizon,
            "iterations": int(body.get("iterations", 30)),
            "stop_reason": "iterations",
            "seed": int(body.get("seed", 0)),
            "elites": body.get("warm_elites"),  # echoed: the client's reading of them is what is tested
            "timings": TIMINGS,
            "start_shape": start,
        }

    @app.post("/v1/rollout")
    async def rollout(request: Request):
        body = await request.json()
        script.requests.append(body)
        if script.should_fail("rollout"):
            return failure()
        t = len(body["actions"])
        out: dict[str, Any] = {"model": "granular", "novelty": [0.2] * t, "timings": TIMINGS}
        if body.get("return_latents"):
            out["latents"] = _tensor_json(np.full((t, N_PATCH, D_LAT), 0.5, np.float32))
        if body.get("return_frames"):
            frame = np.zeros((8, 8, 3), np.uint8)
            out["frames"] = [base64.b64encode(_png(frame + i)).decode() for i in range(t)]
        return out

    @app.post("/v1/novelty")
    async def novelty(request: Request):
        body = await request.json()
        script.requests.append(body)
        if script.should_fail("novelty"):
            return failure()
        n = len(body["images"]) if "images" in body else _tensor_from_json(body["latents"]).shape[0]
        return {"model": "granular", "scores": [0.3] * n, "timings": TIMINGS}

    @app.get("/v1/models")
    async def models():
        return {"models": [MODEL], "limits": {"max_samples": 4096}}

    @app.get("/healthz")
    async def healthz():
        return {"status": "ok"}

    @app.get("/readyz")
    async def readyz():
        return {"status": "ready"}

    return app


class ThreadedUvicorn:
    """An ASGI app under uvicorn in a daemon thread on an ephemeral loopback port."""

    def __init__(self, app: Any) -> None:
        import uvicorn

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off"))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    def __enter__(self) -> "ThreadedUvicorn":
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("the fake HTTP server did not start")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc: Any) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)
        self.sock.close()


def make_grpc_server(script: Script):
    """A fake ``wmvae.v1.Planner`` servicer (plus the health service) on a loopback port."""
    import grpc
    from grpc_health.v1 import health, health_pb2, health_pb2_grpc

    from protos.grpc_gen import planner_pb2 as pb
    from protos.grpc_gen import planner_pb2_grpc as pb_grpc

    codes = {429: grpc.StatusCode.RESOURCE_EXHAUSTED, 503: grpc.StatusCode.UNAVAILABLE, 400: grpc.StatusCode.INVALID_ARGUMENT}

    def tensor(a: np.ndarray) -> Any:
        a = np.ascontiguousarray(a, dtype="<f4")
        return pb.Tensor(shape=list(a.shape), data=a.tobytes(), dtype="float32")

    def maybe_fail(context: Any, path: str) -> None:
        if script.should_fail(path):
            if script.retry_after is not None:
                context.set_trailing_metadata((("retry-after", script.retry_after),))
            context.abort(codes[script.status], script.message)

    timings = pb.Timings(**TIMINGS)

    class Fake(pb_grpc.PlannerServicer):
        def Plan(self, request, context):
            script.requests.append(request)
            maybe_fail(context, "plan")
            if request.HasField("samples") and request.samples == 0:
                context.set_trailing_metadata((("wmvae-field", "samples"),))
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, "samples must be in [1, 4096], got 0")
            horizon = request.horizon if request.HasField("horizon") else 5
            warm = None
            if request.HasField("warm_start"):
                warm = np.frombuffer(request.warm_start.data, "<f4").reshape(list(request.warm_start.shape))
            return pb.PlanResponse(
                model=request.model or "granular", actions=tensor(fake_plan_actions(horizon, warm)), total_cost=1.5, goal_cost=1.0,
                novelty_cost=0.5, novelty=[0.1] * horizon, iterations=request.iterations if request.HasField("iterations") else 30,
                stop_reason="iterations", seed=request.seed, timings=timings,
                elites=request.warm_elites if request.HasField("warm_elites") else None,  # echoed
            )

        def Rollout(self, request, context):
            script.requests.append(request)
            maybe_fail(context, "rollout")
            t = int(request.actions.shape[0])
            resp = pb.RolloutResponse(model="granular", novelty=[0.2] * t, timings=timings)
            if request.return_latents:
                resp.latents.CopyFrom(tensor(np.full((t, N_PATCH, D_LAT), 0.5, np.float32)))
            if request.return_frames:
                resp.frames.extend(_png(np.zeros((8, 8, 3), np.uint8) + i) for i in range(t))
            return resp

        def Novelty(self, request, context):
            script.requests.append(request)
            maybe_fail(context, "novelty")
            n = len(request.images) or int(request.latents.shape[0])
            return pb.NoveltyResponse(model="granular", scores=[0.3] * n, timings=timings)

        def Models(self, request, context):
            return pb.ModelsResponse(models=[pb.ModelInfo(**MODEL)])

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    pb_grpc.add_PlannerServicer_to_server(Fake(), server)
    health_servicer = health.HealthServicer()
    health_servicer.set("", health_pb2.HealthCheckResponse.SERVING)
    health_servicer.set("wmvae.v1.Planner", health_pb2.HealthCheckResponse.SERVING)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    return server, f"grpc://127.0.0.1:{port}"


@pytest.fixture
def script() -> Script:
    return Script()


@pytest.fixture(scope="module")
def _http_server() -> Iterator[tuple[str, dict]]:
    holder: dict = {"script": Script()}

    class Proxy:
        """Forwards to the current test's script, so that one server serves the module."""

        def __getattr__(self, name: str) -> Any:
            return getattr(holder["script"], name)

        def __setattr__(self, name: str, value: Any) -> None:
            setattr(holder["script"], name, value)

    with ThreadedUvicorn(make_http_app(Proxy())) as srv:  # type: ignore[arg-type]
        yield srv.url, holder


@pytest.fixture(scope="module")
def _grpc_server() -> Iterator[tuple[str, dict]]:
    holder: dict = {"script": Script()}

    class Proxy:
        def __getattr__(self, name: str) -> Any:
            return getattr(holder["script"], name)

        def __setattr__(self, name: str, value: Any) -> None:
            setattr(holder["script"], name, value)

    server, url = make_grpc_server(Proxy())  # type: ignore[arg-type]
    yield url, holder
    server.stop(grace=None)


@pytest.fixture(params=["http", "grpc"])
def fake(request, script: Script) -> Iterator[tuple[str, Script]]:
    """(url, script) of a fake server of either transport, scripted by this test."""
    url, holder = request.getfixturevalue(f"_{request.param}_server")
    holder["script"] = script
    yield url, script
