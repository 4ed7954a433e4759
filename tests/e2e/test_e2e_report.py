"""``wmvae report``: a benchmark and its model on one offline page, checked in headless Chromium."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from wmvae.cli import main

pytestmark = pytest.mark.e2e

TINY = ["--horizon", "2", "--samples", "8", "--topk", "2", "--iterations", "1", "--actions-per-plan", "1", "--budget", "1"]
SCENE = ["--image-size", "56"] + [a for kv in ("lift_speed=1.0", "push_speed=1.0", "settle_steps=40") for a in ("--scene-param", kv)]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def page(live_server, tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    bench = root / "bench"
    args = ["bench", "--server", live_server["http"], "--scenes", "granular", "--weights", "0,0.25", "--episodes", "2",
            "--seed", "1", "--out", str(bench), "--video", *TINY, *SCENE]
    assert main(args) == 0
    assert main(["report", str(bench), "--eval", live_server["checkpoint"], "--out", str(root / "page")]) == 0
    return bench, root / "page"


def test_the_page_holds_tables_paired_statistics_plots_and_episodes(page):
    bench, out = page
    text = (out / "index.html").read_text()
    assert "RANDOM-INIT" in text and "Table III" in text and "<table>" in text
    assert "w = 0.25 - w = 0" in text and "MPC w = 0 - no action" in text and "Wilcoxon" in text
    assets = sorted(p.name for p in (out / "assets").iterdir())
    assert sum(a.endswith(".webm") for a in assets) == 4 and sum("episode" in a and a.endswith(".png") for a in assets) == 4
    assert any(a.startswith("plot_cd_vs_w") for a in assets)
    assert "http://" not in text and "https://" not in text  # nothing from the network
    for src in __import__("re").findall(r'src="([^"]+)"', text):
        assert (out / src).is_file(), src


def test_paired_statistics_pair_by_episode():
    from sim_runner.report_page import paired_statistics

    rows = [
        {"kind": "mpc", "scene": "s", "novelty_weight": w, "episode": e, "final_cd": f, "initial_cd": 1.0}
        for (w, e, f) in [(0.0, 0, 0.9), (0.0, 1, 0.8), (0.0, 2, 1.0), (0.5, 0, 0.7), (0.5, 1, 0.7), (0.5, 2, 0.6)]
    ] + [{"kind": "baseline", "method": "no action", "scene": "s", "episode": e, "final_cd": 1.0, "initial_cd": 1.0} for e in range(3)]
    stats = {r["comparison"]: r for r in paired_statistics(rows)}
    diff = stats["w = 0.5 - w = 0"]
    assert diff["n"] == 3 and diff["mean_difference"] == pytest.approx((-0.2 - 0.1 - 0.4) / 3)
    assert diff["ci_low"] < diff["mean_difference"] < diff["ci_high"] and 0 < diff["wilcoxon_p"] <= 1
    assert stats["MPC w = 0 - no action"]["mean_difference"] == pytest.approx(-0.1)


def test_bad_directories_are_clear_errors(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert "not a benchmark directory" in capsys.readouterr().err


@pytest.mark.browser
@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium: see docs/benchmarks.md section 9")
def test_every_image_loads_in_headless_chromium(page, tmp_path):
    _, out = page
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}",
           "--virtual-time-budget=5000", "--enable-logging=stderr", "--v=0"]
    url = (out / "index.html").as_uri()
    dom = subprocess.run([*cmd, "--dump-dom", url], capture_output=True, text=True, timeout=120)
    assert 'data-images-ok="yes"' in dom.stdout and 'data-videos="4"' in dom.stdout, dom.stdout[-2000:]
    assert "Uncaught" not in dom.stderr and "CONSOLE" not in dom.stderr.replace("CONSOLE(0)", ""), dom.stderr[-2000:]
    shot = tmp_path / "page.png"
    subprocess.run([*cmd, "--window-size=1280,2400", f"--screenshot={shot}", url], capture_output=True, timeout=120)
    assert shot.stat().st_size > 10_000
