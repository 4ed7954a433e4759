"""Both transports in one process: client disconnects, `wmvae serve` start-up, readiness and SIGTERM drain."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from server.cli import checkpoint_dirs, load_models
from server.runtime import PlannerServer
from server.settings import ServerSettings
from server_testkit import SMALL_PLAN, b64, hold, make_engine, png_bytes, wait_until

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[2]
START_TIMEOUT_S = 90


def _plan_body(seed: int = 0, **overrides) -> dict:
    return {"start_image": b64(png_bytes(seed)), "goal_image": b64(png_bytes(seed + 1)), "seed": seed, **SMALL_PLAN, **overrides}


def test_http_client_that_disconnects_frees_its_place(world_model, gate):
    engine = make_engine(world_model, gate=gate)
    server = PlannerServer(engine, ServerSettings(http_port=0, grpc_port=0)).start_background()
    url = f"http://127.0.0.1:{server.http_port}/v1/plan"
    try:
        entered = hold(engine, gate)
        running = threading.Thread(target=lambda: httpx.post(url, json=_plan_body(0), timeout=30))
        running.start()
        assert wait_until(entered.is_set)
        with pytest.raises(httpx.ReadTimeout):
            httpx.post(url, json=_plan_body(1), timeout=httpx.Timeout(0.5, connect=5))
        assert wait_until(lambda: engine.queued() == 0, timeout_s=5), "the disconnected request kept its place"
        gate.set()
        running.join(30)
        assert httpx.post(url, json=_plan_body(2), timeout=30).status_code == 200
        metrics = httpx.get(f"http://127.0.0.1:{server.http_port}/metrics", timeout=10).text
        assert 'wmvae_requests_total{code="CANCELLED",operation="plan",transport="http"} 1.0' in metrics
    finally:
        gate.set()
        server.stop_background()


def test_duplicate_scenes_are_a_clear_error_and_folders_of_runs_are_found(checkpoint_dir, tmp_path):
    with pytest.raises(ValueError, match="both for scene 'test'"):
        load_models([checkpoint_dir, checkpoint_dir], "cpu")
    assert checkpoint_dirs([checkpoint_dir.parent]) == [checkpoint_dir]
    with pytest.raises(ValueError, match="neither a checkpoint"):
        checkpoint_dirs([tmp_path])


def _read_ports(process: subprocess.Popen, lines: list[str]) -> tuple[int, int]:
    """Read the server's log until its ready line (bounded); returns (http_port, grpc_port)."""
    end = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < end:
        line = process.stderr.readline()
        if not line:
            if process.poll() is not None:
                break
            continue
        lines.append(line)
        match = re.search(r"ready: HTTP http://127\.0\.0\.1:(\d+), gRPC 127\.0\.0\.1:(\d+)", line)
        if match:
            return int(match.group(1)), int(match.group(2))
    process.kill()
    raise AssertionError("the server never said it was ready:\n" + "".join(lines))


def test_wmvae_serve_starts_serves_both_transports_and_drains_on_sigterm(checkpoint_dir, tmp_path):
    token_file = tmp_path / "token"
    token_file.write_text("cli-token\n")
    env = {**os.environ, "WMVAE_LOG": "INFO", "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    command = [
        sys.executable, "-m", "wmvae.cli", "serve", "--checkpoint", str(checkpoint_dir), "--http-port", "0",
        "--grpc-port", "0", "--token-file", str(token_file), "--threads", "1", "--drain-timeout", "30",
        "--memory-budget", "2GiB", "--request-timeout", "5", "--keep-alive-timeout", "2", "--max-connections", "256",
        "--allowed-hosts", "127.0.0.1,localhost",
    ]
    process = subprocess.Popen(command, cwd=ROOT, env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    lines: list[str] = []
    try:
        http_port, grpc_port = _read_ports(process, lines)
        base = f"http://127.0.0.1:{http_port}"
        auth = {"Authorization": "Bearer cli-token"}
        assert httpx.get(f"{base}/readyz", timeout=10).json() == {"status": "ready"}
        assert httpx.post(f"{base}/v1/plan", json=_plan_body(), headers=auth, timeout=30).status_code == 200
        assert httpx.get(f"{base}/healthz", headers={"host": "attacker.example"}, timeout=10).status_code == 400
        with grpc.insecure_channel(f"127.0.0.1:{grpc_port}") as channel:
            status = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=10).status
            assert status == health_pb2.HealthCheckResponse.SERVING

        # A long plan is running when SIGTERM arrives: it must still get its answer.
        result: dict = {}
        long_plan = _plan_body(horizon=3, samples=32, topk=4, iterations=100)
        worker = threading.Thread(target=lambda: result.update(r=httpx.post(f"{base}/v1/plan", json=long_plan, headers=auth, timeout=60)))
        worker.start()

        def active() -> bool:
            text = httpx.get(f"{base}/metrics", headers=auth, timeout=10).text
            return 'wmvae_active_plans{model="test"} 1.0' in text

        assert wait_until(active, timeout_s=30)
        process.send_signal(signal.SIGTERM)
        worker.join(60)
        assert result["r"].status_code == 200, result["r"].text
        assert json.loads(result["r"].text)["iterations"] == 100
        assert process.wait(timeout=60) == 0
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(10)
    log = "".join(lines) + process.stderr.read()
    assert "RANDOM-INIT encoder" in log and "draining" in log and "server stopped" in log
    assert "memory budget 2.00 GiB" in log


def test_serve_rejects_a_negative_inference_chunk(tmp_path):
    import argparse

    from server.cli import add_arguments, run

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--checkpoint", str(tmp_path), "--inference-chunk", "-1"])
    assert args.precision == "auto" and parser.parse_args(["--checkpoint", "x"]).inference_chunk == 256
    with pytest.raises(ValueError, match="--inference-chunk"):
        run(args)


def test_serve_parses_sizes_and_host_lists():
    import argparse

    from server.cli import _host_list, add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--checkpoint", "x", "--memory-budget", "512MiB"])
    assert args.memory_budget == 512 * 2**20 and parser.parse_args(["--checkpoint", "x"]).memory_budget is None
    with pytest.raises(SystemExit):
        parser.parse_args(["--checkpoint", "x", "--memory-budget", "lots"])
    assert _host_list("Planner.internal, .example.org") == ("planner.internal", ".example.org") and _host_list(None) is None
    with pytest.raises(ValueError):
        _host_list(" , ")


def test_serve_runs_on_the_event_loop_it_is_asked_for():
    import asyncio

    from server.cli import EVENT_LOOPS, event_loop_factory, run_on_loop

    async def loop_module() -> str:
        return type(asyncio.get_running_loop()).__module__

    assert run_on_loop(loop_module(), "asyncio").startswith("asyncio")
    uvloop = pytest.importorskip("uvloop")
    assert event_loop_factory(None) is uvloop.new_event_loop  # the default where installed
    assert run_on_loop(loop_module(), "uvloop").startswith("uvloop")
    assert EVENT_LOOPS == ("uvloop", "asyncio")
    with pytest.raises(ValueError, match="--event-loop: 'trio' is not one of uvloop, asyncio"):
        event_loop_factory("trio")
