"""One short MPC episode end to end: PyBullet Granular scene, client, live server, tiny model."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import client
from conftest import FAST_SCENE
from sim_runner.episode import EpisodeSpec, PlannerSettings, run_episode

pytestmark = pytest.mark.e2e

SETTINGS = PlannerSettings(horizon=3, samples=8, topk=2, iterations=1, actions_per_plan=1, budget=2)


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_mpc_episode_against_a_live_server(live_server, tmp_path: Path, transport: str):
    spec = EpisodeSpec("granular", 0.25, 0, seed=3, settings=SETTINGS, scene_kwargs=FAST_SCENE)
    with client.connect(live_server[transport]) as planner:
        label = planner.model_for("granular").encoder_label
        result = run_episode(planner, spec, out_dir=tmp_path, figures=True, gif=transport == "http", encoder_label=label)

    assert len(result.plans) == 2 and len(result.cd_per_step) == 2 and len(result.actions) == 2
    assert result.final_cd == result.cd_per_step[-1] > 0 and result.initial_cd > 0
    assert len(result.predicted_novelty) == 2 and all(np.isfinite(result.predicted_novelty))
    # The second plan was warm-started from the first plan's remainder.
    assert result.plans[1].step == 1 and len(result.plans[0].actions) == 3
    t = result.timings
    assert t.planning_s > 0 and t.simulation_s > 0 and t.transport_s >= 0
    assert t.plan_round_trip_s == pytest.approx(t.planning_s + t.transport_s, rel=1e-6, abs=1e-6)
    assert t.wall_s >= t.simulation_s + t.plan_round_trip_s - 1e-6
    record = json.loads((tmp_path / result.files["json"]).read_text())
    assert record["key"] == spec.key and record["final_cd"] == result.final_cd
    assert "RANDOM-INIT" in record["encoder"]
    assert (tmp_path / result.files["png"]).stat().st_size > 1000
    if transport == "http":
        assert (tmp_path / result.files["gif"]).is_file()


def test_same_spec_same_start_and_goal_for_every_weight():
    a = EpisodeSpec("granular", 0.0, 4, seed=1, settings=SETTINGS)
    b = EpisodeSpec("granular", 0.5, 4, seed=1, settings=SETTINGS)
    assert a.seeds == b.seeds and a.key != b.key
    assert EpisodeSpec("granular", 0.0, 5, seed=1).seeds != a.seeds
    assert EpisodeSpec("rope", 0.0, 4, seed=1).seeds != a.seeds
