"""Where encoder weights come from, how they are checked, and how they are identified.

Sources for ``weights="official"``: the torch hub cache
(``torch.hub.get_dir()/checkpoints/<name>_pretrain.pth``, so ``$TORCH_HOME`` is honoured),
then a download of the official checkpoint into that cache. ``weights=<path>`` reads that
file only (``.pth`` via ``torch.load(weights_only=True)`` or ``.safetensors``).

:func:`state_dict_sha256` identifies a set of weights independently of the file format and
of the storage dtype of floating tensors.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from .architectures import ARCHITECTURES, EncoderArch, official_state_dict_shapes

logger = logging.getLogger(__name__)


class EncoderWeightsNotFound(FileNotFoundError):
    """No source could provide the encoder weights."""


class EncoderWeightsMismatch(ValueError):
    """A weights file does not have the keys and shapes of the requested architecture."""


def state_dict_sha256(state_dict: Mapping[str, torch.Tensor]) -> str:
    """Hex sha256 of a state dict, independent of file format and key order.

    For every key in sorted order the hash takes the key, the dtype, the shape and the raw
    little-endian bytes. Floating tensors are hashed as float32 (dtype recorded as float32),
    so a float16 file and its exact float32 upcast hash alike; integer and bool tensors keep
    their own dtype.
    """
    h = hashlib.sha256()
    for key in sorted(state_dict):
        t = state_dict[key]
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"state dict entry {key!r} is a {type(t).__name__}, not a tensor")
        if t.is_meta:
            raise ValueError(f"state dict entry {key!r} is on the meta device and has no data to hash")
        t = t.detach().cpu()
        if t.is_floating_point():
            t = t.to(torch.float32)
        arr = t.contiguous().numpy()
        arr = arr.astype(arr.dtype.newbyteorder("<"), copy=False)
        h.update(key.encode("utf-8"))
        h.update(b"\0")
        h.update(str(arr.dtype.name).encode("ascii"))
        h.update(b"\0")
        h.update(repr(tuple(arr.shape)).encode("ascii"))
        h.update(b"\0")
        h.update(np.ascontiguousarray(arr).data)  # a buffer view: no copy of multi-GB weights
    return h.hexdigest()


def hub_cache_path(arch: EncoderArch) -> Path:
    """Where torch hub keeps ``arch``'s official checkpoint (honours ``$TORCH_HOME``)."""
    return Path(torch.hub.get_dir()) / "checkpoints" / arch.checkpoint_filename


def read_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Tensors of a ``.safetensors`` or ``.pth`` file, on the CPU (no arbitrary unpickling)."""
    path = Path(path)
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return dict(load_file(str(path), device="cpu"))
    # Not memory-mapped: tensors adopted by the model must not change if the file is rewritten later.
    obj = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(obj, Mapping):
        raise EncoderWeightsMismatch(
            f"{path}: expected a state dict (a mapping of names to tensors), got {type(obj).__name__}"
        )
    bad = [k for k, v in obj.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise EncoderWeightsMismatch(f"{path}: expected a plain state dict of tensors; non-tensor entries: {bad[:5]}")
    return dict(obj)


def check_state_dict(
    state_dict: Mapping[str, torch.Tensor],
    expected: Mapping[str, tuple[int, ...]],
    *,
    name: str,
    source: str,
) -> None:
    """Raise :class:`EncoderWeightsMismatch` naming the first differing keys unless keys and shapes match."""
    missing = [k for k in expected if k not in state_dict]
    unexpected = [k for k in state_dict if k not in expected]
    wrong = [
        f"{k}: file {tuple(state_dict[k].shape)} vs {name} {tuple(shape)}"
        for k, shape in expected.items()
        if k in state_dict and tuple(state_dict[k].shape) != tuple(shape)
    ]
    if not (missing or unexpected or wrong):
        return
    parts = []
    if missing:
        parts.append(f"missing keys ({len(missing)}): {missing[:5]}")
    if unexpected:
        parts.append(f"unexpected keys ({len(unexpected)}): {unexpected[:5]}")
    if wrong:
        parts.append(f"shape mismatches ({len(wrong)}): {wrong[:5]}")
    fits = _matching_architectures(state_dict)
    hint = f" (the file looks like {' / '.join(fits)})" if fits else ""
    raise EncoderWeightsMismatch(f"weights from {source} do not fit {name}{hint}: " + "; ".join(parts))


def _matching_architectures(state_dict: Mapping[str, torch.Tensor]) -> list[str]:
    """Registered architectures whose official layout the state dict has exactly."""
    found = []
    for arch_name in ARCHITECTURES:
        shapes = official_state_dict_shapes(arch_name)
        if len(shapes) == len(state_dict) and all(
            k in state_dict and tuple(state_dict[k].shape) == s for k, s in shapes.items()
        ):
            found.append(arch_name)
    return found


def _download(url: str, dst: Path) -> None:
    """Download ``url`` to ``dst`` (atomically: torch hub writes a temp file and renames it)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    torch.hub.download_url_to_file(url, str(dst), progress=False)


def resolve_official(arch: EncoderArch) -> tuple[dict[str, torch.Tensor], str]:
    """Official weights of ``arch`` from the hub cache, else downloaded into it.

    Returns ``(state_dict, source)`` with source ``'torch hub cache: <path>'`` or
    ``'download: <url>'``. Raises :class:`EncoderWeightsNotFound` naming every place tried.
    """
    if not arch.has_official_weights:
        raise EncoderWeightsNotFound(
            f"{arch.name} has no official weights; use weights='random' (seeded init) or a path to a weights file"
        )
    cached = hub_cache_path(arch)
    if cached.is_file():
        logger.info("loading %s from the torch hub cache %s", arch.name, cached)
        return read_state_dict(cached), f"torch hub cache: {cached}"
    url = arch.official_url
    assert url is not None
    try:
        logger.info("downloading %s from %s", arch.name, url)
        _download(url, cached)
    except Exception as exc:  # offline machines fail in many ways (DNS, proxy, HTTP errors)
        raise EncoderWeightsNotFound(
            f"no weights for {arch.name}. Tried, in order: "
            f"(1) an explicit weights file: none given (pass weights='<file.pth|file.safetensors>'); "
            f"(2) the torch hub cache: {cached} (not found; set TORCH_HOME to use another cache); "
            f"(3) download: {url} (failed: {type(exc).__name__}: {exc}). "
            "For offline work without a checkpoint use weights='random' (a seeded random init, not pretrained)."
        ) from exc
    return read_state_dict(cached), f"download: {url}"
