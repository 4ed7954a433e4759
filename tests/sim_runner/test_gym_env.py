"""The scenes as gymnasium environments: registered ids, spaces, gymnasium's own checker,
goals given or sampled, the reward, and a recorded episode driven through the API."""

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

import sim_runner.gym_env  # noqa: E402,F401  (registers the ids)
from gymnasium.utils.env_checker import check_env  # noqa: E402

from sim_runner.collect import CollectConfig, collect  # noqa: E402
from sim_runner.goals import goal_from_episode  # noqa: E402
from sim_runner.gym_env import ENV_IDS, SceneEnv  # noqa: E402
from wmvae.data import open_dataset  # noqa: E402

pytestmark = pytest.mark.integration

SMALL = {"num_particles": 120, "grid_side": 11, "settle_steps": 30, "image_size": 48}


def test_three_ids_are_registered():
    assert set(ENV_IDS.values()) <= set(gymnasium.registry)
    assert gymnasium.registry["wmvae/Granular-v0"].max_episode_steps == 20


@pytest.mark.parametrize("scene, params", [("granular", SMALL), ("rope", {"image_size": 48}), ("cloth", {"image_size": 32, "settle_steps": 40, "grid": 8})])
def test_gymnasiums_checker_passes(scene, params):
    env = SceneEnv(scene, render_mode="rgb_array", **params)
    try:
        check_env(env, skip_render_check=False)
    finally:
        env.close()


def test_made_by_id_with_scene_options():
    env = gymnasium.make("wmvae/Cloth-v0", image_size=32, settle_steps=40, grid=8)
    try:
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs) and info["cd"] >= 0
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs) and reward == pytest.approx(-info["cd"])
    finally:
        env.close()


def test_reward_is_minus_the_chamfer_distance_to_a_given_goal():
    env = gymnasium.make("wmvae/Granular-v0", max_episode_steps=2, **SMALL)
    try:
        obs, info = env.reset(seed=3)
        here = {"image": obs["image"], "particles": obs["particles"]}
        obs, info = env.reset(seed=3, options={"goal": here})
        assert info["cd"] == 0.0
        np.testing.assert_array_equal(info["goal_image"], here["image"])
        obs, reward, terminated, truncated, info = env.step(np.array([0.3, 0.3, -0.3, -0.3], dtype=np.float32))
        assert reward == -info["cd"] and info["cd"] > 0 and not terminated and not truncated
        obs, reward, terminated, truncated, info = env.step(np.array([9.0, 0.0, 0.0, 0.0]))  # outside: clipped
        assert info["clipped"] and truncated  # the time limit of 2 steps
        with pytest.raises(ValueError, match="goal particles must have shape"):
            env.reset(options={"goal": {"image": here["image"], "particles": np.zeros((3, 3))}})
        with pytest.raises(ValueError, match="unknown reset options"):
            env.reset(options={"goals": here})
    finally:
        env.close()


def test_a_recorded_episode_replays_through_the_api(tmp_path):
    out = tmp_path / "ep.h5"
    params = {k: v for k, v in SMALL.items() if k != "image_size"}
    collect(CollectConfig(scene="granular", episodes=1, frames=3, out=str(out), seed=13, image_size=48, scene_params=params), progress=False)
    with open_dataset(out) as ds:
        goal = goal_from_episode(ds, 0, 2)
        env = SceneEnv("granular", **SMALL)
        try:
            obs, info = env.reset(seed=int(ds.seeds[0]), options={"goal": goal})
            np.testing.assert_array_equal(obs["image"], ds.frame(0, 0))
            for action in ds.actions[0]:
                obs, reward, *_ , info = env.step(action)
            assert info["cd"] == 0.0  # the recorded pushes reach the recorded frame exactly
        finally:
            env.close()
