"""benchmarks/identifiability_ceiling.py end to end at a tiny size: every candidate simulated from the recorded state."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.benchmark, pytest.mark.e2e]
ROOT = Path(__file__).resolve().parents[2]


def _module():
    spec = importlib.util.spec_from_file_location("identifiability_ceiling", ROOT / "benchmarks" / "identifiability_ceiling.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_tie_probability_and_candidates():
    m = _module()
    assert m.tie_probability(better=0, ties=0, top=6) == 1.0
    assert m.tie_probability(better=0, ties=11, top=6) == pytest.approx(0.5)  # 12 level outcomes, 6 places
    assert m.tie_probability(better=6, ties=0, top=6) == 0.0
    assert m.tie_probability(better=3, ties=5, top=6) == pytest.approx(0.5)
    rng = np.random.default_rng(0)
    picked = m.draw_candidates(10, own=4, count=9, rng=rng)
    assert sorted(picked.tolist()) == [0, 1, 2, 3, 5, 6, 7, 8, 9]  # every other window once, never its own


def test_identifiability_ceiling_smoke(live_server, tiny_heldout, tmp_path: Path):
    data = tiny_heldout()
    out_json = tmp_path / "ceiling.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "identifiability_ceiling.py"), live_server["checkpoint"], "--data", str(data),
           "--starts", "0,1", "--candidates", "3", "--workers", "1", "--cache", str(tmp_path / "sims"), "--out", str(out_json)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads(out_json.read_text())
    assert report["candidates"] == 3 and report["top"] == 1 and report["simulated_transitions"] == 4
    assert report["replay_off_mm_max"] < 1e-6  # the recorded action, replayed in a forked process, lands where it was recorded
    assert [(r["episode"], r["start"]) for r in report["rows"]] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    for row in report["rows"]:
        assert 1 <= row["model_rank"] <= 3 and 0.0 <= row["ceiling_cd"] <= 1.0 and row["cd_better"] + row["cd_ties"] <= 2
    assert report["groups"]["all"]["transitions"] == 4
    # A second run resumes from the cache: nothing simulated again, the same figures.
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert again.returncode == 0, again.stderr[-2000:]
    resumed = json.loads(out_json.read_text())
    assert resumed["simulated_transitions"] == 0 and resumed["rows"] == report["rows"]
    # A start past the episodes' frames is refused by name.
    bad = subprocess.run(cmd[:-2] + ["--starts", "2"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert bad.returncode != 0 and "--starts 2" in bad.stderr
    # So are a malformed --starts and a folder that is no checkpoint, before anything is simulated.
    bad = subprocess.run(cmd[:-2] + ["--starts", "one"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert bad.returncode != 0 and "comma-separated frame numbers" in bad.stderr
    bad = subprocess.run([cmd[0], cmd[1], str(tmp_path), *cmd[3:]], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert bad.returncode != 0 and "not a checkpoint directory" in bad.stderr
