"""benchmarks/plan_in_model.py end to end at a tiny size: CEM with the dropout disagreement as the novelty, and gd."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.benchmark, pytest.mark.e2e]
ROOT = Path(__file__).resolve().parents[2]


def _command(checkpoint: str, data: Path, *args: str) -> list[str]:
    return [sys.executable, str(ROOT / "benchmarks" / "plan_in_model.py"), checkpoint, "--data", str(data),
            "--steps", "2", "--iterations", "2", "--weights", "0,1",
            "--precision", "float32", *args]


def test_plan_in_model_smoke(live_server, tmp_path: Path):
    from sim_runner.collect import CollectConfig, collect

    data = tmp_path / "heldout.h5"
    fast = {"lift_speed": 1.0, "push_speed": 1.0, "settle_steps": 40}
    collect(CollectConfig(scene="granular", episodes=2, frames=3, out=str(data), seed=13, image_size=56, scene_params=fast), progress=False)
    out_json = tmp_path / "plan.json"
    cmd = _command(live_server["checkpoint"], data, "--planner", "cem", "--episodes", "2", "--samples", "8", "--topk", "2",
                   "--novelty-source", "dropout", "--dropout-samples", "2", "--json", str(out_json))
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads(out_json.read_text())
    summary, rows = report["summary"], report["rows"]
    assert summary["episodes"] == 2 and len(rows) == 2 and report["args"]["novelty_source"] == "dropout"
    assert all(r["novelty_recorded"] > 0 for r in rows)
    for key in ("w0", "w1"):
        assert summary[key]["median_novelty_plan"] > 0 and all(r[key]["final_cd_mm"] >= 0 for r in rows)
        assert all(r[key]["distance_to_recorded"] >= 0 for r in rows) and summary[key]["median_distance_to_recorded"] >= 0
    bad = subprocess.run(cmd[:-2] + ["--dropout-samples", "1"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert bad.returncode != 0 and "--dropout-samples 1" in bad.stderr and ">= 2" in bad.stderr

    # Another planner, with its own options (gd descends the VAE's score, so the VAE is the novelty here).
    gd_json = tmp_path / "plan-gd.json"
    gd = _command(live_server["checkpoint"], data, "--planner", "gd", "--episodes", "1", "--samples", "2", "--topk", "1",
                  "--warm-start-noise", "0", "--planner-option", "seed_samples=4", "--json", str(gd_json))
    out = subprocess.run(gd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads(gd_json.read_text())
    assert report["args"]["planner"] == "gd" and report["summary"]["episodes"] == 1
    assert report["summary"]["w1"]["median_novelty_plan"] > 0
    warm = report["rows"][0]["warm_start"]  # noise 0: the warm start is the recorded actions themselves
    assert warm["distance_to_recorded"] < 1e-4 and warm["cost"] == pytest.approx(report["rows"][0]["cost_recorded"], rel=1e-3)
    assert report["summary"]["warm_start"]["median_distance_to_recorded"] < 1e-4
    bad = subprocess.run(gd[:-4] + ["--planner-option", "seed_samples=1"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert bad.returncode != 0 and "--planner gd --planner-option" in bad.stderr and "seed_samples" in bad.stderr
    bad = subprocess.run(gd[:-6] + ["--warm-start-noise", "-1"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert bad.returncode != 0 and "--warm-start-noise must be >= 0, got -1" in bad.stderr
