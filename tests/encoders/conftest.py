"""Shared fixtures of the encoder tests: random official-layout state dicts and tiny models."""

from __future__ import annotations

from typing import Callable

import pytest
import torch

import wmvae.encoders as enc


def random_official_state_dict(name: str, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random tensors in ``name``'s official layout; every entry (biases, norms, gammas) is perturbed
    so that a wrong wiring anywhere changes the outputs."""
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for key, shape in enc.official_state_dict_shapes(name).items():
        t = torch.randn(shape, generator=g)
        if key.endswith("norm1.weight") or key.endswith("norm2.weight") or key == "norm.weight":
            t = 1.0 + 0.2 * t
        elif key.endswith("gamma"):
            t = 0.5 + 0.2 * t
        elif key in ("cls_token", "pos_embed", "register_tokens", "mask_token"):
            t = 0.5 * t
        else:
            t = 0.05 * t
        sd[key] = t
    return sd


@pytest.fixture
def official_state_dict() -> Callable[..., dict[str, torch.Tensor]]:
    return random_official_state_dict


@pytest.fixture(scope="module")
def tiny() -> enc.DinoV2Encoder:
    return enc.load("dinov2_tiny", weights="random", image_size=56, seed=0)
