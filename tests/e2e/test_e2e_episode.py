"""One short MPC episode end to end: PyBullet Granular scene, client, live server, tiny model."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import client
from client import PlannerClient, Timings
from sim_runner.episode import run_episode
from sim_runner.episode_spec import EpisodeSpec, PlannerSettings

pytestmark = pytest.mark.e2e

SETTINGS = PlannerSettings(horizon=3, samples=8, topk=2, iterations=1, actions_per_plan=1, budget=2)


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_mpc_episode_against_a_live_server(live_server, fast_scene, tmp_path: Path, transport: str):
    # HTTP: two plans (the second warm-started); gRPC: one.
    settings = SETTINGS if transport == "http" else PlannerSettings(horizon=3, samples=8, topk=2, iterations=1, budget=1)
    spec = EpisodeSpec("granular", 0.25, 0, seed=3, settings=settings, scene_kwargs=fast_scene)
    with client.connect(live_server[transport]) as planner:
        label = planner.model_for("granular").encoder_label
        result = run_episode(planner, spec, out_dir=tmp_path, figures=True, gif=transport == "http", encoder_label=label)

    k = settings.budget
    assert len(result.plans) == k and len(result.cd_per_step) == k and len(result.actions) == k
    assert result.final_cd == result.cd_per_step[-1] > 0 and result.initial_cd > 0
    assert len(result.predicted_novelty) == k and all(np.isfinite(result.predicted_novelty))
    assert result.plans[-1].step == k - 1 and len(result.plans[0].actions) == 3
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


class RecordingPlanner(PlannerClient):
    """Answers plan() with a fixed trajectory and records what it was asked (no server)."""

    def __init__(self) -> None:
        super().__init__("fake://recording")
        self.calls: list[dict] = []

    def _send(self, operation, fields, timeout_s):
        assert operation == "plan", "figures are off: only plans are asked"
        warm, elites = fields.get("warm_start"), fields.get("warm_elites")
        self.calls.append(SimpleNamespace(
            horizon=fields.get("horizon"), novelty_weight=fields.get("novelty_weight"), novelty_scale=fields.get("novelty_scale"),
            warm_start=None if warm is None else warm.array, warm_elites=None if elites is None else elites.array,
        ))
        horizon = fields["horizon"]
        actions = np.linspace(-0.1, 0.1, horizon * 4, dtype=np.float32).reshape(horizon, 4) + 0.01 * len(self.calls)
        answer = {"actions": actions, "total_cost": 1.0, "goal_cost": 0.5, "novelty": np.full(horizon, 0.2, np.float32), "iterations": 1}
        if fields.get("planner") == "icem":  # as the server: icem answers the elites it kept
            answer["elites"] = np.stack([actions, -actions]) + 0.001 * len(self.calls)
        return answer, Timings(round_trip_s=0.02, server_total_s=0.015)

    def models(self, **kw):
        return []

    def health(self, **kw):
        raise NotImplementedError

    def close(self) -> None:
        pass


def test_each_plan_is_warm_started_from_the_previous_plans_remainder(fast_scene):
    planner = RecordingPlanner()
    settings = PlannerSettings(horizon=4, samples=8, topk=2, iterations=1, actions_per_plan=2, budget=3)
    result = run_episode(planner, EpisodeSpec("granular", 0.5, 1, seed=0, settings=settings, scene_kwargs=fast_scene), figures=False)
    assert [c.warm_start is None for c in planner.calls] == [True, False]
    np.testing.assert_allclose(planner.calls[1].warm_start, np.asarray(result.plans[0].actions, np.float32)[2:])
    assert [p.executed for p in result.plans] == [2, 1] and len(result.actions) == 3
    assert all(c.novelty_weight == 0.5 and c.horizon == 4 for c in planner.calls)
    assert result.timings.transport_s == pytest.approx(2 * 0.005)


def test_a_shrinking_horizon_plans_only_as_far_as_the_budget_left(fast_scene):
    planner = RecordingPlanner()
    settings = PlannerSettings(horizon=3, samples=8, topk=2, iterations=1, actions_per_plan=1, budget=3, shrink_horizon=True)
    result = run_episode(planner, EpisodeSpec("granular", 0.0, 1, seed=0, settings=settings, scene_kwargs=fast_scene), figures=False)
    assert [c.horizon for c in planner.calls] == [3, 2, 1]
    # Each warm start is the previous plan's remainder, cut to the new horizon.
    assert planner.calls[0].warm_start is None
    for i in (1, 2):
        np.testing.assert_allclose(planner.calls[i].warm_start, np.asarray(result.plans[i - 1].actions, np.float32)[1:][: 3 - i])
    assert len(result.actions) == 3
    # The fixed horizon (DINO-WM) keys as it did before the option existed; the shrinking one apart.
    fixed = PlannerSettings(horizon=3, samples=8, topk=2, iterations=1, actions_per_plan=1, budget=3)
    assert "shrink_horizon" not in fixed.key_payload and settings.key_payload["shrink_horizon"] is True
    assert "shrinking" in settings.describe() and "shrinking" not in fixed.describe()
    assert all(c.novelty_scale is None for c in planner.calls)  # raw, the server's default, is not sent


def test_a_calibrated_novelty_scale_is_asked_of_every_plan(fast_scene):
    planner = RecordingPlanner()
    settings = PlannerSettings(horizon=2, samples=8, topk=2, iterations=1, actions_per_plan=1, budget=2, novelty_scale="calibrated")
    run_episode(planner, EpisodeSpec("granular", 0.5, 1, seed=0, settings=settings, scene_kwargs=fast_scene), figures=False)
    assert [c.novelty_scale for c in planner.calls] == ["calibrated", "calibrated"]
    assert "w calibrated" in settings.describe()


@pytest.mark.parametrize("memory", [True, False])
def test_icem_elites_are_sent_back_past_the_executed_actions(fast_scene, memory):
    planner = RecordingPlanner()
    settings = PlannerSettings(horizon=3, samples=8, topk=4, iterations=1, actions_per_plan=1, budget=3, planner="icem",
                               elite_memory=memory)
    run_episode(planner, EpisodeSpec("granular", 0.0, 1, seed=0, settings=settings, scene_kwargs=fast_scene), figures=False)
    assert planner.calls[0].warm_elites is None
    if memory:
        for i in (1, 2):
            previous = planner.calls[i - 1].horizon
            actions = np.linspace(-0.1, 0.1, previous * 4, dtype=np.float32).reshape(previous, 4) + 0.01 * i
            expected = np.stack([actions, -actions]) + 0.001 * i
            np.testing.assert_allclose(planner.calls[i].warm_elites, expected[:, 1:])
        assert settings.key_payload["elite_memory"] is True and "elites kept" in settings.describe()
    else:
        assert all(c.warm_elites is None for c in planner.calls)
        assert "elite_memory" not in settings.key_payload  # keyed as before the memory existed
    # Planners that keep no elites key as before too.
    assert "elite_memory" not in PlannerSettings(planner="gd", topk=1).key_payload
    assert PlannerSettings(planner="gd", samples=4, topk=4, planner_options=(("keep_elites", 1.0),)).key_payload["elite_memory"]
    assert "elite_memory" not in PlannerSettings(planner="icem", planner_options=(("keep_elites", 0.0),)).key_payload
