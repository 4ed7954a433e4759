"""``wmvae augment --mirror``: the recorded episodes unchanged, their mirror images reflected
and re-rendered, the reachable-goal check and the training split aware of them, clear errors."""

import subprocess
import sys

import numpy as np
import pytest

from sim_runner.augment import SYMMETRIES, augment_data_set, mirror_data_set, mirror_episode, transform_episode
from sim_runner.collect import CollectConfig, collect
from sim_runner.goals import check_goal_data, recorded_scene_config
from sim_runner.scenes import make_scene
from wmvae.data import open_dataset
from wmvae.training.data import open_training_data
from wmvae.training.windows import split_episodes

pytestmark = pytest.mark.integration

PARAMS = {"num_particles": 120, "grid_side": 11, "settle_steps": 30}


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    out = tmp_path_factory.mktemp("src") / "src.h5"
    cfg = CollectConfig(scene="granular", episodes=2, frames=3, out=str(out), seed=13, workers=1, image_size=48, scene_params=PARAMS)
    assert collect(cfg, progress=False) == out
    return out


@pytest.fixture(scope="module")
def mirrored(source, tmp_path_factory):
    out = tmp_path_factory.mktemp("mirror") / "mirror.h5"
    assert mirror_data_set(source, out, progress=False) == out
    return out


def test_mirror_episode_reflects_x_only():
    actions = np.array([[0.1, 0.2, -0.05, 0.25]], dtype=np.float32)
    particles = np.array([[[0.01, 0.02, 0.01], [-0.2, 0.1, 0.01]]], dtype=np.float32)
    a, p = mirror_episode(actions, particles, x0=0.0)
    np.testing.assert_allclose(a, [[-0.1, 0.2, 0.05, 0.25]])
    np.testing.assert_allclose(p, [[[-0.01, 0.02, 0.01], [0.2, 0.1, 0.01]]])
    a, _ = mirror_episode(actions, particles, x0=0.1)  # about the workspace's centre
    np.testing.assert_allclose(a[0, [0, 2]], [0.1, 0.25], atol=1e-7)


def test_recorded_episodes_are_kept_and_mirrors_follow(source, mirrored):
    with open_dataset(source) as src, open_dataset(mirrored) as out:
        e = src.num_episodes
        assert out.num_episodes == 2 * e and out.num_frames == src.num_frames
        assert out.params["augment"]["kind"] == "mirror_x" and out.params["augment"]["source_episodes"] == e
        assert max(out.params["augment"]["rerender_mean_abs_error"]) < 2.0
        for i in range(e):
            np.testing.assert_array_equal(out.episode_images(i), src.episode_images(i))
            np.testing.assert_array_equal(out.actions[i], src.actions[i])
            a, p = mirror_episode(src.actions[i], src.particles[i], x0=0.0)
            np.testing.assert_array_equal(out.actions[e + i], a)
            np.testing.assert_array_equal(out.particles[e + i], p)
            assert out.seeds[e + i] == src.seeds[i]
        # A mirror frame is the scene's view of the reflected particles, not a flipped image.
        with make_scene("granular", config=recorded_scene_config(src)) as scene:
            scene.reset(int(src.seeds[0]))
            view = scene.render_particles(out.particles[e, 2])
        np.testing.assert_array_equal(out.episode_images(e)[2], view)
        flipped = src.episode_images(0)[2][:, ::-1]
        assert not np.array_equal(out.episode_images(e)[2], flipped)
        # The mirrored heap sits where the reflected particles are: its image is nearer the flip than the original.
        mirror_img = out.episode_images(e)[2].astype(int)
        assert np.abs(mirror_img - flipped).mean() < np.abs(mirror_img - src.episode_images(0)[2]).mean()


def test_training_split_keeps_an_episode_and_its_mirror_together(source, mirrored):
    with open_training_data(source) as plain, open_training_data(mirrored) as aug:
        assert plain.episode_groups is None
        np.testing.assert_array_equal(aug.episode_groups, [0, 1, 0, 1])
    groups = np.arange(400) % 200
    split = split_episodes(400, 0.1, seed=0, groups=groups)
    ref = split_episodes(200, 0.1, seed=0)
    np.testing.assert_array_equal(split.val, ref.val)  # the same recorded episodes validate
    assert set(split.train) == set(ref.train) | {e + 200 for e in ref.train}  # mirrors of val episodes train nowhere


def test_reachable_goals_refuse_an_augmented_set(mirrored):
    with open_dataset(mirrored) as ds:
        with pytest.raises(ValueError, match="augmented data set"):
            check_goal_data(ds, ("granular",), 1, 1, {})


def test_cli_resumes_and_refuses_bad_input(source, mirrored, tmp_path):
    def cli(*args):
        return subprocess.run([sys.executable, "-m", "wmvae.cli", "augment", "--no-progress", *args], capture_output=True, text=True, timeout=300)

    done = cli("--mirror", str(source), "--out", str(mirrored))
    assert done.returncode == 0 and "already complete" in done.stderr
    twice = cli("--mirror", str(mirrored), "--out", str(tmp_path / "x.h5"))
    assert twice.returncode == 2 and "already augmented" in twice.stderr
    missing = cli("--mirror", str(tmp_path / "nope.h5"), "--out", str(tmp_path / "y.h5"))
    assert missing.returncode == 2 and "nope.h5" in missing.stderr
    missing = cli("--dihedral", str(tmp_path / "nope.h5"), "--out", str(tmp_path / "y.h5"))
    assert missing.returncode == 2 and "--dihedral" in missing.stderr and "nope.h5" in missing.stderr
    missing = cli("--diagonals", str(tmp_path / "nope.h5"), "--out", str(tmp_path / "y.h5"))
    assert missing.returncode == 2 and "--diagonals" in missing.stderr and "nope.h5" in missing.stderr
    missing = cli("--axes", str(tmp_path / "nope.h5"), "--out", str(tmp_path / "y.h5"))
    assert missing.returncode == 2 and "--axes nope" in missing.stderr.replace(str(tmp_path) + "/", "")
    both = cli("--mirror", str(source), "--dihedral", str(source), "--out", str(tmp_path / "z.h5"))
    assert both.returncode == 2 and "not allowed with" in both.stderr


def test_dihedral_transforms_are_the_square_group():
    mats = [np.array(m) for m in SYMMETRIES["dihedral"]]
    assert len({m.tobytes() for m in mats}) == 8 and (mats[0] == np.eye(2)).all()
    for m in mats:
        np.testing.assert_array_equal(m @ m.T, np.eye(2))  # orthogonal: distances between particles kept
        for n in mats:  # closed: a transform of a transform is one of the eight
            assert any(((m @ n) == k).all() for k in mats)
    axes = [np.array(m) for m in SYMMETRIES["axes"]]  # the subgroup that never swaps x and y
    assert len(axes) == 4 and all((m == np.diag(np.diag(m))).all() for m in axes)
    assert all(any((m == k).all() for k in mats) for m in axes)
    corners = np.array([[-0.3, -0.3], [0.3, -0.3], [0.3, 0.3], [-0.3, 0.3]])
    for m in mats:  # the square workspace maps onto itself
        assert {tuple(np.round(c, 6)) for c in corners @ m.T} == {tuple(c) for c in corners}


def test_transform_episode_moves_both_push_ends_and_the_particles():
    actions = np.array([[0.1, 0.2, -0.05, 0.25]], dtype=np.float32)
    particles = np.array([[[0.01, 0.02, 0.011], [-0.2, 0.1, 0.01]]], dtype=np.float32)
    rot90 = SYMMETRIES["dihedral"][1]
    a, p = transform_episode(actions, particles, rot90, (0.0, 0.0))
    np.testing.assert_allclose(a, [[-0.2, 0.1, -0.25, -0.05]])
    np.testing.assert_allclose(p, [[[-0.02, 0.01, 0.011], [-0.1, -0.2, 0.01]]])
    a, _ = transform_episode(actions, particles, rot90, (0.1, 0.0))  # about the workspace's centre
    np.testing.assert_allclose(a[0, :2], [0.1 - 0.2, 0.0 + 0.0], atol=1e-7)


@pytest.fixture(scope="module")
def dihedral(source, tmp_path_factory):
    out = tmp_path_factory.mktemp("d4") / "d4.h5"
    assert augment_data_set(source, out, "dihedral", progress=False) == out
    return out


def test_dihedral_keeps_the_recorded_episodes_and_renders_seven_transforms(source, dihedral):
    with open_dataset(source) as src, open_dataset(dihedral) as out:
        e = src.num_episodes
        assert out.num_episodes == 8 * e and out.params["augment"]["kind"] == "dihedral"
        assert out.params["augment"]["transforms"] == [[list(r) for r in m] for m in SYMMETRIES["dihedral"]]
        for i in range(e):
            np.testing.assert_array_equal(out.episode_images(i), src.episode_images(i))
        with make_scene("granular", config=recorded_scene_config(src)) as scene:
            scene.reset(int(src.seeds[0]))
            for g, m in enumerate(SYMMETRIES["dihedral"][1:], start=1):
                a, p = transform_episode(src.actions[1], src.particles[1], m, (0.0, 0.0))
                np.testing.assert_array_equal(out.actions[g * e + 1], a)
                np.testing.assert_array_equal(out.particles[g * e + 1], p)
                assert out.seeds[g * e + 1] == src.seeds[1]
                np.testing.assert_array_equal(out.episode_images(g * e + 1)[2], scene.render_particles(p[2]))
        # Pairwise distances between particles are those of the recording: a rigid motion of the heap.
        d = np.linalg.norm(src.particles[0][2][:, None] - src.particles[0][2][None], axis=-1)
        d4 = np.linalg.norm(out.particles[3 * e][2][:, None] - out.particles[3 * e][2][None], axis=-1)
        np.testing.assert_allclose(d4, d, atol=1e-6)
    with open_training_data(dihedral) as aug:
        np.testing.assert_array_equal(aug.episode_groups, np.arange(8 * e) % e)


def test_dihedral_refuses_a_workspace_that_is_not_square(source, tmp_path, monkeypatch):
    from sim_runner import augment

    real = augment.open_dataset

    def oblong(path):  # the source as if its pushes were bounded by a 0.6 x 0.4 m workspace
        ds = real(path)
        ds.action_low = np.array([-0.3, -0.2, -0.3, -0.2], dtype=np.float32)
        ds.action_high = np.array([0.3, 0.2, 0.3, 0.2], dtype=np.float32)
        return ds

    monkeypatch.setattr(augment, "open_dataset", oblong)
    with pytest.raises(ValueError, match="not square"):
        augment_data_set(source, tmp_path / "x.h5", "dihedral", progress=False)
    with pytest.raises(ValueError, match="unknown augmentation"):
        augment_data_set(source, tmp_path / "y.h5", "shear", progress=False)
