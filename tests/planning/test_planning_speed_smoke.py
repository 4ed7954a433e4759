"""benchmarks/bench_planning_speed.py runs end to end at a tiny size and prints every section."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.benchmark
ROOT = Path(__file__).resolve().parents[2]


def test_planning_speed_benchmark_smoke(tmp_path):
    out_json = tmp_path / "speed.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_planning_speed.py"), "--iterations", "1", "--samples", "4",
           "--topk", "2", "--horizon", "2", "--batch-problems", "2", "--lever-rounds", "1", "--allocator-rounds", "0",
           "--skip-compile", "--repeats", "1", "--agree-problems", "1", "--threads", "1", "--matmul-size", "256",
           "--json", str(out_json)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    for section in ("matmul 256^3", "fast path", "whole plan", "agreement"):
        assert section in out.stdout
    result = json.loads(out_json.read_text())
    assert set(result["plans"]) >= {"float32, 1 problem", "fast, 1 problem", "fast, 2 problems together"}
    assert all(v["s_per_plan"] > 0 for v in result["plans"].values())
    assert 0.0 <= min(result["agreement"]["first_iteration_elite_overlap"]) <= 1.0
