"""The transition model g (paper eq. 2), after DINO-WM's ViT predictor.

Each frame's patch tokens are concatenated on the channel axis with that frame's action
embedding (and optional proprio embedding), repeated on every patch. A learned position
embedding over (history x patches), dropout before the ViT (the paper's stabiliser),
pre-LayerNorm blocks with a frame-level causal mask and a final LayerNorm follow. The first
D output channels of a frame's tokens are the predicted next latent of that frame.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

from wmvae.config import PredictorConfig


class Attention(nn.Module):
    """Pre-LayerNorm multi-head self-attention through scaled_dot_product_attention."""

    def __init__(self, dim: int, heads: int, dim_head: int, dropout: float) -> None:
        super().__init__()
        inner = heads * dim_head
        self.heads = heads
        self.dropout = dropout
        self.norm = nn.LayerNorm(dim)
        self.to_qkv = nn.Linear(dim, inner * 3, bias=False)
        self.to_out = nn.Sequential(nn.Linear(inner, dim), nn.Dropout(dropout))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """x: (B, L, dim); mask: (L, L) bool, True where attention is allowed, or None."""
        b, length, _ = x.shape
        qkv = self.to_qkv(self.norm(x)).view(b, length, 3, self.heads, -1)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each (B, heads, L, dim_head)
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self.to_out(out.transpose(1, 2).reshape(b, length, -1))


class FeedForward(nn.Module):
    def __init__(self, dim: int, hidden: int, dropout: float) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(dim),
            nn.Linear(dim, hidden),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(hidden, dim),
            nn.Dropout(dropout),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class Block(nn.Module):
    def __init__(self, dim: int, cfg: PredictorConfig) -> None:
        super().__init__()
        self.attn = Attention(dim, cfg.heads, cfg.dim_head, cfg.dropout)
        self.ff = FeedForward(dim, cfg.mlp_dim, cfg.dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        x = x + self.attn(x, mask)
        return x + self.ff(x)


def frame_causal_mask(frames: int, patches: int, device: torch.device | None = None) -> torch.Tensor | None:
    """(frames*patches, frames*patches) bool mask: a patch of frame i sees every patch of frames <= i.

    Returns None for a single frame, where the mask would allow everything.
    """
    if frames == 1:
        return None
    frame_of_token = torch.arange(frames, device=device).repeat_interleave(patches)
    return frame_of_token[None, :] <= frame_of_token[:, None]


class PatchActionEncoder(nn.Module):
    """Per-patch action code: an MLP of the action and the patch's grid position.

    DINO-WM repeats one action embedding on every patch, so the ViT must itself work out which
    patches a push runs through. Here each patch (u, v in [-1, 1] on the grid, plus a learned
    code) gets its own embedding of the action, a function the MLP learns directly.
    """

    CODE_DIM = 8

    def __init__(self, num_patches: int, step_action_dim: int, out_dim: int, hidden: int) -> None:
        super().__init__()
        side = math.isqrt(num_patches)
        if side * side != num_patches:
            raise ValueError(f"action_encoding='patch' needs a square patch grid, got {num_patches} patches")
        axis = torch.linspace(-1.0, 1.0, side)
        grid = torch.stack(torch.meshgrid(axis, axis, indexing="ij"), dim=-1).reshape(num_patches, 2)  # (N, 2) row, col
        self.register_buffer("grid", grid, persistent=False)
        self.code = nn.Parameter(torch.randn(num_patches, self.CODE_DIM) * 0.1)
        self.net = nn.Sequential(
            nn.Linear(step_action_dim + 2 + self.CODE_DIM, hidden), nn.GELU(), nn.Linear(hidden, out_dim)
        )

    def forward(self, actions: torch.Tensor) -> torch.Tensor:
        """actions (B, T, A) normalised -> (B, T, N, out_dim)."""
        b, t, a = actions.shape
        n = self.code.shape[0]
        where = torch.cat([self.grid.to(self.code.dtype), self.code], dim=-1)  # (N, 2 + C)
        x = torch.cat([actions[:, :, None, :].expand(b, t, n, a), where.to(actions.dtype).expand(b, t, n, -1)], dim=-1)
        return self.net(x)


def embed_actions(encoder: nn.Module, actions: torch.Tensor, num_patches: int) -> torch.Tensor:
    """(B, T, A) -> (B, T, N, E) action channels of every patch, for either action encoding."""
    emb = encoder(actions)
    if emb.ndim == 3:  # linear: one embedding, the same on every patch
        b, t, e = emb.shape
        return emb[:, :, None, :].expand(b, t, num_patches, e)
    return emb


class TransitionModel(nn.Module):
    """Action encoder + (optional) proprio encoder + ViT predictor.

    Args:
        latent_shape: (N, D) of one encoded frame.
        step_action_dim: A, numbers in one model-step action (frameskip * action_dim).
        history: H, frames the predictor sees.
    """

    def __init__(self, latent_shape: tuple[int, int], step_action_dim: int, history: int, cfg: PredictorConfig) -> None:
        super().__init__()
        self.num_patches, self.latent_dim = latent_shape
        self.history = history
        self.cfg = cfg
        if cfg.action_encoding == "patch":
            self.action_encoder: nn.Module = PatchActionEncoder(self.num_patches, step_action_dim, cfg.action_emb_dim, cfg.patch_action_hidden)
        else:
            # A kernel-1 conv over time in DINO-WM: a linear map applied to each step's action.
            self.action_encoder = nn.Linear(step_action_dim, cfg.action_emb_dim)
        self.proprio_encoder = nn.Linear(cfg.proprio_dim, cfg.proprio_emb_dim) if cfg.proprio_dim > 0 else None
        dim = self.latent_dim + cfg.action_emb_dim + (cfg.proprio_emb_dim if cfg.proprio_dim > 0 else 0)
        self.token_dim = dim
        self.pos_embedding = nn.Parameter(torch.randn(1, history * self.num_patches, dim) * 0.02)
        self.emb_dropout = nn.Dropout(cfg.emb_dropout)
        self.blocks = nn.ModuleList(Block(dim, cfg) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(dim)
        self.predict_delta = bool(cfg.predict_delta)
        if self.predict_delta:
            # The output is the change of the latent: start it at zero, i.e. at copying z_t.
            nn.init.zeros_(self.norm.weight)
            nn.init.zeros_(self.norm.bias)
        self.normalize_latents = bool(cfg.normalize_latents)
        if self.normalize_latents:
            # Set from the training latents by set_latent_stats; until then the identity.
            self.register_buffer("latent_center", torch.zeros(self.num_patches, self.latent_dim))
            self.register_buffer("latent_scale", torch.ones(()))
        self.register_buffer(
            "causal_mask", frame_causal_mask(history, self.num_patches) if history > 1 else torch.ones(0, dtype=torch.bool),
            persistent=False,
        )

    @torch.no_grad()
    def set_latent_stats(self, latents: torch.Tensor) -> None:
        """Centre and scale of the predictor's input from training latents (..., N, D): the mean
        latent of every patch and channel, and one scale, the root mean square about it (one
        number, so that channels keep their relative size)."""
        if not self.normalize_latents:
            raise ValueError("this predictor was built with normalize_latents=False")
        chunks = latents.reshape(-1, self.num_patches, self.latent_dim).split(4096)  # float64 sums, a chunk at a time
        count = sum(len(c) for c in chunks)
        center = sum(c.double().sum(0) for c in chunks) / count
        square = sum(float((c.double() - center).pow(2).sum()) for c in chunks)
        scale = (square / (count * self.num_patches * self.latent_dim)) ** 0.5
        self.latent_center.copy_(center.float())
        self.latent_scale.fill_(max(scale, 1e-6))

    def flops_per_forward(self, batch: int, frames: int = 1) -> int:
        """Multiply-add FLOPs (2 per MAC) of one forward over (batch, frames*N) tokens.

        Counts the matmuls: qkv, attention scores and values, output projection and MLP in
        every block; layer norms, softmax and the action encoder are under 1 percent.
        """
        length = frames * self.num_patches
        dim, inner, mlp = self.token_dim, self.cfg.heads * self.cfg.dim_head, self.cfg.mlp_dim
        per_token = 2 * dim * 3 * inner + 2 * 2 * length * inner + 2 * inner * dim + 2 * 2 * dim * mlp
        return batch * length * self.cfg.depth * per_token

    def _mask(self, frames: int) -> torch.Tensor | None:
        if frames == 1:
            return None
        n = frames * self.num_patches
        return self.causal_mask[:n, :n]

    def input_tokens(self, z: torch.Tensor, actions: torch.Tensor, proprio: torch.Tensor | None = None) -> torch.Tensor:
        """The residual stream the blocks start from, before dropout: (B, T, N, D) latents,
        (B, T, A) actions [, (B, T, P) proprio] -> (B, T N, token_dim)."""
        b, t, n, d = z.shape
        if t > self.history:
            raise ValueError(f"predictor sees at most H={self.history} frames, got {t}")
        if (n, d) != (self.num_patches, self.latent_dim):
            raise ValueError(f"latent shape {(n, d)} does not match the predictor's {(self.num_patches, self.latent_dim)}")
        z_in = (z - self.latent_center) / self.latent_scale if self.normalize_latents else z
        parts = [z_in, embed_actions(self.action_encoder, actions, n)]
        if self.proprio_encoder is not None:
            if proprio is None:
                raise ValueError("this predictor was built with proprio_dim > 0: pass proprio")
            parts.append(self.proprio_encoder(proprio)[:, :, None, :].expand(b, t, n, -1))
        x = torch.cat(parts, dim=-1).reshape(b, t * n, self.token_dim)
        return x + self.pos_embedding[:, : t * n]

    def forward(self, z: torch.Tensor, actions: torch.Tensor, proprio: torch.Tensor | None = None) -> torch.Tensor:
        """Predict the next latent of every frame (teacher forcing).

        z: (B, T, N, D) with T <= H; actions: (B, T, A) normalised, the action taken at each
        frame; proprio: (B, T, P) or None. Returns (B, T, N, D): element t predicts z_{t+1}.
        """
        b, t, n, d = z.shape
        x = self.emb_dropout(self.input_tokens(z, actions, proprio))
        mask = self._mask(t)
        for block in self.blocks:
            x = block(x, mask)
        out = self.norm(x).view(b, t, n, self.token_dim)[..., :d]
        if self.normalize_latents:  # back to latent units: a change, or a latent about the centre
            out = out * self.latent_scale
            return z + out if self.predict_delta else self.latent_center + out
        return z + out if self.predict_delta else out

    def rollout(
        self, z_history: torch.Tensor, actions: torch.Tensor, past_actions: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Autoregressive prediction with a sliding window of H frames.

        z_history: (B, H, N, D) the last H observed latents; actions: (B, T, A) normalised,
        actions[:, 0] is taken at the last observed frame; past_actions: (B, H-1, A) the actions
        taken at the earlier history frames (zeros, the normalised mean, when None).
        Returns (B, T, N, D): the predicted latents after each action.
        """
        return sliding_rollout(self.forward, self.history, z_history, actions, past_actions)


def sliding_rollout(
    forward: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    history: int,
    z_history: torch.Tensor,
    actions: torch.Tensor,
    past_actions: torch.Tensor | None = None,
) -> torch.Tensor:
    """The rollout loop of :meth:`TransitionModel.rollout` around any ``forward(z, a)``.

    forward: (B, t, N, D), (B, t, A) -> (B, t, N, D); z_history (B, H, N, D); actions
    (B, T, A); past_actions (B, H-1, A) or None. Returns (B, T, N, D) in forward's dtype.
    """
    b, h, n, d = z_history.shape
    if h != history:
        raise ValueError(f"z_history must hold H={history} frames, got {h}")
    if actions.ndim != 3 or actions.shape[0] != b:
        raise ValueError(f"actions must be (B={b}, T, A), got {tuple(actions.shape)}")
    if past_actions is None:
        past_actions = actions.new_zeros(b, h - 1, actions.shape[-1])
    window_z = z_history
    window_a = torch.cat([past_actions, actions[:, :1]], dim=1)
    predictions = []
    for step in range(actions.shape[1]):
        z_next = forward(window_z, window_a)[:, -1]
        predictions.append(z_next)
        if step + 1 < actions.shape[1]:
            window_z = torch.cat([window_z[:, 1:], z_next[:, None].to(window_z.dtype)], dim=1)
            window_a = torch.cat([window_a[:, 1:], actions[:, step + 1 : step + 2]], dim=1)
    return torch.stack(predictions, dim=1)
