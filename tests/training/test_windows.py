import numpy as np
import pytest
import torch

from wmvae.training.windows import (
    action_stats,
    gather_rollouts,
    gather_windows,
    max_rollout_steps,
    split_episodes,
    step_actions,
    window_starts,
)

pytestmark = pytest.mark.unit


def test_split_is_by_episode_seeded_and_keeps_one_validation_episode():
    a = split_episodes(100, 0.1, seed=3)
    assert len(a.val) == 10 and len(a.train) == 90
    assert not set(a.train) & set(a.val)
    assert np.array_equal(a.val, split_episodes(100, 0.1, seed=3).val)
    assert not np.array_equal(a.val, split_episodes(100, 0.1, seed=4).val)
    small = split_episodes(4, 0.1, seed=0)
    assert len(small.val) == 1 and len(small.train) == 3
    with pytest.raises(ValueError, match="at least 2 episodes"):
        split_episodes(1, 0.1, seed=0)


def test_step_actions_concatenate_frameskip_actions():
    actions = np.arange(2 * 5 * 4, dtype=np.float32).reshape(2, 5, 4)
    steps = step_actions(actions, 2)
    assert steps.shape == (2, 4, 8)
    np.testing.assert_array_equal(steps[1, 3], np.concatenate([actions[1, 3], actions[1, 4]]))
    assert step_actions(actions, 1).shape == (2, 5, 4)


def test_action_stats_use_the_given_episodes_only():
    actions = np.zeros((3, 4, 4), np.float32)
    actions[2] = 100.0  # a validation episode far away must not move the statistics
    mean, std = action_stats(actions, np.array([0, 1]), frameskip=1)
    assert torch.equal(mean, torch.zeros(4)) and torch.equal(std, torch.zeros(4))
    mean2, _ = action_stats(actions, np.array([0, 1]), frameskip=2)
    assert mean2.shape == (8,)


def test_windows_and_rollouts_line_up():
    e, t, n, d, h, f = 3, 9, 4, 2, 2, 2
    latents = torch.arange(e * t, dtype=torch.float32).reshape(e, t, 1, 1).expand(e, t, n, d).contiguous()
    acts = torch.as_tensor(step_actions(np.arange(e * (t - 1), dtype=np.float32).reshape(e, t - 1, 1), f))
    starts = window_starts(np.array([1]), t, h, f)
    assert starts.tolist() == [[1, i] for i in range(t - 1 - h * f + 1)]
    z, a, target = gather_windows(latents, acts, starts[:1], h, f)  # window at frame 0 of episode 1
    assert z[0, :, 0, 0].tolist() == [9.0, 11.0] and target[0, :, 0, 0].tolist() == [11.0, 13.0]
    assert a[0, :, 0].tolist() == [8.0, 10.0]  # env actions 0 and 2 of episode 1 start each step
    k = max_rollout_steps(t, h, f)
    assert k == 3
    roll = window_starts(np.array([1]), t, h, f, extra_steps=k - 1)
    assert len(roll) == 1
    zh, past, acts_k, targets = gather_rollouts(latents, acts, roll, h, f, k)
    assert zh.shape == (1, h, n, d) and past.shape == (1, h - 1, 2) and acts_k.shape == (1, k, 2)
    assert targets[0, :, 0, 0].tolist() == [13.0, 15.0, 17.0]
    with pytest.raises(ValueError, match="too short"):
        window_starts(np.array([0]), 2, history=2, frameskip=1)
