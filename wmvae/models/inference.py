"""The inference-only copy of the transition model that planning runs: cast once to the
compute dtype, oneDNN fused epilogues, a residual stream padded to the matmul's tile width.

Split from :mod:`wmvae.models.predictor` (the trained module): the math here is that
module's eval forward, only the kernels and the rounding differ.
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn.functional as F
from torch import nn

from wmvae.models.predictor import TransitionModel, embed_actions, sliding_rollout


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

        def norm(ln: nn.LayerNorm, gain: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:  # LayerNorm(x) * gain
            weight, bias = ln.weight.detach().float() * (ln_scale * gain), ln.bias.detach().float() * gain
            return cast(F.pad(weight, (0, extra))), cast(F.pad(bias, (0, extra)))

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
        # With normalised latents the output is scaled back to latent units: folded into the final
        # LayerNorm's gain and bias. The input is centred in float32 (it is mostly the centre).
        self.latent_scale = float(model.latent_scale) if model.normalize_latents else 1.0
        self.latent_center = model.latent_center.detach().float() if model.normalize_latents else None
        self.final_ln = norm(model.norm, self.latent_scale)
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
        z_in = z if self.latent_center is None else (z.float() - self.latent_center) / self.latent_scale
        x = torch.cat([z_in.to(self.dtype), emb], dim=-1).reshape(b, t * n, self.token_dim)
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
        if self.predict_delta:
            return z.to(self.dtype) + out
        return out if self.latent_center is None else (self.latent_center + out.float()).to(self.dtype)

    __call__ = forward

    def rollout(
        self, z_history: torch.Tensor, actions: torch.Tensor, past_actions: torch.Tensor | None = None
    ) -> torch.Tensor:
        """As :meth:`TransitionModel.rollout`; returns (B, T, N, D) in ``dtype``."""
        return sliding_rollout(self.forward, self.history, z_history.to(self.dtype), actions, past_actions)
