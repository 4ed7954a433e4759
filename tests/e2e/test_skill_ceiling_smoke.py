"""benchmarks/skill_ceiling.py end to end at a tiny size: nudged replays of held-out pushes."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.benchmark, pytest.mark.e2e]
ROOT = Path(__file__).resolve().parents[2]


def test_skill_ceiling_smoke(live_server, tiny_heldout, tmp_path: Path):
    data = tiny_heldout()
    out_json = tmp_path / "ceiling.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "skill_ceiling.py"), live_server["checkpoint"], "--data", str(data),
           "--starts", "0", "--horizon", "2", "--samples", "2", "--workers", "1", "--out", str(out_json)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads(out_json.read_text())
    assert report["windows"] == 2 and report["samples"] == 2 and [r["k"] for r in report["rows"]] == [1, 2]
    for row in report["rows"]:
        assert row["mse_copy"] > 0 and row["mse_replay"] > 0  # a 1e-7 m nudge changes where a push leaves the heap
        assert row["ceiling"] <= 1 and row["ceiling_ci"][0] <= row["ceiling_ci"][1]
        assert math.isfinite(row["skill_model"]) and row["replay_off_mm"] < row["moved_mm"]
    # Past the episodes' frames is refused by name.
    bad = subprocess.run(cmd[:-2] + ["--starts", "2"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert bad.returncode != 0 and "run past the 3 frames" in bad.stderr
