"""``wmvae bench`` end to end on a tiny configuration, its resumption and its errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from wmvae.cli import main

pytestmark = pytest.mark.e2e

TINY = ["--horizon", "2", "--samples", "8", "--topk", "2", "--iterations", "1", "--actions-per-plan", "1", "--budget", "1"]
# As the e2e conftest's FAST_SCENE: small images, short settling.
SCENE = ["--image-size", "56"] + [a for kv in ("lift_speed=1.0", "push_speed=1.0", "settle_steps=40") for a in ("--scene-param", kv)]


def test_bench_writes_table_jsonl_and_plot_and_resumes(live_server, tmp_path: Path, capsys):
    out = tmp_path / "bench"
    args = ["bench", "--server", live_server["grpc"], "--scenes", "granular", "--weights", "0,0.25", "--episodes", "1",
            "--seed", "1", "--out", str(out), "--clients", "2", "--no-figures", *TINY, *SCENE]
    assert main(args) == 0
    kinds = [json.loads(line)["kind"] for line in (out / "results.jsonl").read_text().splitlines()]
    assert sorted(kinds) == ["baseline", "baseline", "mpc", "mpc"]  # no action and random policy, once per episode
    table = (out / "table.md").read_text()
    assert "RANDOM-INIT" in table and "Table III" in table and "Table I" in table
    assert "random policy (baseline)" in table and "final/start" in table and "recorded actions" not in table
    assert (out / "cd_vs_w.png").stat().st_size > 5000
    printed = capsys.readouterr().out
    assert "2 episodes run, 0 reused" in printed and "2 baseline episodes run, 0 reused" in printed

    # A rerun finds every episode in results.jsonl; a second episode runs only the new ones.
    assert main(args) == 0
    assert "0 episodes run, 2 reused" in capsys.readouterr().out
    more = [a if a != "1" or args[i - 1] != "--episodes" else "2" for i, a in enumerate(args)]
    assert main(more) == 0
    printed = capsys.readouterr().out
    assert "2 episodes run, 2 reused" in printed and "2 baseline episodes run, 2 reused" in printed
    records = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    records = [r for r in records if r["kind"] == "mpc"]
    assert len(records) == 4 and all(r["cd_ratio"] == pytest.approx(r["final_cd"] / r["initial_cd"]) for r in records)
    # Every weight saw the same start/goal pairs.
    by_episode: dict[int, set] = {}
    for r in records:
        by_episode.setdefault(r["episode"], set()).add((r["reset_seed"], r["goal_seed"], round(r["initial_cd"], 9)))
    assert sorted(by_episode) == [0, 1] and all(len(v) == 1 for v in by_episode.values())
    table = (out / "table.md").read_text()
    assert table.count("**") >= 4  # a bold best per table
    summary = json.loads((out / "summary.json").read_text())
    assert summary["models"]["granular"]["random_init_encoder"] is True
    cell = summary["cells"][0]
    assert cell["n"] == 2 and math.isfinite(cell["ci_low"]) and cell["ci_low"] <= cell["mean"] <= cell["ci_high"]


def test_bench_on_reachable_goals_from_held_out_episodes(live_server, tmp_path: Path, capsys):
    from sim_runner.collect import CollectConfig, collect

    # The held-out data carry the scene config, so the bench takes no scene options here.
    data = tmp_path / "heldout.h5"
    fast = {"lift_speed": 1.0, "push_speed": 1.0, "settle_steps": 40}
    collect(CollectConfig(scene="granular", episodes=2, frames=3, out=str(data), seed=13, image_size=56, scene_params=fast), progress=False)
    out = tmp_path / "bench"
    args = ["bench", "--server", live_server["http"], "--scenes", "granular", "--weights", "0", "--episodes", "1", "--out", str(out),
            "--no-figures", "--goals", "episode", "--goal-data", str(data), "--goal-steps", "2", *TINY]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "1 episodes run, 0 reused" in printed and "3 baseline episodes run, 0 reused" in printed
    assert "recorded actions (oracle)" in printed and "held-out episodes" in printed
    assert main(args + ["--no-baselines"]) == 0
    printed = capsys.readouterr().out
    assert "0 episodes run, 1 reused" in printed and "baseline episodes" not in printed and "(oracle)" not in printed


def test_bench_records_its_episodes_as_a_data_set_that_merges_with_the_collection(live_server, tmp_path: Path, capsys):
    from sim_runner.collect import CollectConfig, collect
    from sim_runner.goals import episode_start, recorded_scene_config
    from sim_runner.scenes import make_scene
    from wmvae.data import open_dataset

    data = tmp_path / "train.h5"
    fast = {"lift_speed": 1.0, "push_speed": 1.0, "settle_steps": 40}
    collect(CollectConfig(scene="granular", episodes=2, frames=3, out=str(data), seed=13, image_size=56, scene_params=fast), progress=False)
    out, recorded = tmp_path / "bench", tmp_path / "onpolicy.h5"
    settings = [a if a != "1" or TINY[i - 1] != "--budget" else "2" for i, a in enumerate(TINY)]
    args = ["bench", "--server", live_server["http"], "--scenes", "granular", "--weights", "0", "--episodes", "2", "--out", str(out),
            "--no-figures", "--no-baselines", "--goals", "episode", "--goal-data", str(data), "--goal-steps", "1", *settings]
    assert main(args + ["--record-data", str(recorded)]) == 0
    records = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    with open_dataset(recorded) as ds, open_dataset(data) as source:
        assert (ds.num_episodes, ds.num_frames, ds.image_shape) == (2, 3, source.image_shape)
        assert ds.params["policy"]["kind"] == "mpc" and ds.params["scene_config"] == source.params["scene_config"]
        assert [int(s) for s in ds.seeds] == [int(s) for s in source.seeds]  # the starts are the collection's
        by_episode = {r["episode"]: r for r in records}
        for e in range(2):
            assert np.allclose(ds.actions[e], by_episode[e]["actions"], atol=1e-6)
            assert ds.frame(e, 0).tobytes() == source.frame(e, 0).tobytes()  # the re-simulated start is the recorded one
        # The stored actions are the ones that ran: replayed in a fresh scene, they reach the
        # recorded last frame exactly (a granular heap amplifies even float rounding).
        scene = make_scene("granular", **recorded_scene_config(ds))
        try:
            for e in range(2):
                episode_start(scene, ds, e)
                for action in ds.actions[e]:
                    info = scene.step(action)[-1]
                np.testing.assert_array_equal(np.asarray(info["particles"], dtype=np.float32), ds.particles[e, -1])
        finally:
            scene.close()
    assert main(["data", "merge", str(data), str(recorded), "--out", str(tmp_path / "merged.h5")]) == 0
    with open_dataset(tmp_path / "merged.h5") as merged:
        assert merged.num_episodes == 4

    # The file is written once: an existing path is refused before any planning.
    capsys.readouterr()
    assert main(args + ["--record-data", str(recorded)]) == 2
    assert f"--record-data {recorded} exists" in capsys.readouterr().err


def test_unreachable_server_is_a_clear_error(tmp_path: Path, capsys):
    from sim_runner.demo import free_port

    url = f"http://127.0.0.1:{free_port()}"
    code = main(["bench", "--server", url, "--scenes", "granular", "--episodes", "1", "--out", str(tmp_path), "--retries", "2", *TINY])
    err = capsys.readouterr().err
    assert code == 2
    assert "unreachable" in err and url in err and "Traceback" not in err


def test_scene_without_a_model_is_a_clear_error(live_server, tmp_path: Path, capsys):
    code = main(["bench", "--server", live_server["http"], "--scenes", "granular,rope", "--episodes", "1", "--out", str(tmp_path), *TINY])
    err = capsys.readouterr().err
    assert code == 2
    assert "no model loaded for scene(s) rope" in err and "loaded: granular" in err
    assert not (tmp_path / "results.jsonl").exists()
