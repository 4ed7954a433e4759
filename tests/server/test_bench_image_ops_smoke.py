"""benchmarks/bench_image_ops.py runs at a tiny size and reports both libraries (no timing)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.benchmark
ROOT = Path(__file__).resolve().parents[2]


def test_bench_image_ops_smoke(tmp_path):
    out_json = tmp_path / "rows.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_image_ops.py"), "--sides", "64", "--targets", "28", "--repeats", "1", "--json", str(out_json)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    rows = json.loads(out_json.read_text())
    assert {r["op"] for r in rows} == {"decode", "resize"}
    resize = next(r for r in rows if r["op"] == "resize")
    # The OpenCV resizes are not the encoder's numbers: the benchmark must show by how much.
    assert resize["cv2_area_diff_mean"] > 0 and resize["cv2_area_diff_max"] >= resize["cv2_area_diff_mean"]
