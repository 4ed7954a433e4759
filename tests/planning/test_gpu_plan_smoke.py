"""benchmarks/gpu_plan.py runs end to end on the CPU in its smoke mode."""

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.benchmark
ROOT = Path(__file__).resolve().parents[2]


def test_gpu_plan_smoke_on_cpu():
    cmd = [sys.executable, str(ROOT / "benchmarks" / "gpu_plan.py"), "--device", "cpu", "--configs", "float32,auto", "--iterations", "1",
           "--samples", "4", "--topk", "2", "--horizon", "2", "--repeats", "1"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "seconds per plan" in out.stdout and "TFLOP/s" in out.stdout
