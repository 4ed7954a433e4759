"""The PyBullet scenes: API shapes, pushing, clipping, validation, determinism, goals."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from sim_runner.metrics import chamfer_distance
from sim_runner.policy import RandomPolicy
from sim_runner.scenes import SCENES, ClothScene, Goal, make_scene

pytestmark = pytest.mark.unit

FAST = {"image_size": 48, "settle_steps": 40}  # small images, short settling: keeps the suite quick
# A smaller heap: contacts dominate the cost of a granular step.
SMALL = {"granular": {**FAST, "num_particles": 120, "grid_side": 11}, "rope": FAST}
RIGID = ["granular", "rope"]


def push_through_centre(scene) -> np.ndarray:
    """A push from outside the object straight through its centroid."""
    c = scene.particles[:, :2].mean(axis=0)
    low = scene.action_low
    return np.array([low[0] + 0.01, c[1], c[0] + 0.1, c[1]])


def run(scene, seed: int, n: int, goal_at: int | None = None) -> np.ndarray:
    scene.reset(seed)
    policy = RandomPolicy(scene, np.random.default_rng(seed + 1))
    for i in range(n):
        if i == goal_at:
            scene.sample_goal(seed + 2)
        scene.step(policy())
    return scene.particles


@pytest.fixture(scope="module", params=RIGID)
def rigid(request):
    with make_scene(request.param, **SMALL[request.param]) as scene:
        yield scene


def test_registry():
    assert set(SCENES) == {"granular", "rope", "cloth"}
    with pytest.raises(ValueError, match="unknown scene"):
        make_scene("sand")
    with pytest.raises(ValueError, match="unknown GranularConfig parameters"):
        make_scene("granular", settle_stepz=3)


def test_reset_step_render_shapes(rigid):
    obs, info = rigid.reset(0)
    assert obs.shape == (48, 48, 3) and obs.dtype == np.uint8
    p = info["particles"]
    assert p.dtype == np.float32 and p.shape == (rigid.num_particles, 3)
    assert info["clipped"] is False
    assert rigid.action_low.shape == rigid.action_high.shape == (4,)
    assert np.all(rigid.action_low < rigid.action_high)
    out = rigid.step(push_through_centre(rigid))
    assert len(out) == 5
    obs, reward, terminated, truncated, info = out
    assert obs.shape == (48, 48, 3) and reward == 0.0 and not terminated and not truncated
    assert info["particles"].shape == p.shape and info["action"].shape == (4,)
    assert rigid.render().shape == (48, 48, 3)


def test_push_moves_particles_and_render_changes(rigid):
    obs0, info0 = rigid.reset(1)
    obs1, _, _, _, info1 = rigid.step(push_through_centre(rigid))
    moved = np.linalg.norm(info1["particles"] - info0["particles"], axis=1)
    assert moved.max() > 0.03
    assert np.abs(obs1.astype(int) - obs0.astype(int)).sum() > 0
    # Everything stays on the table (nothing tunnels or flies off).
    assert np.all(np.abs(info1["particles"][:, 2] - info0["particles"][:, 2]) < 0.01)


def test_clipping_flag(rigid):
    rigid.reset(2)
    _, _, _, _, info = rigid.step([-5.0, 0.0, 5.0, 0.0])
    assert info["clipped"] is True
    np.testing.assert_allclose(info["action"][[0, 2]], [rigid.action_low[0], rigid.action_high[2]])
    _, _, _, _, info = rigid.step([0.0, 0.0, 0.01, 0.0])
    assert info["clipped"] is False


@pytest.mark.parametrize("bad", [[0.0, np.nan, 0.1, 0.1], [0.0, 0.0, np.inf, 0.0], [0.0, 0.0, 0.1], np.zeros((2, 4)), "push"])
def test_bad_actions_rejected(rigid, bad):
    rigid.reset(3)
    with pytest.raises(ValueError, match="action"):
        rigid.step(bad)


def test_step_before_reset():
    with make_scene("rope", **FAST) as scene:
        with pytest.raises(RuntimeError, match="reset"):
            scene.step([0, 0, 0.1, 0.1])


def test_determinism_in_process(rigid):
    a = run(rigid, seed=5, n=2)
    b = run(rigid, seed=5, n=2)
    with make_scene(rigid.name, **SMALL[rigid.name]) as other:  # a second client in the same process
        c = run(other, seed=5, n=2)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)
    d = run(rigid, seed=6, n=0)
    assert not np.array_equal(run(rigid, seed=5, n=0), d)  # the seed changes the layout


def test_sample_goal_leaves_state_untouched(rigid):
    rigid.reset(7)
    rigid.step(push_through_centre(rigid))
    before = rigid.particles
    image_before = rigid.render()
    goal = rigid.sample_goal(11)
    assert isinstance(goal, Goal)
    assert goal.image.shape == (48, 48, 3) and goal.image.dtype == np.uint8
    assert goal.particles.shape == before.shape and goal.particles.dtype == np.float32
    assert chamfer_distance(goal.particles, before) > 0.005
    np.testing.assert_array_equal(rigid.particles, before)
    np.testing.assert_array_equal(rigid.render(), image_before)
    assert not np.array_equal(goal.image, image_before)
    # Goal particles stay in the workspace.
    assert np.all(goal.particles[:, :2] >= rigid.action_low[:2] - 1e-6)
    assert np.all(goal.particles[:, :2] <= rigid.action_high[:2] + 1e-6)
    # ... and the rest of the episode is what it would have been without the goal.
    np.testing.assert_array_equal(run(rigid, 8, 2, goal_at=1), run(rigid, 8, 2))


def test_reward_is_minus_chamfer_to_goal(rigid):
    rigid.reset(9)
    goal = rigid.sample_goal(1)
    rigid.set_goal(goal)
    _, reward, _, _, info = rigid.step(push_through_centre(rigid))
    assert reward == pytest.approx(-chamfer_distance(info["particles"], goal.particles))
    rigid.set_goal(None)


def test_several_scenes_in_one_process():
    with make_scene("granular", **FAST) as g, make_scene("rope", **FAST) as r:
        g.reset(0)
        r.reset(0)
        before = g.particles
        r.step(push_through_centre(r))
        assert g.particles.shape == (300, 3) and r.particles.shape == (40, 3)
        np.testing.assert_array_equal(g.particles, before)  # stepping one client leaves the other alone


# ---------------------------------------------------------------- cloth
CLOTH_SCRIPT = textwrap.dedent(
    """
    import sys
    import numpy as np
    from sim_runner.scenes import make_scene
    with make_scene("cloth", image_size=32, settle_steps=60) as s:
        s.reset(4)
        s.step([0.0, 0.0, 0.08, 0.05])
        s.step([-0.1, 0.1, 0.0, 0.0])
        sys.stdout.write(s.particles.tobytes().hex())
    """
)


def test_cloth_deterministic_in_fresh_processes():
    outs = [subprocess.run([sys.executable, "-c", CLOTH_SCRIPT], capture_output=True, text=True, check=True).stdout for _ in range(2)]
    a, b = (np.frombuffer(bytes.fromhex(o.strip()), dtype=np.float32).reshape(-1, 3) for o in outs)
    assert a.shape == (225, 3)
    np.testing.assert_array_equal(a, b)


def test_cloth_pick_and_place_and_goal():
    with ClothScene(image_size=32, settle_steps=60) as cloth:
        obs, info = cloth.reset(3)
        p0 = info["particles"]
        assert obs.shape == (32, 32, 3) and p0.shape == (225, 3)
        node = p0[np.argmin(np.linalg.norm(p0[:, :2] - p0[:, :2].mean(axis=0), axis=1))]
        _, _, _, _, info = cloth.step([node[0], node[1], node[0] + 0.1, node[1]])
        assert info["grasped"] is True
        moved = info["particles"]
        assert np.linalg.norm(moved - p0, axis=1).max() > 0.05
        _, _, _, _, info = cloth.step([0.25, 0.25, 0.2, 0.2])  # far from the cloth: grasps nothing
        assert info["grasped"] is False
        before = cloth.particles
        goal = cloth.sample_goal(5)
        assert goal.image.shape == (32, 32, 3) and goal.particles.shape == (225, 3)
        assert chamfer_distance(goal.particles, before) > 0.001
        np.testing.assert_array_equal(cloth.particles, before)


def test_granular_place_particles_restores_a_recorded_state():
    with make_scene("granular", **SMALL["granular"]) as scene:
        scene.reset(3)
        start = scene.particles
        push = push_through_centre(scene)
        recorded = scene.step(push)[4]["particles"]
        scene.reset(4)  # another layout, then the recorded one put back
        scene.place_particles(start)
        np.testing.assert_allclose(scene.particles, start, atol=1e-7)
        replayed = scene.step(push)[4]["particles"]
        # The same push from the placed state moves the heap as the recording did, to well
        # within the push's own displacement (a heap is chaotic: not bit for bit).
        assert chamfer_distance(replayed, recorded) < 0.25 * chamfer_distance(recorded, start)
        with pytest.raises(ValueError, match="shape"):
            scene.place_particles(start[:-1])
        with pytest.raises(ValueError, match="finite"):
            scene.place_particles(np.full_like(start, np.nan))
