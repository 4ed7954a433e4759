"""Frozen DINOv2 image encoders: uint8 images -> patch tokens ``(B, N, D)``.

The DINOv2 ViT family (``dinov2_vit{s,b,l,g}14`` and their ``_reg4`` variants with four
register tokens, plus the project-only ``dinov2_tiny`` for tests) written in the project,
with state-dict keys and shapes equal to the official checkpoints so those load strictly;
and ``resnet18`` (:mod:`wmvae.encoders.resnet`), the paper's backbone ablation, loaded by the
same :func:`load`.

Example::

    enc = load("dinov2_vits14")                  # hub cache, else download; frozen, eval
    z = enc.encode_images(frames)                # uint8 (B, H, W, 3) -> (B, 256, 384) at 224 px
    enc.weights_source, enc.weights_sha256       # provenance recorded in checkpoints

Public API: :func:`load`, :class:`DinoV2Encoder`, :func:`state_dict_sha256`,
:func:`list_encoders`, :func:`official_state_dict_shapes`, :func:`build_encoder` and the
per-name builders, :data:`ARCHITECTURES` / :class:`EncoderArch`, and the errors
:class:`EncoderWeightsNotFound` / :class:`EncoderWeightsMismatch`.
"""

from .api import (
    build_encoder,
    dinov2_tiny,
    dinov2_vitb14,
    dinov2_vitb14_reg4,
    dinov2_vitg14,
    dinov2_vitg14_reg4,
    dinov2_vitl14,
    dinov2_vitl14_reg4,
    dinov2_vits14,
    dinov2_vits14_reg4,
    load,
)
from .architectures import ARCHITECTURES, EncoderArch, get_arch, list_encoders, official_state_dict_shapes
from .model import IMAGE_MEAN, IMAGE_STD, DinoV2Encoder
from .resnet import RESNETS, ResNetEncoder
from .weights import EncoderWeightsMismatch, EncoderWeightsNotFound, hub_cache_path, state_dict_sha256

__all__ = [
    "ARCHITECTURES",
    "DinoV2Encoder",
    "EncoderArch",
    "EncoderWeightsMismatch",
    "EncoderWeightsNotFound",
    "IMAGE_MEAN",
    "IMAGE_STD",
    "build_encoder",
    "dinov2_tiny",
    "dinov2_vitb14",
    "dinov2_vitb14_reg4",
    "dinov2_vitg14",
    "dinov2_vitg14_reg4",
    "dinov2_vitl14",
    "dinov2_vitl14_reg4",
    "dinov2_vits14",
    "dinov2_vits14_reg4",
    "get_arch",
    "hub_cache_path",
    "list_encoders",
    "load",
    "RESNETS",
    "ResNetEncoder",
    "official_state_dict_shapes",
    "state_dict_sha256",
]
