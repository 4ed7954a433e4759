"""Building and loading frozen DINOv2 encoders.

:func:`load` is the entry point: it builds the architecture without allocating parameters
(``meta`` device), then fills it from the requested source, moves it to ``device`` / ``dtype``
and freezes it. :func:`build_encoder` and the per-name builders make a seeded random init.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import torch
from torch import nn

from .architectures import EncoderArch, get_arch
from .model import DinoV2Encoder
from .resnet import RESNETS, ResNetArch, ResNetEncoder
from .weights import (
    EncoderWeightsNotFound,
    check_state_dict,
    read_state_dict,
    resolve_official,
    state_dict_sha256,
)

logger = logging.getLogger(__name__)


def _check_dtype(dtype: torch.dtype) -> None:
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating torch.dtype, got {dtype!r}")


def _empty(name: str, image_size: int) -> DinoV2Encoder:
    """The architecture with parameters on the meta device (no memory, no init time)."""
    with torch.device("meta"):
        return DinoV2Encoder(get_arch(name), image_size=image_size)


@torch.no_grad()
def _init_random(model: DinoV2Encoder, generator: torch.Generator) -> None:
    """The official init scheme, driven by ``generator``, on CPU float32 parameters.

    Linear: truncated normal std 0.02, zero bias; patch conv: PyTorch's default (kaiming
    uniform); pos_embed: truncated normal std 0.02; cls and register tokens: normal std 1e-6;
    mask token zero; LayerNorm one/zero; LayerScale its init value.
    """
    nn.init.trunc_normal_(model.pos_embed, std=0.02, generator=generator)
    nn.init.normal_(model.cls_token, std=1e-6, generator=generator)
    if model.register_tokens is not None:
        nn.init.normal_(model.register_tokens, std=1e-6, generator=generator)
    nn.init.zeros_(model.mask_token)
    conv = model.patch_embed.proj
    nn.init.kaiming_uniform_(conv.weight, a=5**0.5, generator=generator)
    fan_in = conv.weight[0].numel()
    nn.init.uniform_(conv.bias, -(fan_in**-0.5), fan_in**-0.5, generator=generator)
    for module in model.modules():
        if isinstance(module, nn.Linear):
            nn.init.trunc_normal_(module.weight, std=0.02, generator=generator)
            nn.init.zeros_(module.bias)
        elif isinstance(module, nn.LayerNorm):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)
    for name, p in model.named_parameters():
        if name.endswith("gamma"):
            p.fill_(model.arch.layerscale_init)


def _finish(model: DinoV2Encoder, *, device: torch.device | str | None, dtype: torch.dtype) -> DinoV2Encoder:
    model = model.to(device=torch.device(device) if device is not None else torch.device("cpu"), dtype=dtype)
    return model.freeze()


def build_encoder(
    name: str,
    *,
    image_size: int = 224,
    seed: int = 0,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> DinoV2Encoder:
    """Architecture ``name`` with a seeded random init (the official scheme), frozen.

    The same ``seed`` gives the same weights on every call and every device (weights are drawn
    on the CPU in float32, then moved). With ``device='meta'`` nothing is allocated or
    initialised: useful to inspect keys and shapes. Logs a warning: these weights are NOT a
    pretrained DINOv2.
    """
    _check_dtype(dtype)
    model = _empty(name, image_size)
    model.weights_source = f"random(seed={seed})"
    model.is_random = True
    if device is not None and torch.device(device).type == "meta":
        return model.to(dtype=dtype).freeze()
    model = model.to_empty(device="cpu")
    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    _init_random(model, gen)
    model.weights_sha256 = state_dict_sha256(model.state_dict())
    logger.warning(
        "encoder %s uses RANDOM weights (seed=%d): this is NOT a pretrained DINOv2 and its features are "
        "meaningless for transfer; use weights='official' or a checkpoint file for real features",
        name,
        seed,
    )
    return _finish(model, device=device, dtype=dtype)


def _from_state_dict(
    name: str,
    state_dict: dict[str, torch.Tensor],
    *,
    source: str,
    image_size: int,
    device: torch.device | str | None,
    dtype: torch.dtype,
) -> DinoV2Encoder:
    return _finish(_adopt(_empty(name, image_size), state_dict, name=name, source=source), device=device, dtype=dtype)


def _adopt(model: nn.Module, state_dict: dict[str, torch.Tensor], *, name: str, source: str) -> nn.Module:
    """Fill a meta-device ``model`` with ``state_dict`` (keys and shapes checked) and record its provenance."""
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    check_state_dict(state_dict, expected, name=name, source=source)
    # The hash identifies the weights as stored, before any cast to the runtime dtype.
    sha = state_dict_sha256(state_dict)
    # assign=True adopts the loaded tensors instead of copying into meta tensors (no second copy).
    model.load_state_dict(state_dict, strict=True, assign=True)
    model.weights_source, model.weights_sha256, model.is_random = source, sha, False
    return model


def load(
    name: str,
    *,
    weights: str | os.PathLike = "official",
    image_size: int = 224,
    seed: int = 0,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> DinoV2Encoder:
    """A frozen encoder ``name`` (a DINOv2 of :func:`list_encoders`, or ``resnet18``) with weights from ``weights``.

    ``weights``:

    - ``"official"``: the torch hub cache ``<torch.hub.get_dir()>/checkpoints/<name>_pretrain.pth``,
      else a download of the official checkpoint into that cache. Raises
      :class:`EncoderWeightsNotFound` naming all places tried when neither works.
    - ``"random"``: seeded random init (``seed``), deterministic; NOT a pretrained DINOv2.
    - a path to a ``.pth`` or ``.safetensors`` state dict with the official keys and shapes.

    ``image_size`` is the square side :meth:`DinoV2Encoder.encode_images` resizes to; it must be
    a multiple of the patch size (14). For ``resnet18`` (:mod:`wmvae.encoders.resnet`) 'official'
    is torchvision's ImageNet checkpoint and a file must have torchvision's keys.
    """
    _check_dtype(dtype)
    if name in RESNETS:
        arch: EncoderArch | ResNetArch = RESNETS[name]
        if isinstance(weights, str) and weights == "random":
            return _random_resnet(name, image_size=image_size, seed=seed, device=device, dtype=dtype)
        with torch.device("meta"):
            empty: nn.Module = ResNetEncoder(RESNETS[name], image_size=image_size)
    else:
        arch = get_arch(name)
        if image_size <= 0 or image_size % arch.patch_size != 0:
            raise ValueError(f"image_size must be a positive multiple of {arch.patch_size}, got {image_size}")
        if isinstance(weights, str) and weights == "random":
            return build_encoder(name, image_size=image_size, seed=seed, device=device, dtype=dtype)
        empty = _empty(name, image_size)
    if isinstance(weights, str) and weights == "official":
        state_dict, source = resolve_official(arch)
    elif isinstance(weights, (str, os.PathLike)):
        state_dict, source = _weights_file(weights)
    else:
        raise ValueError(f"weights must be 'official', 'random' or a file path, got {weights!r}")
    return _finish(_adopt(empty, state_dict, name=name, source=source), device=device, dtype=dtype)


def _weights_file(weights: str | os.PathLike) -> tuple[dict[str, torch.Tensor], str]:
    """The state dict and source of a weights file (``weights`` other than 'official' / 'random')."""
    path = Path(weights).expanduser()
    if not path.is_file():
        raise EncoderWeightsNotFound(
            f"encoder weights file not found: {path} "
            "(weights must be 'official', 'random', or the path of a .pth / .safetensors state dict)"
        )
    path = path.resolve()
    return read_state_dict(path), str(path)


def _random_resnet(
    name: str, *, image_size: int, seed: int, device: torch.device | str | None, dtype: torch.dtype
) -> ResNetEncoder:
    """ResNet ``name`` with torchvision's init scheme driven by ``seed``, frozen: NOT pretrained."""
    model = ResNetEncoder(RESNETS[name], image_size=image_size)
    model.init_random(torch.Generator(device="cpu").manual_seed(int(seed)))
    model.weights_source, model.is_random = f"random(seed={seed})", True
    model.weights_sha256 = state_dict_sha256(model.state_dict())
    logger.warning("encoder %s uses RANDOM weights (seed=%d): this is NOT a pretrained ResNet", name, seed)
    return _finish(model, device=device, dtype=dtype)


def _builder(name: str):
    def build(
        *,
        image_size: int = 224,
        seed: int = 0,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> DinoV2Encoder:
        return build_encoder(name, image_size=image_size, seed=seed, device=device, dtype=dtype)

    build.__name__ = build.__qualname__ = name
    build.__doc__ = f"{name} with a seeded random init (see :func:`build_encoder`); use :func:`load` for real weights."
    return build


dinov2_vits14 = _builder("dinov2_vits14")
dinov2_vitb14 = _builder("dinov2_vitb14")
dinov2_vitl14 = _builder("dinov2_vitl14")
dinov2_vitg14 = _builder("dinov2_vitg14")
dinov2_vits14_reg4 = _builder("dinov2_vits14_reg4")
dinov2_vitb14_reg4 = _builder("dinov2_vitb14_reg4")
dinov2_vitl14_reg4 = _builder("dinov2_vitl14_reg4")
dinov2_vitg14_reg4 = _builder("dinov2_vitg14_reg4")
dinov2_tiny = _builder("dinov2_tiny")
