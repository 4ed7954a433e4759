"""benchmarks/novelty_vs_error.py end to end at a tiny size: each family's pushes executed from held-out states."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.benchmark, pytest.mark.e2e]
ROOT = Path(__file__).resolve().parents[2]


def test_novelty_vs_error_smoke(live_server, tiny_heldout, tmp_path: Path):
    data = tiny_heldout(episodes=3)
    out_json = tmp_path / "novelty.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "novelty_vs_error.py"), live_server["checkpoint"], "--data", str(data),
           "--starts", "0", "--horizon", "2", "--dropout-samples", "2", "--bootstrap", "20", "--workers", "1",
           "--out", str(out_json)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads(out_json.read_text())
    assert report["windows"] == 3 and report["rollouts"] == 12 and report["horizon"] == 2
    assert set(report["families"]) == {"recorded", "miss", "inside", "sweep"}
    recorded = report["families"]["recorded"]
    assert all(e > 0 for e in recorded["error"]) and all(s > 0 for s in recorded["dropout_score"])
    assert "error_auroc_vs_recorded" not in recorded
    for family in ("miss", "inside", "sweep"):
        assert all(0 <= v <= 1 for v in report["families"][family]["error_auroc_vs_recorded"])
    assert set(report["ranking"]) == {"vae", "dropout", "combined"}
    for ranking in report["ranking"].values():
        assert len(ranking["per_step"]) == 2
        assert -1 <= ranking["sum"]["spearman"] <= 1 and math.isfinite(ranking["sum"]["auroc_high_error"])
    # Past the episodes' frames is refused by name.
    bad = subprocess.run(cmd[:-2] + ["--starts", "2"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert bad.returncode != 0 and "run past the 3 frames" in bad.stderr
