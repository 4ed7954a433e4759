"""Data collection: a tiny set with 2 workers, independence from the worker count, resume
after an interruption, refusal of mismatching re-runs, and the command line."""

import subprocess
import sys

import numpy as np
import pytest

from sim_runner.collect import CollectConfig, collect, episode_seed
from sim_runner.goals import goal_from_episode
from sim_runner.policy import random_push
from sim_runner.scenes import make_scene
from wmvae.data import DatasetError, open_dataset

pytestmark = pytest.mark.integration

# A small heap, short settling and 48 px keep each collection to a few seconds.
PARAMS = {"num_particles": 120, "grid_side": 11, "settle_steps": 30}
CLI_PARAMS = [f"--param={k}={v}" for k, v in PARAMS.items()]


def config(out, **kw) -> CollectConfig:
    base = dict(scene="granular", episodes=2, frames=3, out=str(out), seed=3, workers=2, image_size=48, scene_params=PARAMS)
    base.update(kw)
    return CollectConfig(**base)


def cli(*args):
    cmd = [sys.executable, "-m", "sim_runner.collect", "--no-progress", *CLI_PARAMS, *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """2 episodes x 3 frames with 2 workers."""
    out = tmp_path_factory.mktemp("ref") / "ref.h5"
    assert collect(config(out), progress=False) == out
    return out


def test_tiny_collection(reference):
    with open_dataset(reference) as ds:
        assert (ds.scene, ds.num_episodes, ds.num_frames, ds.image_shape, ds.num_particles) == ("granular", 2, 3, (48, 48), 120)
        assert ds.actions.shape == (2, 2, 4) and ds.particles.shape == (2, 3, 120, 3)
        assert ds.episode_images(0).shape == (3, 48, 48, 3)
        np.testing.assert_array_equal(ds.seeds, [episode_seed(3, 0), episode_seed(3, 1)])
        assert np.all(ds.actions >= ds.action_low) and np.all(ds.actions <= ds.action_high)
        assert ds.params["scene_config"]["settle_steps"] == 30 and ds.params["seed"] == 3
        moved = np.linalg.norm(ds.particles[:, -1] - ds.particles[:, 0], axis=-1).max(axis=-1)
        assert np.all(moved > 0.01)  # the policy's pushes touch the heap
        goal = goal_from_episode(ds, 1)
        np.testing.assert_array_equal(goal.particles, ds.particles[1, -1])
        assert goal.image.shape == (48, 48, 3)


def test_episodes_match_a_direct_run(reference):
    """The data of episode i is what the scene produces from its seed: nothing depends on W."""
    from sim_runner.collect import record_episode
    from sim_runner.policy import PolicyConfig

    with make_scene("granular", image_size=48, **PARAMS) as scene, open_dataset(reference) as ds:
        ep = record_episode(scene, 1, int(ds.seeds[1]), 3, PolicyConfig())
        np.testing.assert_array_equal(ep.particles, ds.particles[1])
        np.testing.assert_array_equal(ep.actions, ds.actions[1])
        np.testing.assert_array_equal(ep.images, ds.episode_images(1))


def test_resume_after_interruption(tmp_path, reference):
    out = tmp_path / "d.h5"
    args = ["--scene", "granular", "--episodes", "2", "--frames", "3", "--seed", "3", "--image-size", "48", "--out", str(out)]
    r = cli(*args, "--workers", "1", "--stop-after", "1")
    assert r.returncode == 1, r.stderr
    assert not out.exists() and (tmp_path / "d.h5.partial").exists()
    with pytest.raises(DatasetError, match="interrupted"):
        open_dataset(out)
    # A different command is refused, not mixed in.
    r = cli(*[a if a != "3" else "4" for a in args])  # --frames 4 (and --seed 4)
    assert r.returncode == 2 and "differs in" in r.stderr and "frames" in r.stderr
    r = cli(*args, "--workers", "2")
    assert r.returncode == 0, r.stderr
    assert "1 of 2 episodes already written" in r.stderr
    with open_dataset(out) as ds, open_dataset(reference) as ref:
        assert ds.content_sha256() == ref.content_sha256()  # 1 worker + resume + 2 workers == 2 workers
    r = cli(*args)
    assert r.returncode == 0 and "nothing to do" in r.stderr
    r = cli(*[a if a != "48" else "32" for a in args])
    assert r.returncode == 2 and "already exists with other settings" in r.stderr


def test_diverged_episodes_are_redrawn_and_their_seeds_recorded(tmp_path, capfd):
    """A table of half extent 0.2 m makes some pushes sweep particles off it: with seed 1,
    episode 0 diverges in its first draw and is redrawn once, episode 1 does not diverge."""
    from sim_runner.collect import record_episode
    from sim_runner.policy import PolicyConfig

    small_table = {**PARAMS, "table_half_extent": 0.2}
    out = tmp_path / "d.h5"
    assert collect(config(out, seed=1, scene_params=small_table), progress=False) == out
    err = capfd.readouterr().err
    assert "episode 0: granular" in err and "off the table" in err and "redrawing it" in err
    with open_dataset(out) as ds, make_scene("granular", image_size=48, **small_table) as scene:
        np.testing.assert_array_equal(ds.seeds, [episode_seed(1, 0, attempt=1), episode_seed(1, 1)])
        assert np.abs(ds.particles[..., :2]).max() <= 0.2
        ep = record_episode(scene, 0, int(ds.seeds[0]), 3, PolicyConfig())  # the recorded seed replays the data
        np.testing.assert_array_equal(ep.particles, ds.particles[0])


def test_a_scene_that_always_diverges_stops_the_cli_with_a_clear_error(tmp_path):
    """Half a table (0.1 m) loses particles in every draw: the CLI names the episode and stops."""
    out = tmp_path / "d.h5"
    r = cli("--scene", "granular", "--episodes", "1", "--frames", "3", "--image-size", "48", "--param=table_half_extent=0.1", "--out", str(out))
    assert r.returncode == 1, r.stderr
    assert "episode 0 diverged in 6 draws in a row" in r.stderr and "Traceback" not in r.stderr
    assert not out.exists()


def test_divergence_names_what_left_the_scene():
    from sim_runner.scenes.config import divergence

    ok = np.zeros((4, 3))
    assert divergence(ok, 0.6) is None
    assert "not finite" in divergence(np.where(np.eye(4, 3) > 0, np.nan, 0.0), 0.6)
    assert "off the table" in divergence(ok + [0.7, 0, 0], 0.6)
    assert "fell through" in divergence(ok + [0, 0, -0.5], 0.6)
    assert "flung" in divergence(ok + [0, 0, 2.0], 0.6)


def test_cli_rejects_bad_arguments(tmp_path):
    base = ["--scene", "granular", "--episodes", "1", "--out", str(tmp_path / "x.h5")]
    r = cli(*base, "--frames", "1")
    assert r.returncode == 2 and "--frames must be >= 2" in r.stderr
    r = cli(*base, "--frames", "2", "--param", "no_such_field=1")
    assert r.returncode == 2 and "unknown GranularConfig parameters" in r.stderr
    assert not (tmp_path / "x.h5.partial").exists()


def test_random_push_starts_outside_and_runs_through():
    rng = np.random.default_rng(0)
    with make_scene("granular", image_size=48, **PARAMS) as scene:
        scene.reset(0)
        xy = scene.particles[:, :2]
        contact = scene.config.pusher_radius + scene.config.radius
        for _ in range(20):
            a = random_push(scene.particles, scene.workspace, rng, contact + 0.005)
            assert np.min(np.linalg.norm(xy - a[:2], axis=1)) > contact  # the pusher lands on nothing
            # ... and its path passes through some particle.
            seg = a[2:] - a[:2]
            s = np.clip(((xy - a[:2]) @ seg) / (seg @ seg), 0, 1)
            assert np.min(np.linalg.norm(xy - (a[:2] + s[:, None] * seg), axis=1)) < 0.011


@pytest.mark.slow
def test_cloth_collection_does_not_depend_on_workers(tmp_path):
    """Cloth episodes each get a fresh process, so 1 and 2 workers give identical data."""
    cloth = {"settle_steps": 40}
    hashes = []
    for workers in (1, 2):
        out = tmp_path / f"c{workers}.h5"
        collect(config(out, scene="cloth", frames=2, workers=workers, image_size=32, scene_params=cloth), progress=False)
        with open_dataset(out) as ds:
            hashes.append(ds.content_sha256())
    assert hashes[0] == hashes[1]
