"""benchmarks/compare_benches.py pairs two bench runs episode by episode and refuses other episodes."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit
ROOT = Path(__file__).resolve().parents[2]


def _bench(folder: Path, finals: list[float], start: float = 0.02) -> Path:
    folder.mkdir()
    rows = [{"kind": "mpc", "scene": "granular", "novelty_weight": 0.0, "episode": e, "initial_cd": start, "final_cd": f}
            for e, f in enumerate(finals)]
    rows.append({"kind": "baseline", "method": "no action", "scene": "granular", "episode": 0, "initial_cd": start, "final_cd": start})
    (folder / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return folder


def _run(a: Path, b: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "benchmarks" / "compare_benches.py"), str(a), str(b)], capture_output=True, text=True)


def test_paired_difference_of_two_runs(tmp_path):
    a = _bench(tmp_path / "a", [0.02, 0.02, 0.02, 0.02])
    b = _bench(tmp_path / "b", [0.01, 0.01, 0.012, 0.014])
    out = _run(a, b)
    assert out.returncode == 0, out.stderr
    row = next(line for line in out.stdout.splitlines() if line.startswith("| granular"))
    # Ratios 1.0 against 0.5, 0.5, 0.6, 0.7: B - A = -0.425 on average, all 4 nearer.
    assert "| 4 |" in row and "-0.425" in row and "4 of 4" in row


def test_other_episodes_are_refused(tmp_path):
    a = _bench(tmp_path / "a", [0.02, 0.02])
    b = _bench(tmp_path / "b", [0.01, 0.01], start=0.03)
    out = _run(a, b)
    assert out.returncode == 1 and "not the same episodes" in out.stderr
    assert _run(a, tmp_path / "missing").returncode != 0


def test_weights_pair_one_w_of_a_with_another_w_of_b(tmp_path):
    a = _bench(tmp_path / "a", [0.02, 0.02, 0.02, 0.02])
    rows = [{"kind": "mpc", "scene": "granular", "novelty_weight": 0.5, "episode": e, "initial_cd": 0.02, "final_cd": f}
            for e, f in enumerate([0.01, 0.01, 0.012, 0.014])]
    with (a / "results.jsonl").open("a") as f:
        f.write("".join(json.dumps(r) + "\n" for r in rows))
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "compare_benches.py"), str(a), str(a), "--weights", "0:0.5"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "A at w = 0, B at w = 0.5" in out.stdout
    row = next(line for line in out.stdout.splitlines() if line.startswith("| granular"))
    assert "| 4 |" in row and "-0.425" in row and "4 of 4" in row
    bad = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "compare_benches.py"), str(a), str(a), "--weights", "0"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "--weights must be WA:WB" in bad.stderr
