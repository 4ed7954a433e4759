"""Chamfer distance between particle sets, the paper's evaluation metric.

As in DINO-WM: for every point of one set, the plain (not squared) Euclidean distance to its
nearest neighbour in the other set; the mean of those distances in each direction; the two
means summed. Units are those of the inputs (the scenes speak metres).

    CD(A, B) = mean_{a in A} min_{b in B} |a - b| + mean_{b in B} min_{a in A} |a - b|

Nearest neighbours come from a k-d tree (scipy's cKDTree): O((P + Q) log(P + Q)) instead of
the O(P Q) distance matrix, about a millisecond for two 300-particle sets.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def _as_points(x: np.ndarray, name: str) -> np.ndarray:
    pts = np.asarray(x, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[0] == 0:
        raise ValueError(f"{name} must be a non-empty (P, D) array of points, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"{name} contains non-finite coordinates")
    return pts


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Chamfer distance between point sets ``a`` (P, D) and ``b`` (Q, D); symmetric."""
    a = _as_points(a, "a")
    b = _as_points(b, "b")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"point dimensions differ: a is {a.shape}, b is {b.shape}")
    d_ab, _ = cKDTree(b).query(a, k=1)
    d_ba, _ = cKDTree(a).query(b, k=1)
    return float(d_ab.mean() + d_ba.mean())


def chamfer_distance_batch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Chamfer distances of a batch: ``a`` (B, P, D) against ``b`` (B, Q, D) or one (Q, D) set.

    Returns (B,) float64. A shared ``b`` builds its tree once.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim != 3:
        raise ValueError(f"a must be (B, P, D), got shape {a.shape}")
    if b.ndim == 2:
        b_pts = _as_points(b, "b")
        tree_b = cKDTree(b_pts)
        out = np.empty(a.shape[0])
        for i, ai in enumerate(a):
            ai = _as_points(ai, f"a[{i}]")
            out[i] = tree_b.query(ai, k=1)[0].mean() + cKDTree(ai).query(b_pts, k=1)[0].mean()
        return out
    if b.ndim != 3 or b.shape[0] != a.shape[0]:
        raise ValueError(f"b must be (Q, D) or (B, Q, D) with B = {a.shape[0]}, got shape {b.shape}")
    return np.array([chamfer_distance(ai, bi) for ai, bi in zip(a, b)])
