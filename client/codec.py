"""Array codecs of the wire format, for the client: ``protos.codec`` (the one definition of
PNG images and little-endian float32 latents that the server uses too) with the client's
checks on what it sends and its errors (``ProtocolError``) on what it receives.

Latents travel in JSON as ``{data: base64 of little-endian float32, shape: [...]}``.
Plain numpy + Pillow, so the client needs no torch.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from client.errors import ProtocolError
from protos import codec as wire
from protos.codec import b64encode

__all__ = [
    "as_array", "as_bytes", "b64decode", "b64encode", "check_image", "decode_image", "encode_png",
    "latent_from_bytes", "latent_from_json", "latent_to_bytes", "latent_to_json",
]


def check_image(image: np.ndarray, name: str = "image") -> np.ndarray:
    """A uint8 (H, W, 3) array, or ValueError naming what is wrong."""
    arr = np.asarray(image)
    if arr.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8 (H, W, 3), got dtype {arr.dtype}")
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"{name} must be uint8 (H, W, 3), got shape {arr.shape}")
    return np.ascontiguousarray(arr)


def encode_png(image: np.ndarray) -> bytes:
    """uint8 (H, W, 3) -> PNG bytes; ValueError for any other array."""
    return wire.encode_png(check_image(image))


def decode_image(data: bytes) -> np.ndarray:
    """PNG / JPEG bytes from the server -> uint8 (H, W, 3)."""
    try:
        return wire.decode_image(data)
    except ValueError as exc:
        raise ProtocolError(f"the server sent an image that could not be decoded: {exc}") from None


def b64decode(text: str, what: str = "field") -> bytes:
    try:
        return wire.b64decode(text)
    except ValueError as exc:
        raise ProtocolError(f"{what} {exc}") from None


def latent_to_bytes(latent: np.ndarray) -> tuple[bytes, list[int]]:
    """Any finite float array -> (little-endian float32 bytes, shape); ValueError otherwise."""
    arr = np.asarray(latent)
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"a latent must be a float array, got dtype {arr.dtype}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("a latent must be finite (no NaN or inf)")
    return wire.encode_tensor(arr)


def latent_from_bytes(data: bytes, shape: list[int] | tuple[int, ...], what: str = "latent") -> np.ndarray:
    """(little-endian float32 bytes, shape) -> float32 array in native byte order."""
    try:
        return wire.decode_tensor(data, shape)
    except ValueError as exc:
        raise ProtocolError(f"{what}: {exc}") from None


def latent_to_json(latent: np.ndarray) -> dict[str, Any]:
    """float array -> ``{"data": base64 LE float32, "shape": [...]}``."""
    data, shape = latent_to_bytes(latent)
    return {"data": b64encode(data), "shape": shape}


def latent_from_json(obj: Any, what: str = "latent") -> np.ndarray:
    """``{"data", "shape"}`` -> float32 array."""
    if not isinstance(obj, dict) or "data" not in obj or "shape" not in obj:
        raise ProtocolError(f"{what} must be an object with 'data' and 'shape', got {type(obj).__name__}")
    return latent_from_bytes(b64decode(obj["data"], what), obj["shape"], what)


def as_array(value: Any, what: str) -> np.ndarray:
    """An answer's tensor as float32: an array already, a ``{data, shape}`` object, or nested lists."""
    if isinstance(value, np.ndarray):
        return value.astype(np.float32, copy=False)
    if isinstance(value, dict):
        return latent_from_json(value, what)
    try:
        return np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        raise ProtocolError(f"{what} is neither a tensor object nor a nested list: {exc}") from exc


def as_bytes(value: Any, what: str) -> bytes:
    """An answer's bytes field: bytes (gRPC) or a base64 string (JSON)."""
    return value if isinstance(value, (bytes, bytearray)) else b64decode(value, what)
