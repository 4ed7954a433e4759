"""Episode goals and baselines of ``wmvae bench``: start and goal from a held-out data set,
the planner-free baselines, result keys per goal mode, and the errors for bad goal options.

The benchmark runs against a fake planner (fixed pushes), so no server is needed.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from dataclasses import asdict, replace
from pathlib import Path

import h5py
import numpy as np
import pytest

from client import HealthStatus, ModelInfo, PlannerClient, Timings
from sim_runner.bench import BenchConfig, run_bench
from sim_runner.collect import CollectConfig, collect
from sim_runner.baselines import NO_ACTION, RANDOM_POLICY, RECORDED_ACTIONS, BaselineSpec, run_baseline
from sim_runner.episode import make_scene, start_and_goal
from sim_runner.episode_spec import EpisodeSpec, GoalSource, PlannerSettings
from wmvae.cli import main
from wmvae.data import open_dataset

pytestmark = pytest.mark.integration

# A small heap, short settling and 48 px keep every episode well under a second.
PARAMS = {"num_particles": 120, "grid_side": 11, "settle_steps": 30}
SCENE_KWARGS = tuple(sorted({**PARAMS, "image_size": 48}.items()))
SETTINGS = PlannerSettings(horizon=2, samples=8, topk=2, iterations=1, actions_per_plan=1, budget=1)
FRAMESKIP = 2  # the fake model's: the random baseline must execute budget x 2 environment actions


@pytest.fixture(scope="module")
def heldout(tmp_path_factory) -> Path:
    """2 held-out granular episodes x 3 frames (seed 13: every first push touches the heap)."""
    out = tmp_path_factory.mktemp("heldout") / "heldout.h5"
    cfg = CollectConfig(scene="granular", episodes=2, frames=3, out=str(out), seed=13, workers=1, image_size=48, scene_params=PARAMS)
    assert collect(cfg, progress=False) == out
    return out


@pytest.fixture(scope="module")
def heldout_rope(tmp_path_factory) -> Path:
    """2 held-out rope episodes x 3 frames.

    Collection executes the float32 actions it stores, so replaying them is exact: the
    oracle must land on the recorded frame.
    """
    out = tmp_path_factory.mktemp("heldout_rope") / "rope.h5"
    cfg = CollectConfig(scene="rope", episodes=2, frames=3, out=str(out), seed=14, workers=1, image_size=48, scene_params={"settle_steps": 40})
    assert collect(cfg, progress=False) == out
    return out


def source(path: Path, steps: int) -> GoalSource:
    with open_dataset(path) as ds:
        return GoalSource("episode", str(path), ds.content_sha256(), steps)


class FakePlanner(PlannerClient):
    """A served granular model with frameskip 2 whose every plan is a push through the heap."""

    def __init__(self, training_data_sha256: str = "") -> None:
        super().__init__("fake://bench")
        self.plans = 0
        self.training_data_sha256 = training_data_sha256

    def _send(self, operation, fields, timeout_s):
        assert operation == "plan", "figures are off: only plans are asked"
        self.plans += 1
        step = np.tile(np.array([-0.25, 0.0, 0.05, 0.0], np.float32), FRAMESKIP)
        actions = np.tile(step, (fields["horizon"], 1))
        answer = {"actions": actions, "total_cost": 1.0, "goal_cost": 1.0, "novelty": np.zeros(fields["horizon"], np.float32), "iterations": 1}
        return answer, Timings(round_trip_s=0.01, server_total_s=0.01)

    def models(self, **kw):
        return [ModelInfo(name="granular", scene="granular", training_data_sha256=self.training_data_sha256, extra={"frameskip": FRAMESKIP})]

    def health(self, **kw):
        return HealthStatus(live=True, ready=True)

    def close(self) -> None:
        pass


def bench_config(out: Path, **kw) -> BenchConfig:
    base = dict(server="fake://bench", out=out, scenes=("granular",), weights=(0.0, 0.5), episodes=2, seed=0,
                settings=SETTINGS, scene_kwargs=(), figures=False)
    base.update(kw)
    return BenchConfig(**base)


def records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]


# ---------------------------------------------------------------- start and goal
def test_episode_goal_starts_at_frame_0_and_aims_at_frame_k(heldout):
    goal = source(heldout, 2)
    with open_dataset(heldout) as ds:
        for e in range(2):
            spec = EpisodeSpec("granular", 0.25, e, seed=0, settings=SETTINGS, goal=goal)
            with make_scene(spec) as scene:
                start = start_and_goal(spec, scene)
            assert start.reset_seed == int(ds.seeds[e]) and start.goal_seed is None
            np.testing.assert_array_equal(start.particles, ds.particles[e, 0])
            np.testing.assert_array_equal(start.observation, ds.frame(e, 0))
            np.testing.assert_array_equal(start.goal.image, ds.frame(e, 2))
            np.testing.assert_array_equal(start.goal.particles, ds.particles[e, 2])
            assert start.start_deviation == 0.0


def test_baselines_on_an_episode_goal(heldout):
    spec = EpisodeSpec("granular", 0.25, 1, seed=0, settings=SETTINGS, goal=source(heldout, 2))
    still = run_baseline(BaselineSpec.for_episode(spec, NO_ACTION, 4))
    assert still.final_cd == still.initial_cd > 0 and still.cd_ratio == 1.0 and still.actions == []

    random = BaselineSpec.for_episode(spec, RANDOM_POLICY, 4)
    a = run_baseline(random)
    b = run_baseline(BaselineSpec.for_episode(EpisodeSpec("granular", 0.0, 1, 0, goal=spec.goal), RANDOM_POLICY, 4))
    assert a.initial_cd == still.initial_cd and len(a.actions) == 4 and len(a.cd_per_step) == 4
    assert a.spec.key == b.spec.key and a.actions == b.actions  # independent of w
    assert a.to_dict()["cd_ratio"] == pytest.approx(a.final_cd / a.initial_cd)


@pytest.mark.parametrize("steps", [1, 2])
def test_recorded_actions_replay_to_the_goal(heldout_rope, steps):
    with open_dataset(heldout_rope) as ds:
        recorded = ds.actions[:, :steps]
    for e in range(2):
        spec = EpisodeSpec("rope", 0.0, e, seed=0, settings=SETTINGS, goal=source(heldout_rope, steps))
        oracle = run_baseline(BaselineSpec.for_episode(spec, RECORDED_ACTIONS, 4))
        np.testing.assert_array_equal(np.asarray(oracle.actions, np.float32), recorded[e])
        assert oracle.initial_cd > 0.004  # the rope moved: the goal is not the start
        assert oracle.final_cd < 1e-5, f"episode {e}, K={steps}: oracle CD {oracle.final_cd * 1000:.4f} mm"


def test_result_keys_differ_between_goal_modes(heldout):
    teleport = EpisodeSpec("granular", 0.25, 0, seed=0, settings=SETTINGS)
    # Teleport keys are what they were before goal modes existed (old results files resume).
    # So do CEM keys since the planner and the horizon mode became selectable: the settings as they were then.
    legacy_settings = {k: v for k, v in asdict(SETTINGS).items() if k not in ("planner", "planner_options", "shrink_horizon", "novelty_scale", "elite_memory")}
    legacy = {"scene": "granular", "w": 0.25, "episode": 0, "seed": 0, "settings": legacy_settings, "scene_kwargs": [], "model": "granular"}
    digest = hashlib.sha256(json.dumps(legacy, sort_keys=True).encode()).hexdigest()[:16]
    assert teleport.key == f"granular-w0.25-e0-s0-{digest}"
    icem = replace(SETTINGS, planner="icem")
    icem_beta = replace(SETTINGS, planner="icem", planner_options=(("noise_beta", 1.0),))
    calibrated = replace(SETTINGS, novelty_scale="calibrated")
    planner_keys = {EpisodeSpec("granular", 0.25, 0, seed=0, settings=s).key for s in (SETTINGS, icem, icem_beta, calibrated)}
    assert len(planner_keys) == 4

    g2, g1 = source(heldout, 2), source(heldout, 1)
    keys = {teleport.key}
    for goal in (g2, g1, GoalSource("episode", g2.data, "0" * 64, 2)):
        keys.add(EpisodeSpec("granular", 0.25, 0, seed=0, settings=SETTINGS, goal=goal).key)
    assert len(keys) == 4  # mode, K and data content each change the key
    # ... the path does not: the content hash names the data.
    moved = GoalSource("episode", "elsewhere/heldout.h5", g2.data_sha256, 2)
    assert EpisodeSpec("granular", 0.25, 0, 0, SETTINGS, goal=moved).key == EpisodeSpec("granular", 0.25, 0, 0, SETTINGS, goal=g2).key

    baseline_keys = {BaselineSpec.for_episode(EpisodeSpec("granular", w, 0, 0, SETTINGS, goal=g), m, 2).key
                     for w in (0.0, 0.5) for g in (GoalSource(), g2) for m in (NO_ACTION, RANDOM_POLICY)}
    assert len(baseline_keys) == 4  # per mode and method, not per w
    with pytest.raises(ValueError, match="needs episode goals"):
        BaselineSpec.for_episode(teleport, RECORDED_ACTIONS, 2)


# ---------------------------------------------------------------- the benchmark
def test_bench_with_episode_goals_and_baselines(heldout, tmp_path):
    out = tmp_path / "bench"
    cfg = bench_config(out, goals="episode", goal_data=(heldout,), goal_steps=2)
    report = run_bench(cfg, planner=FakePlanner())
    assert (report.ran, report.failed, report.baselines_ran, report.baselines_failed) == (4, 0, 6, 0)
    rows = records(out)
    mpc = [r for r in rows if r["kind"] == "mpc"]
    base = {(r["method"], r["episode"]): r for r in rows if r["kind"] == "baseline"}
    assert len(mpc) == 4 and len(base) == 6
    assert all(r["goal"]["mode"] == "episode" and r["goal"]["steps"] == 2 and r["cd_ratio"] is not None for r in rows)
    for r in mpc:  # the MPC arms start where the baselines start
        assert r["initial_cd"] == pytest.approx(base[(NO_ACTION, r["episode"])]["final_cd"])
        assert r["goal_seed"] is None and len(r["actions"]) == SETTINGS.budget * FRAMESKIP
    assert all(len(base[(RANDOM_POLICY, e)]["actions"]) == SETTINGS.budget * FRAMESKIP for e in range(2))
    assert all(len(base[(RECORDED_ACTIONS, e)]["actions"]) == 2 for e in range(2))

    table = (out / "table.md").read_text()
    for label in ("start (no action)", "random policy (baseline)", "recorded actions (oracle)", "final/start", "held-out episodes",
                  "Novelty L_r: granular: the VAE's reconstruction error (eq. 3)."):
        assert label in table
    # Every row of both tables has a ratio (a number) next to its CD.
    assert table.count("recorded actions (oracle)") == 2 and "1.00 (1.00–1.00)" in table
    summary = json.loads((out / "summary.json").read_text())
    assert summary["goals"]["mode"] == "episode" and summary["goals"]["sources"]["granular"]["data_sha256"]
    assert [(b["method"], b["n"]) for b in summary["baselines"]] == [(NO_ACTION, 2), (RANDOM_POLICY, 2), (RECORDED_ACTIONS, 2)]
    assert summary["baselines"][0]["ratio_mean"] == pytest.approx(1.0)
    assert all(c["n"] == 2 and c["ratio_n"] == 2 for c in summary["cells"])

    # A rerun resumes everything; teleported goals in the same folder are other episodes.
    again = run_bench(cfg, planner=FakePlanner())
    assert (again.ran, again.skipped, again.baselines_ran, again.baselines_skipped) == (0, 4, 0, 6)
    teleport = run_bench(bench_config(out, scene_kwargs=SCENE_KWARGS, episodes=1), planner=FakePlanner())
    assert (teleport.ran, teleport.skipped, teleport.baselines_ran) == (2, 0, 2)
    table = (out / "table.md").read_text()
    assert "random policy (baseline)" in table and "recorded actions" not in table and "teleported" in table


def test_goals_from_the_models_training_data_are_not_called_held_out(heldout, tmp_path, caplog):
    cfg = bench_config(tmp_path / "bench", goals="episode", goal_data=(heldout,), goal_steps=2, weights=(0.0,), baselines=False)
    trained_on = cfg.goal_sources()["granular"].data_sha256
    with caplog.at_level(logging.WARNING, logger="sim_runner.bench"):
        run_bench(cfg, planner=FakePlanner(training_data_sha256=trained_on))
    assert "is the data set the served model was trained on" in caplog.text
    table = (tmp_path / "bench" / "table.md").read_text()
    assert "TRAINING data for granular (not held out)" in table and "held-out episodes" not in table
    summary = json.loads((tmp_path / "bench" / "summary.json").read_text())
    assert summary["goals"]["sources"]["granular"]["training_data"] is True
    assert summary["models"]["granular"]["training_data_sha256"] == trained_on


def test_no_baselines_flag(tmp_path):
    out = tmp_path / "bench"
    report = run_bench(bench_config(out, scene_kwargs=SCENE_KWARGS, episodes=1, weights=(0.0,), baselines=False), planner=FakePlanner())
    assert report.ran == 1 and report.baselines_ran == 0 and report.baselines == []
    assert [r["kind"] for r in records(out)] == ["mpc"]
    assert "(baseline)" not in (out / "table.md").read_text()


# ---------------------------------------------------------------- bad input
def test_start_that_does_not_match_its_recording_is_a_clear_error(heldout, tmp_path):
    bad = tmp_path / "reseeded.h5"
    shutil.copy(heldout, bad)
    with h5py.File(bad, "r+") as f:
        seeds = f.attrs["seeds"].copy()
        seeds[1] += 1
        f.attrs["seeds"] = seeds
    spec = EpisodeSpec("granular", 0.0, 1, seed=0, settings=SETTINGS, goal=source(bad, 2))
    with make_scene(spec) as scene, pytest.raises(ValueError, match=r"reseeded\.h5, episode 1: .*does not reproduce the recorded frame 0"):
        start_and_goal(spec, scene)
    planner = FakePlanner()
    with pytest.raises(ValueError, match="episode 1"):
        run_bench(bench_config(tmp_path / "bench", goals="episode", goal_data=(bad,), goal_steps=2), planner=planner)
    assert planner.plans == 0  # refused before any planning


def test_goals_equal_to_their_start_are_flagged(heldout, tmp_path):
    from sim_runner.goals import unmoved_episodes

    still = tmp_path / "still.h5"
    shutil.copy(heldout, still)
    with h5py.File(still, "r+") as f:
        f["particles"][1, 2] = f["particles"][1, 0]  # as if episode 1's pushes had missed the heap
    with open_dataset(heldout) as ds, open_dataset(still) as ds_still:
        assert unmoved_episodes(ds, 2, 2) == [] and unmoved_episodes(ds_still, 2, 2) == [1]


@pytest.mark.parametrize(
    "args, message",
    [
        (["--goals", "episode"], "--goals episode needs --goal-data"),
        (["--goals", "episode", "--goal-data", "{data}", "--scenes", "rope"], "holds 'granular' episodes, but --scenes is rope"),
        (["--goals", "episode", "--goal-data", "{data}", "--scenes", "granular,rope"], "--scenes includes rope, but no --goal-data file"),
        (["--goals", "episode", "--goal-data", "{data}", "--goal-steps", "0"], "--goal-steps must be >= 1, got 0"),
        (["--goals", "episode", "--goal-data", "{data}", "--goal-steps", "3"], "--goal-steps 3 is out of range for {data}: its episodes have 3 frames, so K must be in [1, 2]"),
        (["--goals", "episode", "--goal-data", "{data}", "--episodes", "3"], "--episodes 3 exceeds the 2 episodes in {data}"),
        (["--goals", "episode", "--goal-data", "{data}", "--image-size", "56"], "image_size=56"),
        (["--goals", "episode", "--goal-data", "{missing}"], "does not exist"),
        (["--goal-data", "{data}"], "is only read with --goals episode"),
        (["--planner", "gd", "--samples", "8", "--planner-option", "seed_samples=4"],
         "--planner gd --planner-option: options.seed_samples must be 0 or at least samples = 8"),
    ],
)
def test_bad_goal_options_are_clear_errors(heldout, tmp_path, capsys, args, message):
    fill = {"data": str(heldout), "missing": str(tmp_path / "nope.h5")}
    argv = ["bench", "--server", "http://127.0.0.1:9", "--scenes", "granular", "--episodes", "2", "--goal-steps", "2",
            "--out", str(tmp_path / "b"), "--retries", "1", *[a.format(**fill) for a in args]]
    # argparse keeps the last --scenes / --episodes / --goal-steps: the case's own win.
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message.format(**fill) in err and "Traceback" not in err
    assert not (tmp_path / "b" / "results.jsonl").exists()


def test_verdict_says_plainly_whether_mpc_beats_doing_nothing():
    from sim_runner.bench import BenchReport, verdict_lines
    from sim_runner.tables import baseline_stats, cell_stats

    initial = [0.010, 0.012, 0.014, 0.016]
    good = cell_stats("granular", 0.0, [0.004, 0.005, 0.006, 0.007], initial)
    bad = cell_stats("granular", 0.25, [0.011, 0.013, 0.015, 0.017], initial)
    rand = baseline_stats(RANDOM_POLICY, "granular", [0.02, 0.022, 0.024, 0.026], initial)
    report = BenchReport(Path("."), [good, bad], 8, 0, 0, 1.0, {}, {}, baselines=[rand])
    first, second = verdict_lines(report)
    assert "w=0:" in first and "beats doing nothing and the random policy" in first
    assert "w=0.25:" in second and "does NOT beat doing nothing" in second


def test_every_planner_says_whether_its_plans_answer_elites_for_the_next_mpc_step():
    from wmvae.planning import PLANNERS

    kept = {name: PlannerSettings(samples=8, topk=4, planner=name).keeps_elites for name in PLANNERS}
    assert kept == {"cem": False, "icem": True, "mppi": False, "gd": False, "lm": False}
    assert PlannerSettings(samples=8, topk=4, planner="gd", planner_options=(("keep_elites", 0.5),)).keeps_elites
