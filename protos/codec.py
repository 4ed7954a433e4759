"""The wire's byte encodings, defined once for the server and the client.

Images travel as PNG or JPEG file bytes (the client sends PNG: lossless, so the server
encodes exactly the pixels the simulator rendered); tensors as little-endian float32 bytes
with a shape; both as standard base64 inside JSON. numpy + Pillow only, so the client needs
no torch.

Every function raises ``ValueError`` with a message that reads after a field name
(``"start_image: is not a PNG or JPEG image"``); each side turns it into its own error: the
server's ``InvalidArgument`` (HTTP 400 / gRPC INVALID_ARGUMENT), the client's ``ProtocolError``.
Checks that can be made before memory is allocated come first: an image's size is read from
its header before its pixels are decoded, a tensor's byte count is compared with its shape
before it is viewed.
"""

from __future__ import annotations

import base64
import binascii
import io
import math
import warnings
from typing import Sequence

import numpy as np
from PIL import Image

IMAGE_FORMATS = ("PNG", "JPEG")
TENSOR_DTYPE = "<f4"
"""Tensors on the wire: float32, little-endian, C order."""
REDUCIBLE_MODES = ("L", "LA", "RGB", "RGBA", "I", "F")
"""Pillow modes that ``Image.reduce`` takes; others are converted first."""


def b64encode(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def b64decode(text: str) -> bytes:
    """Standard base64 (padding required, no line breaks) -> bytes."""
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, TypeError, ValueError) as exc:
        raise ValueError(f"is not valid base64 ({exc})") from None


def encode_png(image: np.ndarray) -> bytes:
    """uint8 (H, W, 3) -> PNG bytes (compress level 1: the wire is local, CPU time is not)."""
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8), mode="RGB").save(buffer, format="PNG", compress_level=1)
    return buffer.getvalue()


def decode_image(
    data: bytes, *, max_side: int | None = None, max_pixels: int | None = None, target_side: int | None = None
) -> np.ndarray:
    """PNG or JPEG bytes -> a writable uint8 (H, W, 3) RGB array.

    ``max_side`` and ``max_pixels`` are checked on the header, before any pixel is decoded.
    With ``target_side`` (the size the image is for), an image at least 4x larger per side is
    decoded at reduced size, still at least twice the target per side: JPEG by DCT scaling
    while decoding (``draft``), PNG by an integer box reduction right after. A 4096 x 4096
    image for a 112 px encoder then leaves the decoder as 256 x 256 instead of 48 MiB of pixels.
    """
    if not data:
        raise ValueError("is empty: expected the bytes of a PNG or JPEG image")
    try:
        # Decompression bombs: PIL warns above Image.MAX_IMAGE_PIXELS and raises above twice
        # that; both become errors here, on top of the stricter header check.
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data), formats=IMAGE_FORMATS) as img:
                width, height = img.size  # from the header: nothing decoded yet
                _check_image_size(width, height, max_side, max_pixels)
                rgb = _decode_reduced(img, target_side)
    except _ImageTooLarge as exc:
        raise ValueError(str(exc)) from None
    except Image.UnidentifiedImageError:
        raise ValueError("is not a PNG or JPEG image") from None
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
        raise ValueError(f"image refused as a decompression bomb: {exc}") from None
    except Exception as exc:  # PIL raises many types (OSError, SyntaxError, ValueError, ...) on junk
        raise ValueError(f"is not a decodable PNG or JPEG image ({type(exc).__name__}: {exc})") from None
    return np.array(rgb, dtype=np.uint8)  # a writable copy (torch warns on read-only arrays)


class _ImageTooLarge(Exception):
    """Raised inside ``decode_image``'s try block so that the broad handler does not reword it."""


def _check_image_size(width: int, height: int, max_side: int | None, max_pixels: int | None) -> None:
    if width < 1 or height < 1:
        raise _ImageTooLarge(f"image has no pixels ({width} x {height})")
    too_wide = max_side is not None and max(width, height) > max_side
    too_many = max_pixels is not None and width * height > max_pixels
    if too_wide or too_many:
        raise _ImageTooLarge(
            f"image of {width} x {height} px is too large (at most {max_side} px per side "
            f"and {max_pixels} px in all)"
        )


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


def encode_tensor(array: np.ndarray) -> tuple[bytes, list[int]]:
    """An array -> (little-endian float32 bytes in C order, shape)."""
    array = np.ascontiguousarray(array, dtype=TENSOR_DTYPE)
    return array.tobytes(), [int(v) for v in array.shape]


def decode_tensor(data: bytes, shape: Sequence[int]) -> np.ndarray:
    """Little-endian float32 bytes + shape -> a float32 array in native byte order."""
    shape = [int(v) for v in shape]
    expected = 4 * math.prod(shape)
    if len(data) != expected:
        raise ValueError(f"holds {len(data)} bytes, but shape {shape} needs {expected} (float32, little-endian)")
    return np.frombuffer(data, dtype=TENSOR_DTYPE).reshape(shape).astype(np.float32)
