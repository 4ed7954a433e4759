"""benchmarks/cost_alignment.py end to end at a tiny size, and its latent costs on known latents."""

from __future__ import annotations

import importlib.util
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import pytest
import torch

pytestmark = [pytest.mark.benchmark, pytest.mark.e2e]
ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "cost_alignment.py"


def _module():
    spec = importlib.util.spec_from_file_location("cost_alignment", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_latent_costs_on_known_latents():
    costs = _module().latent_costs
    goal = torch.randn(16, 3)  # a 4 x 4 patch grid
    same = costs(goal[None], goal)
    assert set(same) == set(_module().LATENT_COSTS) and all(abs(v[0]) < 1e-6 for v in same.values())
    # Two patches swapped within a 2 x 2 block: every patch differs, the block's average does not.
    swapped = goal.clone()
    swapped[[0, 1]] = goal[[1, 0]]
    c = costs(swapped[None], goal)
    assert c["mse"][0] > 0 and abs(c["pool2"][0]) < 1e-6 and abs(c["pool4"][0]) < 1e-6 and abs(c["mean"][0]) < 1e-6
    shifted = costs((goal + 1.0)[None], goal)
    assert shifted["mse"][0] == pytest.approx(1.0) and shifted["mean"][0] == pytest.approx(1.0)


def test_cost_alignment_smoke(live_server, tmp_path: Path):
    from sim_runner.collect import CollectConfig, collect

    data = tmp_path / "heldout.h5"
    fast = {"lift_speed": 1.0, "push_speed": 1.0, "settle_steps": 40}
    collect(CollectConfig(scene="granular", episodes=2, frames=3, out=str(data), seed=13, image_size=56, scene_params=fast), progress=False)
    out_json = tmp_path / "alignment.json"
    cmd = [sys.executable, str(SCRIPT), live_server["checkpoint"], "--data", str(data), "--episodes", "2", "--steps", "2",
           "--random", "2", "--perturbed", "2", "--noise", "0,0.5", "--workers", "1", "--json", str(out_json)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads(out_json.read_text())
    rows, summary = report["rows"], report["summary"]
    assert len(rows) == 2 and rows[0]["kinds"] == ["random", "random", "perturbed 0", "perturbed 0.5"]
    for r in rows:
        cd = r["scores"]["cd"]
        assert len(cd) == 4 and all(v >= 0 for v in cd)
        assert cd[2] < 1e-3  # noise 0: the recorded pushes replayed from the recorded start reach the goal
        assert r["scores"]["real_mse"][2] < min(r["scores"]["real_mse"][:2])  # ... and their frame is the goal's
    assert summary["cd"]["mean_ratio_first_ranked"] <= summary["model_mse"]["mean_ratio_first_ranked"] + 1e-9
    assert all(math.isfinite(summary[k]["median_spearman_with_cd"]) for k in ("real_mse", "model_mse", "real_pixels"))
    bad = subprocess.run(cmd[:-2] + ["--noise", "0,x"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert bad.returncode != 0 and "--noise" in bad.stderr and "'0,x'" in bad.stderr
    bad = subprocess.run(cmd[:-2] + ["--workers", "0"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert bad.returncode != 0 and "--workers must be >= 1, got 2 and 0" in bad.stderr
    # Goals the recorded pushes never moved the heap to (frame 2 = frame 0) are skipped by name, not divided by.
    unmoved = tmp_path / "unmoved.h5"
    shutil.copy(data, unmoved)
    with h5py.File(unmoved, "r+") as f:
        f["particles"][:, 2] = f["particles"][:, 0]
    bad = subprocess.run([unmoved if a == str(data) else a for a in cmd], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert bad.returncode != 0 and "skipping episode(s) 0, 1" in bad.stderr and "in none of its first 2 episodes" in bad.stderr
