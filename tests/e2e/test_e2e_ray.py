"""``--ray``: collection and benchmark episodes as Ray tasks on a local cluster of two nodes (a
head and a worker, separate processes on loopback), against the same runs made locally."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import socket
import subprocess
import sys
from pathlib import Path
from typing import Iterator

import pytest

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

ray = pytest.importorskip("ray", reason="the ray extra (pip install -e '.[ray]')")

FAST = ["--param", "lift_speed=1.0", "--param", "push_speed=1.0", "--param", "settle_steps=40"]
TINY = ["--horizon", "2", "--samples", "8", "--topk", "2", "--iterations", "1", "--actions-per-plan", "1", "--budget", "1"]
# Fields of a results row that tell when and how fast it ran, not what it found.
RUN_FIELDS = ("timings", "server_timings", "finished_at")


def _what_it_found(value):
    """A results row without its timings (the *_s fields and RUN_FIELDS, at any depth)."""
    if isinstance(value, dict):
        return {k: _what_it_found(v) for k, v in value.items() if k not in RUN_FIELDS and not k.endswith("_s")}
    if isinstance(value, list):
        return [_what_it_found(v) for v in value]
    return value


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory) -> Iterator[str]:
    """The address of a running two-node cluster of one CPU per node; stopped after the module."""
    ray_cli = shutil.which("ray", path=str(Path(sys.executable).parent)) or shutil.which("ray")
    if ray_cli is None:
        pytest.skip("the ray command line is not installed")
    root = tmp_path_factory.mktemp("ray")
    token = root / "auth_token"
    token.write_text(secrets.token_hex(32))
    env = {**os.environ, "RAY_AUTH_TOKEN_PATH": str(token), "RAY_USAGE_STATS_ENABLED": "0"}
    port = _free_port()
    address = f"127.0.0.1:{port}"
    common = ["--num-cpus", "1", "--disable-usage-stats"]
    old = {k: os.environ.get(k) for k in ("RAY_AUTH_TOKEN_PATH", "RAY_USAGE_STATS_ENABLED")}
    try:
        subprocess.run(
            # Ray's default temp dir: its socket paths must stay under the 107 characters Unix allows.
            [ray_cli, "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port), "--include-dashboard=false",
             *common], env=env, check=True, capture_output=True, timeout=120,
        )
        subprocess.run(
            [ray_cli, "start", "--address", address, "--node-ip-address", "127.0.0.1", *common], env=env, check=True,
            capture_output=True, timeout=120,
        )
        os.environ.update({"RAY_AUTH_TOKEN_PATH": str(token), "RAY_USAGE_STATS_ENABLED": "0"})
        yield address
    finally:
        if ray.is_initialized():
            ray.shutdown()
        subprocess.run([ray_cli, "stop", "--force"], env=env, capture_output=True, timeout=120)
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _rows(path: Path) -> dict[str, dict]:
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    return {r["key"]: _what_it_found(r) for r in rows}


def test_collect_and_bench_fan_out_over_both_nodes_with_the_local_results(cluster, live_server, tmp_path: Path, capsys):
    from wmvae.cli import main
    from wmvae.data import open_dataset

    collect = ["collect", "--scene", "granular", "--episodes", "2", "--frames", "3", "--image-size", "56", "--seed", "5",
               "--no-progress", *FAST]
    assert main([*collect, "--out", str(tmp_path / "local.h5")]) == 0
    capsys.readouterr()
    assert main([*collect, "--out", str(tmp_path / "ray.h5"), "--ray", cluster]) == 0
    printed = capsys.readouterr().err
    assert "collecting on Ray: 2 CPUs" in printed
    nodes = [line for line in printed.splitlines() if line.startswith("node ")]
    assert len(nodes) == 2, printed  # both nodes ran episodes
    local, fanned = open_dataset(tmp_path / "local.h5"), open_dataset(tmp_path / "ray.h5")
    try:
        assert fanned.content_sha256() == local.content_sha256()
    finally:
        local.close()
        fanned.close()

    bench = ["bench", "--server", live_server["http"], "--scenes", "granular", "--weights", "0,0.25", "--episodes", "1",
             "--seed", "3", "--no-figures", *TINY, "--image-size", "56",
             *[a for kv in ("lift_speed=1.0", "push_speed=1.0", "settle_steps=40") for a in ("--scene-param", kv)]]
    assert main([*bench, "--out", str(tmp_path / "bench-local")]) == 0
    assert main([*bench, "--out", str(tmp_path / "bench-ray"), "--ray", cluster]) == 0
    local_rows, ray_rows = _rows(tmp_path / "bench-local" / "results.jsonl"), _rows(tmp_path / "bench-ray" / "results.jsonl")
    assert sorted(ray_rows) == sorted(local_rows) and len(local_rows) == 4  # 2 MPC episodes, 2 baselines
    for key, row in local_rows.items():
        assert ray_rows[key] == row, key
    # A rerun resumes: every row is found, nothing runs twice.
    capsys.readouterr()
    assert main([*bench, "--out", str(tmp_path / "bench-ray"), "--ray", cluster]) == 0
    assert "0 episodes run, 2 reused" in capsys.readouterr().out
    assert len((tmp_path / "bench-ray" / "results.jsonl").read_text().splitlines()) == 4


def _serve_on_ray(checkpoint: str, cluster: str, port: int, log_path: Path, replicas: int,
                  env: dict[str, str] | None = None) -> subprocess.Popen:
    """``wmvae serve --ray`` on ``cluster`` in its own session, its output in ``log_path``."""
    cmd = [sys.executable, "-m", "wmvae.cli", "serve", "--checkpoint", checkpoint, "--ray", cluster,
           "--ray-replicas", str(replicas), "--ray-replica-cpus", "0.5", "--http-port", str(port), "--threads", "1"]
    with open(log_path, "w") as log_file:
        return subprocess.Popen(cmd, stdout=log_file, stderr=subprocess.STDOUT, start_new_session=True,
                                env={**os.environ, **(env or {})})


def test_ray_errors_name_the_address(tmp_path: Path, capsys):
    from wmvae.cli import main

    address = f"127.0.0.1:{_free_port()}"  # nothing listens there
    code = main(["collect", "--scene", "granular", "--episodes", "1", "--frames", "2", "--image-size", "32",
                 "--out", str(tmp_path / "x.h5"), "--no-progress", "--ray", address])
    assert code == 2
    assert f"--ray {address}" in capsys.readouterr().err


def test_serve_on_ray_replicas_answer_plans_and_a_killed_replica_loses_no_request(cluster, live_server, tmp_path: Path):
    import signal
    import threading
    import time

    import httpx
    import numpy as np

    import client

    port = _free_port()
    log_path = tmp_path / "serve.log"
    proc = _serve_on_ray(live_server["checkpoint"], cluster, port, log_path, replicas=2)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 300
        while True:  # the proxy answers once the application is deployed and its replicas warm
            assert proc.poll() is None and time.monotonic() < deadline, log_path.read_text()[-3000:]
            try:
                if httpx.get(f"{url}/readyz", timeout=5).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(1)
        # Both replicas answer, each with its own engine; the second may still be warming up when
        # the first is ready, and Ray Serve routes only to ready replicas.
        replicas: set[str] = set()
        while len(replicas) < 2 and time.monotonic() < deadline:
            replicas.add(httpx.get(f"{url}/readyz", timeout=10).headers["x-replica"])
            time.sleep(0.1)
        assert len(replicas) == 2, replicas
        # One /metrics speaks for both replicas, whichever of them answers the scrape.
        named: set[str] = set()
        while named != replicas and time.monotonic() < deadline:
            text = httpx.get(f"{url}/metrics", timeout=10).text
            named = {line.split('replica="', 1)[1].split('"', 1)[0] for line in text.splitlines()
                     if line.startswith("wmvae_memory_budget_bytes{")}
            time.sleep(0.5)
        assert named == replicas, text[-2000:]

        planner = client.connect(url, retry=client.RetryPolicy(max_attempts=6))
        model = planner.models()[0]
        image = np.zeros((model.image_size, model.image_size, 3), np.uint8)
        done, errors = [0], []

        def plans() -> None:
            for _ in range(10):
                try:
                    planner.plan(image, image, model=model.name, horizon=2, samples=8, topk=2, iterations=1)
                    done[0] += 1
                except Exception as exc:  # noqa: BLE001 - every failure is counted
                    errors.append(repr(exc))

        threads = [threading.Thread(target=plans) for _ in range(3)]
        for t in threads:
            t.start()
        time.sleep(1.0)
        victim = sorted(replicas)[0]
        os.kill(int(victim.rsplit(":", 1)[1]), signal.SIGKILL)  # one replica dies mid-load
        for t in threads:
            t.join(timeout=180)
        assert errors == [] and done[0] == 30
        planner.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            assert proc.wait(timeout=120) == 0, log_path.read_text()[-3000:]
        finally:
            if proc.poll() is None:
                proc.kill()


def test_serve_on_ray_stopped_while_its_replicas_load_takes_the_application_down(cluster, live_server, tmp_path: Path):
    """SIGTERM while serve.run still waits for the replicas: the application is deleted and the
    process exits 0, as after a signal once it is up (the default action would end it at once)."""
    import signal
    import time

    log_path = tmp_path / "serve.log"
    proc = _serve_on_ray(live_server["checkpoint"], cluster, _free_port(), log_path, replicas=1, env={"WMVAE_LOG": "INFO"})
    try:
        deadline = time.monotonic() + 300
        while "deploying on Ray Serve" not in log_path.read_text():
            assert proc.poll() is None and time.monotonic() < deadline, log_path.read_text()[-3000:]
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)  # the replica is still loading: its warm-up takes seconds
        assert proc.wait(timeout=180) == 0, log_path.read_text()[-3000:]
        log = log_path.read_text()
        assert log.index("deploying on Ray Serve") < log.index("stopping: deleting the Ray Serve application")
    finally:
        if proc.poll() is None:
            proc.kill()
