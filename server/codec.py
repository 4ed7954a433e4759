"""Bytes on the wire <-> arrays: images (PNG / JPEG) and float32 tensors.

Both transports decode through these functions, so a bad input gets the same message on
HTTP and gRPC. Every check that can be made before allocating memory is made first: an
image's dimensions are read from its header before its pixels are decoded, and a tensor's
byte count is compared with its shape before it is viewed.
"""

from __future__ import annotations

import base64
import binascii
import io
import math
import warnings
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from PIL import Image

from server.errors import InvalidArgument
from server.settings import Limits

IMAGE_FORMATS = ("PNG", "JPEG")
MAX_TENSOR_DIMS = 4
REDUCIBLE_MODES = ("L", "LA", "RGB", "RGBA", "I", "F")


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
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise InvalidArgument(field, f"is not valid base64 ({exc})") from None


def b64encode(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def decode_image(data: bytes, field: str, limits: Limits, target_side: int | None = None) -> np.ndarray:
    """PNG or JPEG bytes -> uint8 (H, W, 3) RGB; raises InvalidArgument naming ``field``.

    With ``target_side`` (the encoder's input size), an image much larger than it is
    decoded at reduced size, still at least twice the target per side: JPEG by DCT scaling
    while decoding (``draft``), PNG by an integer box reduction right after. A 4096 x 4096
    image for a 112 px encoder then leaves the decoder as 256 x 256 instead of 48 MiB of
    pixels, which the encoder's float32 preprocessing would quadruple.
    """
    if not data:
        raise InvalidArgument(field, "is empty: expected the bytes of a PNG or JPEG image")
    try:
        # Decompression bombs: PIL warns above Image.MAX_IMAGE_PIXELS and raises above twice
        # that; both become errors here, on top of the stricter header check below.
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data), formats=IMAGE_FORMATS) as img:
                width, height = img.size  # from the header: nothing decoded yet
                _check_image_size(width, height, field, limits)
                rgb = _decode_reduced(img, target_side)
    except InvalidArgument:
        raise
    except Image.UnidentifiedImageError:
        raise InvalidArgument(field, "is not a PNG or JPEG image") from None
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
        raise InvalidArgument(field, f"image refused as a decompression bomb: {exc}") from None
    except Exception as exc:  # PIL raises many types (OSError, SyntaxError, ValueError, ...) on junk
        raise InvalidArgument(field, f"is not a decodable PNG or JPEG image ({type(exc).__name__}: {exc})") from None
    return np.array(rgb, dtype=np.uint8)  # a writable copy (torch warns on read-only arrays)


def _decode_reduced(img: Image.Image, target_side: int | None) -> Image.Image:
    """Decode ``img`` as RGB, at reduced size when it is at least 4x ``target_side`` per side."""
    if target_side and img.format == "JPEG":
        img.draft("RGB", (2 * target_side, 2 * target_side))  # scale 1/2 .. 1/8, never below the request
    img.load()
    factor = min(img.size) // (2 * target_side) if target_side else 1
    if factor >= 2:
        if img.mode not in REDUCIBLE_MODES:
            img = img.convert("RGBA" if "A" in img.getbands() or "transparency" in img.info else "RGB")
        img = img.reduce(factor)
    return img if img.mode == "RGB" else img.convert("RGB")


def _check_image_size(width: int, height: int, field: str, limits: Limits) -> None:
    if width < 1 or height < 1:
        raise InvalidArgument(field, f"image has no pixels ({width} x {height})")
    if max(width, height) > limits.max_image_side or width * height > limits.max_image_pixels:
        raise InvalidArgument(
            field,
            f"image of {width} x {height} px is too large (at most {limits.max_image_side} px per side "
            f"and {limits.max_image_pixels} px in all)",
        )


def encode_png(image: np.ndarray) -> bytes:
    """uint8 (H, W, 3) -> PNG bytes."""
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8), mode="RGB").save(buffer, format="PNG")
    return buffer.getvalue()


def decode_tensor(data: bytes, shape: Sequence[int], field: str, dtype: str = "float32") -> np.ndarray:
    """Little-endian float32 bytes + shape -> a float32 array; raises InvalidArgument naming ``field``."""
    if dtype not in ("", "float32"):
        raise InvalidArgument(f"{field}.dtype", f"must be 'float32', got {dtype!r}")
    shape = [int(v) for v in shape]
    if not 1 <= len(shape) <= MAX_TENSOR_DIMS or any(v < 1 for v in shape):
        raise InvalidArgument(f"{field}.shape", f"must be 1 to {MAX_TENSOR_DIMS} positive sizes, got {shape}")
    count = math.prod(shape)
    if len(data) != 4 * count:
        raise InvalidArgument(
            f"{field}.data", f"holds {len(data)} bytes, but shape {shape} needs {4 * count} (float32, little-endian)"
        )
    array = np.frombuffer(data, dtype="<f4").reshape(shape).astype(np.float32)
    if not np.isfinite(array).all():
        raise InvalidArgument(field, "contains NaN or infinite values")
    return array


def encode_tensor(array: np.ndarray) -> tuple[bytes, list[int]]:
    """An array -> (little-endian float32 bytes in C order, shape)."""
    array = np.ascontiguousarray(array, dtype="<f4")
    return array.tobytes(), [int(v) for v in array.shape]


def check_count(field: str, count: int, limit: int) -> None:
    """At most ``limit`` items in the list ``field``."""
    if count > limit:
        raise InvalidArgument(field, f"at most {limit} items per request, got {count}")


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
