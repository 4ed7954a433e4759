"""Chamfer distance against a brute-force reference."""

import numpy as np
import pytest

from sim_runner.metrics import chamfer_distance, chamfer_distance_batch

pytestmark = pytest.mark.unit


def brute_force(a: np.ndarray, b: np.ndarray) -> float:
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)  # (P, Q)
    return float(d.min(axis=1).mean() + d.min(axis=0).mean())


@pytest.mark.parametrize("p,q", [(1, 1), (7, 13), (300, 250)])
def test_matches_brute_force(p, q):
    rng = np.random.default_rng(p * 100 + q)
    a, b = rng.normal(size=(p, 3)), rng.normal(size=(q, 3)) + 0.3
    assert chamfer_distance(a, b) == pytest.approx(brute_force(a, b), rel=1e-12)
    assert chamfer_distance(b, a) == pytest.approx(chamfer_distance(a, b), rel=1e-12)


def test_zero_for_same_set_and_plain_l2():
    a = np.random.default_rng(0).uniform(size=(50, 3))
    assert chamfer_distance(a, a[::-1]) == 0.0
    # One point each, 3-4-5 apart: not squared, both directions summed.
    assert chamfer_distance([[0.0, 0.0, 0.0]], [[3.0, 4.0, 0.0]]) == pytest.approx(10.0)


def test_batch_matches_single():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(4, 20, 3)), rng.normal(size=(4, 30, 3))
    expected = [brute_force(x, y) for x, y in zip(a, b)]
    np.testing.assert_allclose(chamfer_distance_batch(a, b), expected, rtol=1e-12)
    np.testing.assert_allclose(chamfer_distance_batch(a, b[0]), [brute_force(x, b[0]) for x in a], rtol=1e-12)


@pytest.mark.parametrize("bad", [np.zeros((0, 3)), np.zeros(3), np.full((2, 3), np.nan)])
def test_rejects_bad_input(bad):
    with pytest.raises(ValueError):
        chamfer_distance(bad, np.zeros((2, 3)))
