"""The eq. 4 costs of one CEM iteration, accumulated over chunks of rolled-out rows.

The planner rolls the samples of a step out a chunk of rows at a time and hands each
chunk's predicted latents (c, T, N, D) to :class:`ChunkCosts`, which keeps only what the
iteration needs afterwards: the (B,) goal, novelty and total costs, the (B, T) per-step
novelty, and each problem's lowest-cost latents (P, T, N, D). The predictions of every
sample, (B, T, N, D), never exist at once: a step of 4,096 samples x 64 steps of 64 x 384
latents would need 24 GiB for them alone.

Rows are problem-major: problem p owns rows ``offsets[p] .. offsets[p] + samples[p]``.
The best row of a problem is the first one with the lowest total cost, which is the row
a stable sort of the costs puts first, so the latents kept are those of the row the
planner reports as best.
"""

from __future__ import annotations

import bisect
import math
from itertools import accumulate
from typing import Sequence

import torch
from torch import Tensor


class ChunkCosts:
    """Costs of the B rows of one CEM step, filled chunk by chunk with :meth:`add`.

    Args:
        z_start: (P, H, N, D) each problem's latent history.
        z_goal: (P, N, D) each problem's goal latent.
        samples: rows of each problem (P entries, summing to B).
        horizons: (P,) each problem's horizon T_p (the goal cost is read at step T_p).
        novelty_weights: w / novelty scale of each problem (0: the novelty is ignored).
        need_novelty: whether the chunks come with novelty scores.
        cost_dtype: dtype the costs accumulate in (float64 except on MPS).
    """

    def __init__(
        self,
        z_start: Tensor,
        z_goal: Tensor,
        samples: Sequence[int],
        horizons: Tensor,
        novelty_weights: Sequence[float],
        need_novelty: bool,
        cost_dtype: torch.dtype,
    ) -> None:
        dev = z_start.device
        p_count = len(samples)
        self.z_start, self.z_goal = z_start, z_goal
        self.samples = list(samples)
        self.offsets = [0, *accumulate(self.samples)][:-1]
        rows = sum(self.samples)
        self.row_problem = torch.repeat_interleave(torch.arange(p_count, device=dev), torch.tensor(self.samples, device=dev))
        self.row_t = horizons.to(dev)[self.row_problem]
        self.same_t = len(set(horizons.tolist())) == 1
        self.cost_dtype = cost_dtype
        self.need_novelty = need_novelty
        self.goal = torch.empty(rows, dtype=cost_dtype, device=dev)
        self.novelty_cost = torch.zeros(rows, dtype=cost_dtype, device=dev)
        self.total = torch.empty(rows, dtype=cost_dtype, device=dev)
        self.novelty: Tensor | None = None
        """(B, T_max) per-step novelty of every row (None without novelty)."""
        self.best_latents: Tensor | None = None
        """(P, T_max, N, D) latents of each problem's lowest-cost row."""
        self._w_row = torch.tensor(list(novelty_weights), dtype=cost_dtype, device=dev)[self.row_problem]
        self._best_total = torch.full((p_count,), math.inf, dtype=cost_dtype, device=dev)
        self._seen = [False] * p_count

    @property
    def rows(self) -> int:
        return self.row_problem.shape[0]

    def history(self, r0: int, r1: int) -> Tensor:
        """(r1 - r0, H, N, D): the latent history of rows r0..r1 (each problem's, per sample)."""
        return self.z_start[self.row_problem[r0:r1]]

    def add(self, r0: int, z: Tensor, novelty: Tensor | None) -> None:
        """Cost rows ``r0 .. r0 + len(z)`` from their predictions z (c, T_max, N, D) and novelty (c, T_max)."""
        c = z.shape[0]
        r1 = r0 + c
        dev, cd = z.device, self.cost_dtype
        rp, rt = self.row_problem[r0:r1], self.row_t[r0:r1]
        # Goal cost (eq. 4): MSE(z_T, z_goal) at each problem's own last step.
        z_last = z[:, -1] if self.same_t else z[torch.arange(c, device=dev), rt - 1]  # (c, N, D)
        goal = (z_last - self.z_goal[rp]).square().mean(dim=(-2, -1), dtype=cd)
        self.goal[r0:r1] = goal
        if novelty is not None:
            if self.novelty is None:
                self.novelty = novelty.new_empty((self.rows, novelty.shape[1]))
            self.novelty[r0:r1] = novelty
            nov = novelty.to(cd)
            if not self.same_t:
                nov = torch.where(torch.arange(nov.shape[1], device=dev)[None, :] < rt[:, None], nov, 0.0)
            w = self._w_row[r0:r1]
            # where(): a problem with w = 0 ignores the novelty even if it is inf or NaN.
            self.novelty_cost[r0:r1] = torch.where(w > 0, w * nov.sum(dim=1), 0.0)
        # A diverged rollout (NaN) must never become an elite.
        total = torch.nan_to_num(goal + self.novelty_cost[r0:r1], nan=math.inf)
        self.total[r0:r1] = total
        self._keep_best(r0, r1, z, total)

    def _keep_best(self, r0: int, r1: int, z: Tensor, total: Tensor) -> None:
        """Update each problem with rows in r0..r1 to its lowest-cost row so far (first one on ties)."""
        if self.best_latents is None:
            self.best_latents = z.new_empty((len(self.samples), *z.shape[1:]))
        first = bisect.bisect_right(self.offsets, r0) - 1
        for p in range(first, len(self.samples)):
            a, b = max(self.offsets[p], r0), min(self.offsets[p] + self.samples[p], r1)
            if a >= b:
                break
            value, index = total[a - r0 : b - r0].min(dim=0)  # the first minimum
            latents = z[a - r0 + index]
            if not self._seen[p]:
                self._seen[p] = True
                self._best_total[p], self.best_latents[p] = value, latents
                continue
            # Strictly lower only: an earlier row keeps a tie (rows arrive in index order).
            better = value < self._best_total[p]
            self._best_total[p] = torch.where(better, value, self._best_total[p])
            self.best_latents[p] = torch.where(better, latents, self.best_latents[p])
