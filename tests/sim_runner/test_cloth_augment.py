"""``wmvae augment`` on Cloth: the mesh drawn again from its nodes, the nodes of a moved cloth
relabelled as reset labels a cloth laid out that way, and the transformed episodes written."""

import math

import numpy as np
import pytest

from sim_runner.augment import SYMMETRIES, augment_data_set, transform_episode
from sim_runner.collect import CollectConfig, collect
from sim_runner.goals import recorded_scene_config
from sim_runner.scenes import make_scene
from sim_runner.scenes.cloth import ClothScene, grid_relabeling, write_grid_obj
from wmvae.data import open_dataset

GRID = 8
CLOTH = {"settle_steps": 40, "grid": GRID}


def laid_out(grid: int, size: float, yaw: float, shift) -> np.ndarray:
    """(grid * grid, 2): where reset puts node (i, j) (index j * grid + i) of a flat cloth."""
    c = np.linspace(-size / 2, size / 2, grid)
    j, i = np.divmod(np.arange(grid * grid), grid)
    rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    return np.stack([c[i], c[j]], axis=1) @ rot.T + np.asarray(shift)


def handedness(nodes: np.ndarray, grid: int) -> float:
    """The sign of (node(1, 0) - node(0, 0)) x (node(0, 1) - node(0, 0)): +1 for a cloth as laid out."""
    u, v = nodes[1, :2] - nodes[0, :2], nodes[grid, :2] - nodes[0, :2]
    return float(np.sign(u[0] * v[1] - u[1] * v[0]))


def cloth_mask(image: np.ndarray, table: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels of ``image`` (H, W, 3) that are not the table's colour."""
    return np.abs(image.astype(int) - table).max(axis=-1) > 20


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


@pytest.mark.parametrize("g", range(8))
def test_a_moved_flat_cloth_relabelled_is_a_cloth_reset_could_lay_out(g):
    m = np.array(SYMMETRIES["dihedral"][g], dtype=np.float64)
    order = grid_relabeling(GRID, m)
    assert sorted(order) == list(range(GRID * GRID))  # a permutation of the nodes
    yaw, shift = math.radians(20.0), np.array([0.02, -0.01])
    moved = laid_out(GRID, 0.3, yaw, shift) @ m.T
    reflection = np.linalg.det(m) < 0
    expected = laid_out(GRID, 0.3, -yaw if reflection else yaw, shift @ m.T)  # the same heading range
    np.testing.assert_allclose(moved[order], expected, atol=1e-12)
    assert handedness(moved[order], GRID) == 1.0
    # Unlabelled, a reflected cloth is drawn from its back (its triangles wound the other way).
    assert handedness(moved, GRID) == (-1.0 if reflection else 1.0)


@pytest.mark.parametrize("g", range(8))
def test_the_diagonal_transforms_and_only_they_map_the_cloth_mesh_onto_itself(g, tmp_path):
    write_grid_obj(str(tmp_path / "mesh.obj"), GRID, 0.3)
    faces = [line.split()[1:] for line in (tmp_path / "mesh.obj").read_text().splitlines() if line.startswith("f ")]
    triangles = {frozenset(int(v.split("/")[0]) - 1 for v in f) for f in faces}
    m = SYMMETRIES["dihedral"][g]
    label_of = np.argsort(grid_relabeling(GRID, m))  # the label each moved node takes
    moved = {frozenset(int(label_of[k]) for k in t) for t in triangles}
    keeps_the_mesh = any(np.array_equal(m, d) for d in SYMMETRIES["diagonals"])
    assert (moved == triangles) == keeps_the_mesh
    assert len(SYMMETRIES["diagonals"]) == 4 and all(any(np.array_equal(d, k) for k in SYMMETRIES["dihedral"]) for d in SYMMETRIES["diagonals"])


def test_cloth_render_particles_draws_the_view_and_leaves_the_scene_alone():
    with ClothScene(image_size=32, **CLOTH) as cloth:
        cloth.reset(3)
        nodes = cloth.particles
        view = cloth.render()
        drawn = cloth.render_particles(nodes)
        assert drawn.shape == view.shape and drawn.dtype == np.uint8
        assert np.abs(drawn.astype(int) - view.astype(int)).mean() < 0.5
        moved = nodes + np.array([0.05, 0.0, 0.0], dtype=np.float32)
        assert np.abs(cloth.render_particles(moved).astype(int) - view.astype(int)).mean() > 2.0
        np.testing.assert_array_equal(cloth.particles, nodes)  # the scene's own cloth did not move
        np.testing.assert_array_equal(cloth.render(), view)
        with pytest.raises(ValueError, match=r"shape \(64, 3\)"):
            cloth.render_particles(nodes[:10])
        with pytest.raises(ValueError, match="finite"):
            cloth.render_particles(np.full_like(nodes, np.nan))
    with pytest.raises(RuntimeError, match="closed"):
        cloth.render_particles(nodes)


@pytest.mark.integration
def test_cloth_mirror_relabels_and_redraws_each_frame(tmp_path):
    source, out = tmp_path / "cloth.h5", tmp_path / "cloth-mirror.h5"
    cfg = CollectConfig(scene="cloth", episodes=2, frames=3, out=str(source), seed=5, workers=1, image_size=32, scene_params=CLOTH)
    assert collect(cfg, progress=False) == source
    assert augment_data_set(source, out, "mirror_x", progress=False) == out
    with open_dataset(source) as src, open_dataset(out) as aug:
        assert aug.num_episodes == 4 and max(aug.params["augment"]["rerender_mean_abs_error"]) < 2.0
        with make_scene("cloth", config=recorded_scene_config(src)) as scene:
            for i in range(2):
                np.testing.assert_array_equal(aug.episode_images(i), src.episode_images(i))
                a, p = transform_episode(src.actions[i], src.particles[i], SYMMETRIES["mirror_x"][1], (0.0, 0.0))
                p = p[:, grid_relabeling(GRID, SYMMETRIES["mirror_x"][1])]
                np.testing.assert_array_equal(aug.actions[2 + i], a)
                np.testing.assert_array_equal(aug.particles[2 + i], p)
                assert handedness(aug.particles[2 + i][0], GRID) == handedness(src.particles[i][0], GRID) == 1.0
                np.testing.assert_array_equal(aug.episode_images(2 + i)[2], scene.render_particles(p[2]))
                # Mirrored, the cloth covers the table where the flipped view shows it (its
                # checker, drawn on reset's labels, is not the flipped view's).
                table = src.episode_images(i)[2][0, 0].astype(int)
                for t in range(3):
                    mirror = cloth_mask(aug.episode_images(2 + i)[t], table)
                    flipped = cloth_mask(src.episode_images(i)[t][:, ::-1], table)
                    assert iou(mirror, flipped) > max(0.75, iou(mirror, cloth_mask(src.episode_images(i)[t], table)))
