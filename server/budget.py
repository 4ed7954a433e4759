"""Memory estimates of requests, and the server's memory budget.

Every plan is estimated at submission, from its samples and horizon and the model's shape
(patches N, channels D, history H, predictor widths, compute dtype), in two parts:

- ``shared``: the peak of one world-model call, a chunk of trajectories rolled out and
  scored (transformer activations over the H x N window, the chunk's predicted latents in
  the compute dtype and in float32, the novelty VAE's activations). The engine runs one
  call at a time, so the plans of a batch share it: a batch needs the largest of them.
- ``own``: what the plan holds from admission to answer, whatever else runs: its CEM
  state, per-sample noise, candidates, costs and novelty (B x T), its latent history, goal,
  best trajectory and encoder input.

The chunk is the planner's ``--inference-chunk``, lowered for long horizons so that one
call stays within ``chunk_bytes`` (a quarter of the budget): a plan of 4,096 samples x 64
steps then runs in chunks of a few dozen rows instead of needing 24 GiB for the predicted
latents of every sample. A plan whose ``own`` part alone does not fit the budget is
refused with INVALID_ARGUMENT naming samples and horizon.

The figures are upper bounds: element counts of the tensors alive at the peak, times
:data:`SAFETY` for allocator slack. ``tests/server/test_server_budget.py`` measures the
resident memory of real plans against them.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

from server.errors import InvalidArgument

GiB = 1024**3
MiB = 1024**2
SAFETY = 1.5
"""Slack on every estimate: allocator fragmentation, temporaries the count leaves out."""
FLOAT32 = 4
DEFAULT_BUDGET_SHARE = 0.5
"""Default budget: this share of the memory available when the server starts."""
MIN_BUDGET_BYTES = 256 * MiB


@dataclass(frozen=True)
class Estimate:
    """Bytes a request needs: ``shared`` by the plans of a batch (the largest counts), ``own`` per request."""

    shared: int
    own: int

    @property
    def total(self) -> int:
        return self.shared + self.own


@dataclass(frozen=True)
class ModelShape:
    """What the estimates need to know about a served model."""

    patches: int
    channels: int
    history: int
    step_action_dim: int
    token_dim: int
    attention_width: int
    heads: int
    mlp_dim: int
    vae_width: int
    image_size: int
    compute_bytes: int
    """Bytes per element of rollout activations: 2 in bfloat16, 4 in float32."""
    dropout_novelty: bool = False
    """True when novelty is the dropout disagreement: float32 rollouts beside the prediction."""

    @classmethod
    def of(cls, model) -> "ModelShape":  # noqa: ANN001 - a WorldModel
        cfg = model.config
        n, d = model.latent_shape
        p = cfg.predictor
        token_dim = int(getattr(model.transition, "token_dim", d + p.action_emb_dim))
        dtype = getattr(model, "inference_dtype", None)
        return cls(
            patches=n, channels=d, history=int(model.history), step_action_dim=int(model.step_action_dim),
            token_dim=token_dim, attention_width=p.heads * p.dim_head, heads=p.heads, mlp_dim=p.mlp_dim,
            vae_width=max(cfg.vae.hidden_channels), image_size=int(cfg.encoder.image_size),
            compute_bytes=getattr(dtype, "itemsize", FLOAT32) or FLOAT32,
            dropout_novelty=getattr(model, "novelty_source", "vae") == "dropout",
        )


class MemoryEstimator:
    """Estimates of one model's requests.

    Args:
        shape: the model's shape.
        chunk: most trajectories per world-model call (the model's inference chunk; None: all).
        chunk_bytes: most bytes one call may take; long horizons get smaller chunks.
    """

    def __init__(self, shape: ModelShape, chunk: int | None, chunk_bytes: int) -> None:
        self.shape = shape
        self.chunk = chunk
        self.chunk_bytes = chunk_bytes

    def trajectory_bytes(self, horizon: int) -> int:
        """Peak bytes of ONE trajectory inside a world-model call of ``horizon`` steps."""
        s = self.shape
        length = s.history * s.patches  # tokens in the predictor's window
        # One block's live activations: residual stream and norms, qkv + attention output
        # (+ its transposed copy), the (heads, L, L) scores where SDPA materialises them, MLP.
        block = length * (4 * s.token_dim + 5 * s.attention_width + s.heads * length + 2 * s.mlp_dim)
        window = 3 * length * s.channels  # the sliding window and its next copy
        latents = horizon * s.patches * s.channels
        # Predictions: the per-step list and its stack in the compute dtype, then float32.
        predicted = 2 * latents * s.compute_bytes + latents * FLOAT32
        # Novelty VAE over every predicted latent: input, conv activations, reconstruction.
        vae = horizon * s.patches * (3 * s.channels + 3 * s.vae_width) * FLOAT32
        if s.dropout_novelty:
            # Instead of the VAE: a float32 dropout rollout (its block, window, per-step list and
            # stack), the draw, Welford's mean and M2 and their temporaries (measured: tests/server).
            return (block + window) * (s.compute_bytes + FLOAT32) + predicted + 9 * latents * FLOAT32
        return (block + window) * s.compute_bytes + predicted + vae

    def chunk_rows(self, horizon: int, rows: int) -> int:
        """Trajectories per call for a batch of ``rows`` trajectories of ``horizon`` steps."""
        fit = max(1, int(self.chunk_bytes // (SAFETY * self.trajectory_bytes(horizon))))
        return max(1, min(rows, fit, self.chunk or rows))

    def plan(self, samples: int, horizon: int) -> Estimate:
        s = self.shape
        rows = self.chunk_rows(horizon, samples)
        shared = rows * self.trajectory_bytes(horizon)
        # Per sample: noise, candidates, the flat copy, the refit's gather (T x A each); costs.
        per_sample = 5 * horizon * s.step_action_dim * FLOAT32 + horizon * FLOAT32 + 6 * 8
        latent = s.patches * s.channels * FLOAT32
        state = (s.history + 2 + 2 * horizon) * latent  # history, goal, best latents (kept + candidate)
        pixels = 2 * 3 * s.image_size * s.image_size * FLOAT32  # start and goal encoder input
        own = samples * per_sample + state + pixels
        return Estimate(shared=int(SAFETY * shared), own=int(SAFETY * own))

    def rollout(self, steps: int, frames: bool) -> Estimate:
        s = self.shape
        decoded = steps * 3 * s.image_size * s.image_size * FLOAT32 if frames else 0
        pixels = 3 * s.image_size * s.image_size * FLOAT32
        return Estimate(shared=int(SAFETY * (self.trajectory_bytes(steps) + decoded)), own=int(SAFETY * pixels))

    def novelty(self, items: int, images: bool) -> Estimate:
        s = self.shape
        per_item = s.patches * (3 * s.channels + 3 * s.vae_width) * FLOAT32
        pixels = 3 * s.image_size * s.image_size * FLOAT32 if images else 0
        return Estimate(shared=int(SAFETY * items * per_item), own=int(SAFETY * items * (pixels + s.patches * s.channels * FLOAT32)))

    def check(self, estimate: Estimate, budget: int, fields: str, what: str) -> None:
        """Refuse (INVALID_ARGUMENT naming ``fields``) a request that cannot fit ``budget`` even alone."""
        if estimate.total > budget:
            raise InvalidArgument(
                fields.split(",")[0].strip(),
                f"{what} needs an estimated {_human(estimate.total)} of memory, over the server's budget of "
                f"{_human(budget)} (--memory-budget); lower {fields}",
            )


def _human(nbytes: int) -> str:
    return f"{nbytes / GiB:.2f} GiB" if nbytes >= GiB else f"{nbytes / MiB:.0f} MiB"


def available_memory_bytes() -> int | None:
    """Memory this process may still use: MemAvailable, capped by a cgroup v2/v1 limit (None: unknown)."""
    candidates = []
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    candidates.append(int(line.split()[1]) * 1024)
    except OSError:
        pass
    for limit_file, usage_file in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes"),
    ):
        try:
            limit = open(limit_file).read().strip()
            usage = int(open(usage_file).read().strip())
        except (OSError, ValueError):
            continue
        if limit.isdigit() and int(limit) < 1 << 60:
            candidates.append(max(0, int(limit) - usage))
    if not candidates and hasattr(os, "sysconf"):
        try:
            candidates.append(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        except (OSError, ValueError):
            pass
    return min(candidates) if candidates else None


def default_memory_budget() -> int:
    """Half the memory available now (models loaded), at least :data:`MIN_BUDGET_BYTES`."""
    available = available_memory_bytes()
    if available is None:
        return 4 * GiB
    return max(MIN_BUDGET_BYTES, int(DEFAULT_BUDGET_SHARE * available))


def parse_bytes(text: str) -> int:
    """'8GiB', '512MiB', '2G', '1.5g', '1073741824' -> bytes."""
    value = text.strip().lower().replace(" ", "")
    units = {"gib": GiB, "gb": GiB, "g": GiB, "mib": MiB, "mb": MiB, "m": MiB, "kib": 1024, "kb": 1024, "k": 1024, "b": 1}
    for suffix, factor in units.items():
        if value.endswith(suffix):
            number = value[: -len(suffix)]
            break
    else:
        number, factor = value, 1
    try:
        result = float(number) * factor
    except ValueError:
        raise ValueError(f"not a size: {text!r} (e.g. 8GiB, 512MiB)") from None
    if not math.isfinite(result) or result < 1:
        raise ValueError(f"a size must be positive, got {text!r}")
    return int(result)
