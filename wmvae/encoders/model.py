"""The frozen DINOv2 encoder module.

:class:`DinoV2Encoder` *is* the vision transformer (no wrapper prefix), so its ``state_dict()``
has exactly the keys of an official ``<name>_pretrain.pth`` and such a file loads with
``strict=True``. Token layout inside the network: ``[cls, registers..., patches...]``; position
embeddings are added to cls and patches before the registers are inserted, as officially.

Agreement with the official implementation (facebookresearch/dinov2 run without xFormers,
identical random weights in every tensor, float32, CPU, torch 2.13): the max abs difference of
every ``forward_features`` output was 0.0 (bit-identical) for ViT-S/14 and ViT-S/14-reg4 at
224 and 112 px, and also at 518, 196, 224 x 112 and 56 x 84 px and for a small SwiGLU model
(ViT-g's FFN) with either interpolation scheme.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .architectures import EncoderArch
from .layers import Block, PatchEmbed, interpolate_pos_embed

# DINO-WM normalises images with mean 0.5 and std 0.5 per channel (not the ImageNet statistics).
IMAGE_MEAN = 0.5
IMAGE_STD = 0.5


class DinoV2Encoder(nn.Module):
    """A frozen DINOv2 ViT that maps images to patch tokens ``(B, N, D)``.

    Attributes: ``name``, ``arch``, ``embed_dim`` (D), ``patch_size``, ``image_size`` (pixels
    per side that :meth:`encode_images` resizes to), ``grid`` (patches per side at
    ``image_size``), ``num_patches`` (N = grid**2), ``num_register_tokens``,
    ``weights_source``, ``weights_sha256`` and ``is_random``.

    The module is always in eval mode (``train()`` is a no-op) and no parameter requires grad;
    gradients can still flow to the *input* of :meth:`patch_tokens`.
    """

    def __init__(self, arch: EncoderArch, *, image_size: int = 224) -> None:
        super().__init__()
        if image_size <= 0 or image_size % arch.patch_size != 0:
            raise ValueError(f"image_size must be a positive multiple of {arch.patch_size}, got {image_size}")
        self.arch = arch
        self.name = arch.name
        self.embed_dim = arch.embed_dim
        self.patch_size = arch.patch_size
        self.num_register_tokens = arch.num_register_tokens
        self.image_size = image_size
        self.grid = image_size // arch.patch_size
        self.num_patches = self.grid**2
        self.weights_source = "uninitialised"
        self.weights_sha256 = ""
        self.is_random = True
        self.readout_layers = arch.depth
        """Blocks run before the final norm (:meth:`set_readout_layers`); all of them by default."""

        d = arch.embed_dim
        # Declared in the official order so state_dict() iterates like an official checkpoint.
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, arch.pos_grid**2 + 1, d))
        self.register_tokens = (
            nn.Parameter(torch.zeros(1, arch.num_register_tokens, d)) if arch.num_register_tokens else None
        )
        self.mask_token = nn.Parameter(torch.zeros(1, d))
        self.patch_embed = PatchEmbed(patch_size=arch.patch_size, embed_dim=d)
        self.blocks = nn.ModuleList(
            Block(
                d,
                num_heads=arch.num_heads,
                ffn=arch.ffn,
                ffn_hidden_dim=arch.ffn_hidden_dim,
                layerscale_init=arch.layerscale_init,
                eps=arch.layernorm_eps,
            )
            for _ in range(arch.depth)
        )
        self.norm = nn.LayerNorm(d, eps=arch.layernorm_eps)
        # (grid_h, grid_w) -> (stamp of pos_embed, interpolated table); see _pos_embed_for.
        self._pos_cache: dict[tuple[int, int], tuple[tuple, Tensor]] = {}
        self.freeze()

    # ------------------------------------------------------------------ state

    def set_readout_layers(self, layers: int) -> "DinoV2Encoder":
        """Read the patch tokens after the first ``layers`` blocks (0: the patch embedding alone).

        ``layers`` = the architecture's depth is the official model (configs say -1 for it).
        Shallower readouts are for studying what the latents hold (benchmarks/encoder_probe.py).
        """
        if not 0 <= layers <= self.arch.depth:
            raise ValueError(f"readout layers must be in [0, {self.arch.depth}] for {self.name}, got {layers}")
        self.readout_layers = int(layers)
        return self

    @property
    def readout_name(self) -> str:
        """``name``, with ``@L`` appended when the tokens are read after L < depth blocks."""
        return self.name if self.readout_layers == self.arch.depth else f"{self.name}@{self.readout_layers}"

    def freeze(self) -> "DinoV2Encoder":
        """Eval mode and ``requires_grad=False`` on every parameter."""
        super().train(False)
        for p in self.parameters():
            p.requires_grad_(False)
        return self

    def train(self, mode: bool = True) -> "DinoV2Encoder":
        """Stay in eval mode: the encoder is frozen (and has no train-time behaviour anyway)."""
        return super().train(False)

    @property
    def device(self) -> torch.device:
        return self.pos_embed.device

    @property
    def dtype(self) -> torch.dtype:
        return self.pos_embed.dtype

    def extra_repr(self) -> str:
        return f"name={self.name}, image_size={self.image_size}, weights={self.weights_source}"

    # ---------------------------------------------------------------- forward

    def _check_float_input(self, x: Any) -> Tensor:
        if not isinstance(x, Tensor):
            raise ValueError(f"expected a float tensor (B, 3, H, W), got {type(x).__name__}")
        if not x.is_floating_point():
            raise ValueError(
                f"expected a normalised float tensor (B, 3, H, W), got dtype {x.dtype}; "
                "use encode_images() for uint8 images"
            )
        if x.ndim != 4:
            raise ValueError(f"expected a float tensor of rank 4 (B, 3, H, W), got shape {tuple(x.shape)}")
        if x.shape[1] != 3:
            raise ValueError(f"expected 3 channels first (B, 3, H, W), got shape {tuple(x.shape)}")
        h, w = x.shape[-2:]
        if h % self.patch_size or w % self.patch_size or h == 0 or w == 0:
            raise ValueError(f"image height and width must be positive multiples of {self.patch_size}, got {h} x {w}")
        return x.to(device=self.device, dtype=self.dtype)

    def prepare_tokens(self, x: Tensor, masks: Tensor | None = None) -> Tensor:
        """``(B, 3, H, W)`` -> ``(B, 1 + R + N, D)``: [cls, registers, patches] with position embeddings."""
        b, _, h, w = x.shape
        tokens = self.patch_embed(x)
        if masks is not None:
            tokens = torch.where(masks.unsqueeze(-1), self.mask_token.to(tokens.dtype).unsqueeze(0), tokens)
        tokens = torch.cat((self.cls_token.expand(b, -1, -1), tokens), dim=1)
        tokens = tokens + self._pos_embed_for(h // self.patch_size, w // self.patch_size).to(tokens.dtype)
        if self.register_tokens is not None:
            tokens = torch.cat((tokens[:, :1], self.register_tokens.expand(b, -1, -1), tokens[:, 1:]), dim=1)
        return tokens

    def _pos_embed_for(self, grid_h: int, grid_w: int) -> Tensor:
        """Position embeddings for a ``grid_h x grid_w`` input, ``(1, 1 + grid_h * grid_w, D)``.

        The weights are frozen, so the bicubic resampling (one more multi-threaded kernel per
        forward, slow on a contended CPU) is cached per grid; an entry is dropped as soon as
        ``pos_embed`` changes (new storage after ``to()`` / ``load_state_dict(assign=True)``, or
        an in-place write, which bumps its version counter). Nothing is cached while
        ``pos_embed`` requires grad or inside inference mode.
        """
        pe = self.pos_embed

        def compute() -> Tensor:
            return interpolate_pos_embed(
                pe, grid_h, grid_w, offset=self.arch.interpolate_offset, antialias=self.arch.interpolate_antialias
            )

        if pe.requires_grad or pe.is_meta or torch.is_inference_mode_enabled() or pe.is_inference():
            return compute()  # trainable table, nothing to cache, or tensors that must not outlive inference mode
        stamp = (pe.data_ptr(), pe._version, pe.device, pe.dtype)
        hit = self._pos_cache.get((grid_h, grid_w))
        if hit is not None and hit[0] == stamp:
            return hit[1]
        if len(self._pos_cache) >= 8:
            self._pos_cache.clear()
        # Outside autocast, so the cached table does not depend on the context that first asked for it.
        with torch.no_grad(), torch.autocast(pe.device.type, enabled=False):
            value = compute()
        self._pos_cache[(grid_h, grid_w)] = (stamp, value)
        return value

    def forward_features(self, x: Tensor, masks: Tensor | None = None) -> dict[str, Tensor | None]:
        """Official-style outputs for normalised ``x`` ``(B, 3, H, W)``.

        Returns ``x_norm_clstoken`` ``(B, D)``, ``x_norm_regtokens`` ``(B, R, D)``,
        ``x_norm_patchtokens`` ``(B, N, D)``, ``x_prenorm`` ``(B, 1 + R + N, D)`` and ``masks``
        (the optional boolean ``(B, N)`` mask whose patches were replaced by ``mask_token``).
        """
        x = self._check_float_input(x)
        tokens = self.prepare_tokens(x, masks)
        for blk in self.blocks[: self.readout_layers]:
            tokens = blk(tokens)
        normed = self.norm(tokens)
        r = self.num_register_tokens
        return {
            "x_norm_clstoken": normed[:, 0],
            "x_norm_regtokens": normed[:, 1 : r + 1],
            "x_norm_patchtokens": normed[:, r + 1 :],
            "x_prenorm": tokens,
            "masks": masks,
        }

    def patch_tokens(self, x: Tensor, *, batch_size: int | None = None) -> Tensor:
        """Normalised float ``(B, 3, H, W)`` -> final-norm patch tokens ``(B, N, D)``, N = (H/14)(W/14).

        Equals the official ``forward_features(x)["x_norm_patchtokens"]``. ``x`` is moved to the
        encoder's device and dtype. ``batch_size`` bounds how many images run at once.
        """
        x = self._check_float_input(x)
        if batch_size is not None and batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if batch_size is None or x.shape[0] <= batch_size:
            return self.forward_features(x)["x_norm_patchtokens"]
        return torch.cat([self.forward_features(c)["x_norm_patchtokens"] for c in x.split(batch_size)], dim=0)

    def forward(self, x: Tensor) -> Tensor:
        """Same as :meth:`patch_tokens` (unlike the official module, whose forward returns the cls token)."""
        return self.patch_tokens(x)

    # ---------------------------------------------------------------- images

    def preprocess(self, images: np.ndarray | Tensor) -> Tensor:
        """uint8 ``(B, H, W, 3)`` -> normalised float ``(B, 3, S, S)`` on the encoder's device, S = image_size.

        Non-square images are centre-cropped to a square first (as DINO-WM's resize + centre
        crop); then bilinear resize with antialiasing, scale to [0, 1], normalise with mean 0.5
        and std 0.5.
        """
        x = crop_and_resize(images, self.image_size, self.device)
        x = (x / 255.0 - IMAGE_MEAN) / IMAGE_STD
        return x.to(self.dtype)

    @torch.no_grad()
    def encode_images(self, images: np.ndarray | Tensor, *, batch_size: int = 64) -> Tensor:
        """uint8 ``(B, H, W, 3)`` images of any size -> float32 patch tokens ``(B, N, D)``.

        Runs :meth:`preprocess` then :meth:`patch_tokens` in chunks of ``batch_size`` images so
        memory stays bounded for large batches. Output lives on the encoder's device.
        """
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        images = _as_uint8_images(images)
        if images.shape[0] == 0:
            return torch.zeros(0, self.num_patches, self.embed_dim, device=self.device)
        out = [self.patch_tokens(self.preprocess(chunk)).float() for chunk in images.split(batch_size)]
        return torch.cat(out, dim=0)


def crop_and_resize(images: np.ndarray | Tensor, image_size: int, device: torch.device) -> Tensor:
    """uint8 ``(B, H, W, 3)`` -> float32 ``(B, 3, S, S)`` in grey levels on ``device``: the centre
    square (DINO-WM's resize + centre crop), then bilinear resize with antialiasing to S."""
    images = _as_uint8_images(images)
    x = images.to(device).permute(0, 3, 1, 2).to(torch.float32)
    h, w = x.shape[-2:]
    if h != w:
        side = min(h, w)
        top, left = (h - side) // 2, (w - side) // 2
        x = x[:, :, top : top + side, left : left + side]
    if x.shape[-1] != image_size:
        x = F.interpolate(x, size=(image_size, image_size), mode="bilinear", antialias=True, align_corners=False)
    return x


def _as_uint8_images(images: np.ndarray | Tensor) -> Tensor:
    """Validate uint8 ``(B, H, W, 3)`` images (numpy or tensor) and return them as a tensor."""
    if isinstance(images, np.ndarray):
        if images.dtype != np.uint8:
            raise ValueError(f"expected uint8 images (B, H, W, 3), got numpy dtype {images.dtype}")
        tensor = torch.from_numpy(np.ascontiguousarray(images))
    elif isinstance(images, Tensor):
        if images.dtype != torch.uint8:
            raise ValueError(
                f"expected uint8 images (B, H, W, 3), got dtype {images.dtype}; "
                "use patch_tokens() for normalised float input"
            )
        tensor = images
    else:
        raise ValueError(f"expected uint8 images (B, H, W, 3) as a numpy array or tensor, got {type(images).__name__}")
    if tensor.ndim != 4:
        hint = " (add a batch axis: images[None])" if tensor.ndim == 3 else ""
        raise ValueError(f"expected images of rank 4 (B, H, W, 3), got shape {tuple(tensor.shape)}{hint}")
    if tensor.shape[-1] != 3:
        raise ValueError(f"expected 3 channels last (B, H, W, 3), got shape {tuple(tensor.shape)}")
    if tensor.shape[1] == 0 or tensor.shape[2] == 0:
        raise ValueError(f"images must have a positive height and width, got shape {tuple(tensor.shape)}")
    return tensor
