"""Building blocks of the DINOv2 ViT, with the official parameter names.

Only inference is needed (the encoder is frozen), so there is no dropout or stochastic depth.
Attribute names (``qkv``, ``proj``, ``ls1.gamma``, ``mlp.fc1`` / ``mlp.w12`` ...) are chosen so
that ``state_dict()`` keys equal those of the official checkpoints.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class PatchEmbed(nn.Module):
    """Non-overlapping patches to tokens: ``(B, 3, H, W) -> (B, (H/p) * (W/p), D)``, row-major."""

    def __init__(self, *, patch_size: int, embed_dim: int, in_chans: int = 3) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    """Multi-head self-attention with a fused qkv projection: ``(B, N, D) -> (B, N, D)``."""

    def __init__(self, dim: int, *, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=True)
        self.proj = nn.Linear(dim, dim, bias=True)

    def forward(self, x: Tensor) -> Tensor:
        b, n, d = x.shape
        # (B, N, 3D) -> (3, B, heads, N, head_dim); the 3 is the outermost split as in the official layout.
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, d // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class Mlp(nn.Module):
    """Two-layer GELU (exact, erf) MLP: ``(B, N, D) -> (B, N, D)``."""

    def __init__(self, dim: int, *, hidden_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class SwiGLUFFN(nn.Module):
    """SwiGLU FFN with both gate projections fused into ``w12`` (ViT-g): ``(B, N, D) -> (B, N, D)``."""

    def __init__(self, dim: int, *, hidden_dim: int) -> None:
        super().__init__()
        self.w12 = nn.Linear(dim, 2 * hidden_dim)
        self.w3 = nn.Linear(hidden_dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        x1, x2 = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(x1) * x2)


class LayerScale(nn.Module):
    """Per-channel residual-branch scale ``gamma``: ``(..., D) -> (..., D)``."""

    def __init__(self, dim: int, *, init_value: float) -> None:
        super().__init__()
        self.init_value = init_value
        self.gamma = nn.Parameter(torch.full((dim,), float(init_value)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Block(nn.Module):
    """Pre-norm transformer block: ``x + ls1(attn(norm1(x)))``, then ``x + ls2(mlp(norm2(x)))``."""

    def __init__(
        self,
        dim: int,
        *,
        num_heads: int,
        ffn: str,
        ffn_hidden_dim: int,
        layerscale_init: float,
        eps: float,
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = Attention(dim, num_heads=num_heads)
        self.ls1 = LayerScale(dim, init_value=layerscale_init)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp: nn.Module = (SwiGLUFFN if ffn == "swiglu" else Mlp)(dim, hidden_dim=ffn_hidden_dim)
        self.ls2 = LayerScale(dim, init_value=layerscale_init)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


def interpolate_pos_embed(
    pos_embed: Tensor,
    grid_h: int,
    grid_w: int,
    *,
    offset: float,
    antialias: bool,
) -> Tensor:
    """Resample the stored ``(1, 1 + M*M, D)`` position embeddings to a ``grid_h x grid_w`` grid.

    Follows the official ``interpolate_pos_encoding``: the class-token row is kept, the M x M
    patch grid is resampled bicubically in float32. With a non-zero ``offset`` the resampling is
    driven by the scale factor ``(grid + offset) / M`` (PyTorch then uses that factor, not the
    size ratio, to map output to input coordinates, which shifts samples slightly); with
    ``offset == 0`` by the output size. A square input of the stored size is returned unchanged.
    Returns ``(1, 1 + grid_h * grid_w, D)`` in ``pos_embed``'s dtype.
    """
    n = pos_embed.shape[1] - 1
    m = math.isqrt(n)
    if m * m != n:
        raise ValueError(f"pos_embed holds {n} patch positions, which is not a square grid")
    if grid_h == grid_w == m:
        return pos_embed
    dim = pos_embed.shape[-1]
    pe = pos_embed.float()
    grid = pe[:, 1:].reshape(1, m, m, dim).permute(0, 3, 1, 2)
    if offset:
        resampled = F.interpolate(
            grid,
            scale_factor=(float(grid_h + offset) / m, float(grid_w + offset) / m),
            mode="bicubic",
            antialias=antialias,
        )
    else:
        resampled = F.interpolate(grid, size=(grid_h, grid_w), mode="bicubic", antialias=antialias)
    if tuple(resampled.shape[-2:]) != (grid_h, grid_w):
        # floor(M * (g + offset) / M) == g for the offsets in use; guard against an arch that breaks it.
        raise RuntimeError(f"pos_embed interpolation gave {tuple(resampled.shape[-2:])}, expected {(grid_h, grid_w)}")
    patch_pe = resampled.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, dim)
    return torch.cat((pe[:, :1], patch_pe), dim=1).to(pos_embed.dtype)
