"""Every usage line of the README ("Using it") runs as written, in order, in a fresh folder.

Only the sizes are shrunk (episodes, frames, image size, preset, planner budget) and the
server's ports are free ones; every other argument, the paths included, is the README's.
A new line in that block needs a rule here only if it has a size of its own.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim_runner.demo import free_port, stop_process

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]

SHRINK = {
    "collect": {"--episodes": "3", "--frames": "4", "--workers": "1"},
    "train": {"--preset": "tiny"},
    "bench": {"--episodes": "1"},
}
"""Per command: the README's flags whose values are replaced by tiny ones."""

APPEND = {
    "collect": ["--image-size", "56"],  # the tiny preset reads 56 px images
    "train": ["--epochs", "1", "--threads", "1"],
    "eval": ["--no-novelty"],
    "bench": ["--samples", "8", "--topk", "2", "--iterations", "1", "--horizon", "2", "--budget", "1", "--no-figures"],
}
"""Per command: flags added after the README's (argparse lets the last one win)."""


def usage_lines() -> list[list[str]]:
    """The ``wmvae ...`` lines of the README's "Using it" block, comments stripped, as argv."""
    text = (ROOT / "README.md").read_text()
    block = re.search(r"## Using it\s+```text\n(.*?)```", text, re.S)
    assert block, "README.md has no ```text block under '## Using it'"
    lines = [line.split("#", 1)[0].strip() for line in block.group(1).splitlines()]
    return [shlex.split(line) for line in lines if line.startswith("wmvae ")]


def shrink(argv: list[str], ports: dict[str, int]) -> list[str]:
    command = argv[1] if len(argv) > 1 else ""
    out = list(argv[1:])
    for flag, value in SHRINK.get(command, {}).items():
        if flag in out:
            out[out.index(flag) + 1] = value
    out = [re.sub(r"127\.0\.0\.1:8000\b", f"127.0.0.1:{ports['http']}", a) for a in out]
    if command == "serve":
        for flag, key in (("--http-port", "http"), ("--grpc-port", "grpc")):
            if flag in out:
                out[out.index(flag) + 1] = str(ports[key])
        out += ["--host", "127.0.0.1", "--threads", "1"]
    return out + APPEND.get(command, [])


def _wait_ready(proc: subprocess.Popen, url: str, log: Path, timeout_s: float = 180.0) -> None:
    import client

    probe = client.connect(url, retry=client.NO_RETRY)
    deadline = time.monotonic() + timeout_s
    try:
        while True:
            try:
                if probe.health(timeout_s=2.0).ready:
                    return
            except Exception:  # not listening yet
                pass
            if proc.poll() is not None:
                pytest.fail(f"`wmvae serve` exited with {proc.returncode}; its log ends:\n{log.read_text()[-2000:]}")
            if time.monotonic() > deadline:
                pytest.fail(f"`wmvae serve` not ready within {timeout_s:g} s")
            time.sleep(0.5)
    finally:
        probe.close()


def test_readme_usage_block_is_found():
    commands = [argv[1] for argv in usage_lines()]
    for expected in ("collect", "train", "eval", "serve", "bench", "report"):
        assert expected in commands, f"README usage block lost its `wmvae {expected}` line"


def test_every_readme_usage_line_runs(tmp_path: Path):
    ports = {"http": free_port(), "grpc": free_port()}
    server: subprocess.Popen | None = None
    serve_log = tmp_path / "serve.log"
    try:
        for argv in usage_lines():
            args = shrink(argv, ports)
            cmd = [sys.executable, "-m", "wmvae.cli", *args]
            if args[0] == "serve":
                with open(serve_log, "wb") as log:
                    server = subprocess.Popen(cmd, cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
                _wait_ready(server, f"http://127.0.0.1:{ports['http']}", serve_log)
                continue
            done = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
            assert done.returncode == 0, (
                f"README line `{' '.join(argv)}` (run as `wmvae {' '.join(args)}`) exited {done.returncode}:\n"
                f"{done.stdout[-2000:]}\n{done.stderr[-3000:]}"
            )
    finally:
        if server is not None:
            stop_process(server)
    assert (tmp_path / "runs" / "granular" / "config.json").exists()
    assert (tmp_path / "bench_out" / "report" / "index.html").exists()
