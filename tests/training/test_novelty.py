import numpy as np
import pytest
from scipy.stats import mannwhitneyu

from wmvae.training.novelty import auroc, ood_actions, synthetic_other_scene

pytestmark = pytest.mark.unit


def test_auroc_matches_mann_whitney_and_extremes():
    rng = np.random.default_rng(0)
    neg, pos = rng.normal(0, 1, 50), rng.normal(0.7, 1, 40)
    u = mannwhitneyu(pos, neg).statistic
    assert auroc(neg, pos) == pytest.approx(u / (50 * 40))
    assert auroc([0, 1, 2], [3, 4]) == 1.0
    assert auroc([3, 4], [0, 1]) == 0.0
    assert auroc([1, 1], [1, 1]) == 0.5  # ties count half


def test_synthetic_other_scene_images():
    images = np.random.default_rng(1).integers(0, 256, (6, 56, 56, 3), dtype=np.uint8)
    out, kinds = synthetic_other_scene(images, grid=4, seed=0)
    assert out.shape == images.shape and out.dtype == np.uint8
    assert kinds == ["inverted", "patch_shuffled", "noise"] * 2
    np.testing.assert_array_equal(out[0], 255 - images[0])
    # Shuffling keeps the colours: same multiset of pixels.
    assert np.array_equal(np.sort(out[1].reshape(-1)), np.sort(images[1].reshape(-1)))
    assert not np.array_equal(out[1], images[1])


def test_ood_actions_are_far_outside():
    a = ood_actions((100, 1, 4), 5.0, 10.0, np.random.default_rng(0))
    assert np.all(np.abs(a) >= 5.0) and np.all(np.abs(a) <= 10.0)
    assert (a > 0).any() and (a < 0).any()


def test_dropout_train_mean_is_the_mean_disagreement_of_training_rollouts(tiny_model):
    """The dropout source's unit: the disagreement of open-loop rollouts under the recorded
    actions of evenly spread training windows; 0 for a predictor without dropout."""
    import copy

    import torch

    from wmvae.models.disagreement import disagreement, dropout_predictor
    from wmvae.training.stages import DROPOUT_UNIT_SAMPLES, dropout_train_mean
    from wmvae.training.windows import gather_rollouts, window_starts

    n, d = tiny_model.latent_shape
    g = torch.Generator().manual_seed(0)
    latents = torch.randn(3, 8, n, d, generator=g)
    acts = torch.randn(3, 7, tiny_model.step_action_dim, generator=g)
    episodes = np.array([0, 2])
    mu = dropout_train_mean(tiny_model, latents, acts, episodes, horizon=3)
    cfg = tiny_model.config
    windows = window_starts(episodes, 8, cfg.history, cfg.frameskip, extra_steps=2)
    zh, past, a, _ = gather_rollouts(latents, acts, windows, cfg.history, cfg.frameskip, 3)
    expected = disagreement(dropout_predictor(tiny_model.transition), DROPOUT_UNIT_SAMPLES, zh, a, past).mean()
    assert mu > 0 and mu == pytest.approx(float(expected), rel=1e-5)
    assert set(windows[:, 0].tolist()) == {0, 2}  # the training episodes only

    deterministic = copy.deepcopy(tiny_model)
    for module in deterministic.transition.modules():
        if isinstance(module, torch.nn.Dropout):
            module.p = 0.0
    assert dropout_train_mean(deterministic, latents, acts, episodes, horizon=3) == 0.0
