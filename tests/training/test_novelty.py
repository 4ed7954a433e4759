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
