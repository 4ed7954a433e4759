"""The transition model g (paper eq. 2), after DINO-WM's ViT predictor.

Each frame's patch tokens are concatenated on the channel axis with that frame's action
embedding (and optional proprio embedding), repeated on every patch. A learned position
embedding over (history x patches), dropout before the ViT (the paper's stabiliser),
pre-LayerNorm blocks with a frame-level causal mask and a final LayerNorm follow. The first
D output channels of a frame's tokens are the predicted next latent of that frame.
"""

from __future__ import annotations

import copy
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
        self.register_buffer(
            "causal_mask", frame_causal_mask(history, self.num_patches) if history > 1 else torch.ones(0, dtype=torch.bool),
            persistent=False,
        )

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

    def forward(self, z: torch.Tensor, actions: torch.Tensor, proprio: torch.Tensor | None = None) -> torch.Tensor:
        """Predict the next latent of every frame (teacher forcing).

        z: (B, T, N, D) with T <= H; actions: (B, T, A) normalised, the action taken at each
        frame; proprio: (B, T, P) or None. Returns (B, T, N, D): element t predicts z_{t+1}.
        """
        b, t, n, d = z.shape
        if t > self.history:
            raise ValueError(f"predictor sees at most H={self.history} frames, got {t}")
        if (n, d) != (self.num_patches, self.latent_dim):
            raise ValueError(f"latent shape {(n, d)} does not match the predictor's {(self.num_patches, self.latent_dim)}")
        parts = [z, embed_actions(self.action_encoder, actions, n)]
        if self.proprio_encoder is not None:
            if proprio is None:
                raise ValueError("this predictor was built with proprio_dim > 0: pass proprio")
            parts.append(self.proprio_encoder(proprio)[:, :, None, :].expand(b, t, n, -1))
        x = torch.cat(parts, dim=-1).reshape(b, t * n, self.token_dim)
        x = self.emb_dropout(x + self.pos_embedding[:, : t * n])
        mask = self._mask(t)
        for block in self.blocks:
            x = block(x, mask)
        out = self.norm(x).view(b, t, n, self.token_dim)[..., :d]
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


def fused_linear_available(device: torch.device | str, dtype: torch.dtype = torch.float32) -> bool:
    """True where oneDNN's fused linear (bias + GELU / residual add in the matmul) runs in
    ``dtype``: CPU builds with mkldnn, and for bfloat16 a CPU whose oneDNN has bf16 kernels
    (AVX512-BF16 / AMX; without them the fused bf16 primitive cannot be created)."""
    if not (
        torch.device(device).type == "cpu"
        and torch.backends.mkldnn.is_available()
        and hasattr(torch.ops.mkldnn, "_linear_pointwise")
    ):
        return False
    if dtype == torch.bfloat16:
        probe = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
        return bool(probe()) if probe is not None else False
    return True


PAD_MULTIPLE = 32
"""Token widths are padded up to a multiple of this in the inference copy (AMX tiles take 32 bf16 per row)."""


def padded_width(dim: int, multiple: int = PAD_MULTIPLE) -> int:
    return -(-dim // multiple) * multiple


class InferencePredictor:
    """A frozen, inference-only copy of a :class:`TransitionModel` in ``dtype``.

    The weights are cast ONCE here (not per call as autocast does). With ``fused`` (default:
    where :func:`fused_linear_available`), each linear runs through oneDNN's fused kernel so
    that the bias, the GELU and the residual add are applied inside the matmul's epilogue:
    on CPU these memory-bound passes otherwise take about as long as the bf16 matmuls
    themselves. The math is the model's eval forward (no dropout); only the rounding differs.
    Build a new copy after the model's weights change.

    Padded residual stream (``pad``). oneDNN's bf16 matmuls run 15 to 40 percent faster when
    the token width is a multiple of 32 (DINO-WM's 404 is not; docs/benchmarks-planning.md). With
    ``pad`` the residual stream is carried at width P = :func:`padded_width` (dim) and the P - dim
    extra channels hold, exactly up to rounding, the MEAN of the dim real channels of the
    token. The model is unchanged because:

    - the linears that read the stream (qkv, MLP in) get zero weight columns on the extra
      channels;
    - the linears that write into it (attention out, MLP out) get, as extra output rows, the
      mean of their real rows and biases, so the residual add keeps "extra = mean(real)";
    - a LayerNorm over all P channels then sees the real channels' mean and dim/P times their
      variance; with ``eps * dim / P`` and ``gamma * sqrt(dim / P)`` it computes exactly the
      LayerNorm over the real channels, and zero gamma / beta make its extra outputs 0.

    Args:
        model: the trained predictor (any device; the copy lives on the same device).
        dtype: compute dtype of the copy (torch.bfloat16, torch.float32, ...).
        fused: use the oneDNN fused linear (CPU only); None picks it where available.
        pad: carry the residual stream padded to a multiple of 32 channels; None pads where
            the fused linear runs and the width is not a multiple of 32 already.
    """

    def __init__(self, model: TransitionModel, dtype: torch.dtype, fused: bool | None = None, pad: bool | None = None) -> None:
        self.dtype = dtype
        self.history = model.history
        self.num_patches, self.latent_dim, self.token_dim = model.num_patches, model.latent_dim, model.token_dim
        self.heads = model.cfg.heads
        device = model.pos_embedding.device
        available = fused_linear_available(device, dtype)
        self.fused = available if fused is None else bool(fused and available)
        dim = self.token_dim
        self.width = padded_width(dim) if (self.fused if pad is None else pad) else dim
        """P, the width of the residual stream (token_dim, or padded)."""
        extra = self.width - dim
        ln_scale = math.sqrt(dim / self.width)

        def cast(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t.detach().to(dtype).contiguous()

        # Padding is built in float32 from the trained weights, then cast.
        def reader(w: torch.Tensor) -> torch.Tensor:  # (out, dim) -> (out, P): zero columns
            return cast(F.pad(w.detach().float(), (0, extra)))

        def writer(w: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # rows += mean row
            w, b = w.detach().float(), b.detach().float()
            w = torch.cat([w, w.mean(0, keepdim=True).expand(extra, -1)])
            return cast(w), cast(torch.cat([b, b.mean().expand(extra)]))

        def norm(ln: nn.LayerNorm) -> tuple[torch.Tensor, torch.Tensor]:
            return cast(F.pad(ln.weight.detach().float() * ln_scale, (0, extra))), cast(F.pad(ln.bias.detach().float(), (0, extra)))

        # The action encoder is small: a cast copy of the module runs it (linear or per patch).
        self.action_encoder = copy.deepcopy(model.action_encoder).to(dtype).eval()
        for p in self.action_encoder.parameters():
            p.requires_grad_(False)
        self.predict_delta = model.predict_delta
        self.proprio = (
            (cast(model.proprio_encoder.weight), cast(model.proprio_encoder.bias)) if model.proprio_encoder is not None else None
        )
        self.pos = cast(model.pos_embedding)
        self.eps = model.norm.eps * dim / self.width
        self.blocks = [
            {
                "ln1": norm(blk.attn.norm),
                # q, k and v as three GEMMs: their (B, L, heads, dh) outputs are less strided
                # views for SDPA than slices of one (B, L, 3 x heads x dh) output (measured faster).
                "qkv": tuple(reader(w) for w in blk.attn.to_qkv.weight.chunk(3, dim=0)),
                "out": writer(blk.attn.to_out[0].weight, blk.attn.to_out[0].bias),
                "ln2": norm(blk.ff.net[0]),
                "fc1": (reader(blk.ff.net[1].weight), cast(blk.ff.net[1].bias)),
                "fc2": writer(blk.ff.net[4].weight, blk.ff.net[4].bias),
            }
            for blk in model.blocks
        ]
        self.final_ln = norm(model.norm)
        mask = model.causal_mask
        self.causal_mask = mask if mask.numel() else None

    # --- fused or plain linear variants: x (R, in) -> (R, out) ----------------------------------
    def _linear(self, x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
        if self.fused:
            return torch.ops.mkldnn._linear_pointwise(x, w, b, "none", [], "")
        return F.linear(x, w, b)

    def _linear_gelu(self, x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        if self.fused:  # exact (erf) GELU as nn.GELU()
            return torch.ops.mkldnn._linear_pointwise(x, w, b, "gelu", [], "none")
        return F.gelu(F.linear(x, w, b))

    def _linear_add(self, x: torch.Tensor, residual: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """residual + x @ w.T + b."""
        if self.fused:
            return torch.ops.mkldnn._linear_pointwise.binary(x, residual, w, b, "add")
        return torch.addmm(residual, x, w.t()) + b if b is not None else torch.addmm(residual, x, w.t())

    def _embed(self, z: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """z (B, t, N, D), actions (B, t, A) -> residual stream rows (B t N, P)."""
        b, t, n, d = z.shape
        emb = embed_actions(self.action_encoder, actions.to(self.dtype), n)  # (B, t, N, E)
        x = torch.cat([z.to(self.dtype), emb], dim=-1).reshape(b, t * n, self.token_dim)
        x = x + self.pos[:, : t * n]
        if self.width > self.token_dim:  # the extra channels start as the token's mean
            mean = x.float().mean(-1, keepdim=True).to(self.dtype)
            x = torch.cat([x, mean.expand(-1, -1, self.width - self.token_dim)], dim=-1)
        return x.reshape(b * t * n, self.width)

    def forward(self, z: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """z (B, t, N, D), actions (B, t, A) normalised -> next latents (B, t, N, D) in ``dtype``."""
        b, t, n, d = z.shape
        if t > self.history or (n, d) != (self.num_patches, self.latent_dim):
            raise ValueError(f"expected (B, t<={self.history}, {self.num_patches}, {self.latent_dim}), got {tuple(z.shape)}")
        if self.proprio is not None:
            raise ValueError("this predictor was built with proprio_dim > 0: use TransitionModel.forward with proprio")
        x = self._embed(z, actions)  # rows (R, P), R = B t N
        length = t * n
        mask = None if t == 1 or self.causal_mask is None else self.causal_mask[:length, :length]
        for blk in self.blocks:
            h = F.layer_norm(x, (self.width,), *blk["ln1"], self.eps)
            # each (B, heads, L, dim_head)
            q, k, v = (self._linear(h, w, None).view(b, length, self.heads, -1).transpose(1, 2) for w in blk["qkv"])
            att = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
            att = att.transpose(1, 2).reshape(b * length, -1)
            x = self._linear_add(att, x, *blk["out"])
            h = F.layer_norm(x, (self.width,), *blk["ln2"], self.eps)
            x = self._linear_add(self._linear_gelu(h, *blk["fc1"]), x, *blk["fc2"])
        x = F.layer_norm(x, (self.width,), *self.final_ln, self.eps)
        out = x.view(b, t, n, self.width)[..., :d]
        return z.to(self.dtype) + out if self.predict_delta else out

    __call__ = forward

    def rollout(
        self, z_history: torch.Tensor, actions: torch.Tensor, past_actions: torch.Tensor | None = None
    ) -> torch.Tensor:
        """As :meth:`TransitionModel.rollout`; returns (B, T, N, D) in ``dtype``."""
        return sliding_rollout(self.forward, self.history, z_history.to(self.dtype), actions, past_actions)
