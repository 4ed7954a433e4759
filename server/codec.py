"""Bytes on the wire <-> arrays, for the server: the shared encodings of ``protos.codec``
with the server's limits, and their errors as ``InvalidArgument`` naming the field.

Both transports decode through these functions, so a bad input gets the same message on
HTTP and gRPC.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from protos import codec as wire
from server.errors import InvalidArgument
from server.settings import Limits

MAX_TENSOR_DIMS = 4


@dataclass(frozen=True)
class Observation:
    """One observation on the way in: an image (encoded or decoded) or a latent.

    The engine turns images into the encoder's input (``pixels``) when the request is
    submitted, so that a queued request holds S x S pixels, not the image it arrived with.
    """

    field: str
    """The wire field it came from (``start_image``, ``goal_latent``, ...), for messages."""
    image_bytes: bytes | None = None
    """PNG or JPEG file bytes, not decoded yet."""
    image: np.ndarray | None = None
    """uint8 (H_img, W_img, 3), already decoded."""
    latent: np.ndarray | None = None
    """float32 (N, D), or (H, N, D) for a start history."""
    pixels: Any = None
    """The encoder's normalised input (3, S, S) (a torch tensor; set by the engine)."""


@dataclass(frozen=True)
class WireTensor:
    """A tensor as it travels: raw bytes (little-endian float32), shape, dtype name."""

    data: bytes
    shape: Sequence[int]
    dtype: str = "float32"


def decode_observation(prefix: str, image: bytes | None, latent: WireTensor | None) -> Observation:
    """``<prefix>_image`` or ``<prefix>_latent`` (exactly one) -> an Observation (images stay encoded)."""
    if (image is None) == (latent is None):
        raise InvalidArgument(f"{prefix}_image", f"give exactly one of {prefix}_image or {prefix}_latent")
    if image is not None:
        return Observation(f"{prefix}_image", image_bytes=image)  # decoded by the engine
    field = f"{prefix}_latent"
    return Observation(field, latent=decode_tensor(latent.data, latent.shape, field, latent.dtype))


def b64decode(text: str, field: str) -> bytes:
    """Standard base64 (padding required, no line breaks) -> bytes; InvalidArgument naming ``field``."""
    try:
        return wire.b64decode(text)
    except ValueError as exc:
        raise InvalidArgument(field, str(exc)) from None


def decode_image(data: bytes, field: str, limits: Limits, target_side: int | None = None) -> np.ndarray:
    """PNG or JPEG bytes -> uint8 (H, W, 3) RGB within ``limits``; raises InvalidArgument naming ``field``.

    With ``target_side`` (the encoder's input size), a much larger image is decoded at
    reduced size (``protos.codec.decode_image``), so that the encoder's float32
    preprocessing never sees a 48 MiB 4096^2 frame.
    """
    try:
        return wire.decode_image(
            data, max_side=limits.max_image_side, max_pixels=limits.max_image_pixels, target_side=target_side
        )
    except ValueError as exc:
        raise InvalidArgument(field, str(exc)) from None


def decode_tensor(data: bytes, shape: Sequence[int], field: str, dtype: str = "float32") -> np.ndarray:
    """Little-endian float32 bytes + shape -> a finite float32 array; raises InvalidArgument naming ``field``."""
    if dtype not in ("", "float32"):
        raise InvalidArgument(f"{field}.dtype", f"must be 'float32', got {dtype!r}")
    shape = [int(v) for v in shape]
    if not 1 <= len(shape) <= MAX_TENSOR_DIMS or any(v < 1 for v in shape):
        raise InvalidArgument(f"{field}.shape", f"must be 1 to {MAX_TENSOR_DIMS} positive sizes, got {shape}")
    try:
        array = wire.decode_tensor(data, shape)
    except ValueError as exc:
        raise InvalidArgument(f"{field}.data", str(exc)) from None
    if not np.isfinite(array).all():
        raise InvalidArgument(field, "contains NaN or infinite values")
    return array


def check_count(field: str, count: int, limit: int) -> None:
    """At most ``limit`` items in the list ``field``."""
    if count > limit:
        raise InvalidArgument(field, f"at most {limit} items per request, got {count}")


def check_stack(values: np.ndarray, field: str, columns: int, max_rows: int, max_count: int) -> np.ndarray:
    """An (E, T, columns) array of finite numbers with 1 <= E <= max_count and 1 <= T <= max_rows, as float32."""
    values = np.asarray(values, dtype=np.float32)
    if values.ndim != 3 or values.shape[2] != columns or not 1 <= values.shape[1] <= max_rows:
        raise InvalidArgument(
            field, f"must be (E, T, A) with 1 <= T <= {max_rows} and A = {columns}, got shape {list(values.shape)}"
        )
    if not 1 <= values.shape[0] <= max_count:
        raise InvalidArgument(field, f"must hold 1 to {max_count} trajectories (samples - 1), got {values.shape[0]}")
    if not np.isfinite(values).all():
        raise InvalidArgument(field, "contains NaN or infinite values")
    return values


def check_matrix(values: np.ndarray, field: str, columns: int, max_rows: int) -> np.ndarray:
    """A (T, columns) array of finite numbers with 1 <= T <= max_rows, as float32."""
    values = np.asarray(values, dtype=np.float32)
    if values.ndim != 2 or values.shape[1] != columns or not 1 <= values.shape[0] <= max_rows:
        raise InvalidArgument(
            field, f"must be (T, A) with 1 <= T <= {max_rows} and A = {columns}, got shape {list(values.shape)}"
        )
    if not np.isfinite(values).all():
        raise InvalidArgument(field, "contains NaN or infinite values")
    return values
