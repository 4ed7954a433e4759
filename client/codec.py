"""Array codecs of the wire format: PNG images and little-endian float32 latents.

Images travel as PNG (lossless, so the server encodes exactly the pixels the simulator
rendered); latents as ``{data: base64 of little-endian float32, shape: [...]}``. Both are
plain numpy + Pillow, so the client needs no torch.
"""

from __future__ import annotations

import base64
import io
from typing import Any

import numpy as np
from PIL import Image

from client.errors import ProtocolError


def check_image(image: np.ndarray, name: str = "image") -> np.ndarray:
    """A uint8 (H, W, 3) array, or ValueError naming what is wrong."""
    arr = np.asarray(image)
    if arr.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8 (H, W, 3), got dtype {arr.dtype}")
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"{name} must be uint8 (H, W, 3), got shape {arr.shape}")
    return np.ascontiguousarray(arr)


def encode_png(image: np.ndarray) -> bytes:
    """uint8 (H, W, 3) -> PNG bytes (compress_level 1: the wire is local, CPU time is not)."""
    buf = io.BytesIO()
    Image.fromarray(check_image(image), mode="RGB").save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def decode_image(data: bytes) -> np.ndarray:
    """PNG / JPEG bytes -> uint8 (H, W, 3)."""
    try:
        with Image.open(io.BytesIO(data)) as img:
            return np.asarray(img.convert("RGB"), dtype=np.uint8).copy()
    except (OSError, ValueError) as exc:
        raise ProtocolError(f"the server sent an image that could not be decoded: {exc}") from exc


def b64encode(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def b64decode(text: str, what: str = "field") -> bytes:
    try:
        return base64.b64decode(text, validate=True)
    except (ValueError, TypeError) as exc:
        raise ProtocolError(f"{what} is not valid base64: {exc}") from exc


def latent_to_bytes(latent: np.ndarray) -> tuple[bytes, list[int]]:
    """Any float array -> (little-endian float32 bytes, shape)."""
    arr = np.asarray(latent)
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"a latent must be a float array, got dtype {arr.dtype}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("a latent must be finite (no NaN or inf)")
    return np.ascontiguousarray(arr, dtype="<f4").tobytes(), [int(s) for s in arr.shape]


def latent_from_bytes(data: bytes, shape: list[int] | tuple[int, ...], what: str = "latent") -> np.ndarray:
    """(little-endian float32 bytes, shape) -> float32 array in native byte order."""
    shape = tuple(int(s) for s in shape)
    expected = int(np.prod(shape, dtype=np.int64)) * 4
    if len(data) != expected:
        raise ProtocolError(f"{what}: {len(data)} bytes do not hold float32 of shape {shape} ({expected} bytes)")
    return np.frombuffer(data, dtype="<f4").reshape(shape).astype(np.float32)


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
