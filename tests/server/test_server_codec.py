"""Decoding what arrives on the wire: images (with their size checked first) and float32 tensors."""

from __future__ import annotations

import numpy as np
import pytest

from protos.codec import encode_png, encode_tensor
from server.codec import WireTensor, decode_image, decode_observation, decode_tensor
from server.errors import InvalidArgument
from server.settings import Limits
from server_testkit import huge_png_header, jpeg_bytes, png_bytes

pytestmark = pytest.mark.unit
LIMITS = Limits()


@pytest.mark.parametrize("data", [png_bytes(1), jpeg_bytes(1), png_bytes(1, mode="RGBA"), png_bytes(1, mode="L")])
def test_png_and_jpeg_in_any_mode_decode_to_rgb(data):
    image = decode_image(data, "start_image", LIMITS)
    assert image.shape == (64, 64, 3) and image.dtype == np.uint8


def test_png_round_trips_exactly():
    image = np.random.default_rng(0).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    np.testing.assert_array_equal(decode_image(encode_png(image), "x", LIMITS), image)


@pytest.mark.parametrize(
    "data, words",
    [
        (b"", "empty"),
        (b"definitely not an image", "not a PNG or JPEG"),
        (png_bytes(2)[:60], "not a decodable"),  # truncated
        (b"GIF89a" + b"\x00" * 40, "not a PNG or JPEG"),  # a real format, but not one we take
    ],
)
def test_junk_bytes_name_the_field(data, words):
    with pytest.raises(InvalidArgument, match=words) as info:
        decode_image(data, "goal_image", LIMITS)
    assert info.value.field == "goal_image" and info.value.message.startswith("goal_image")


def test_oversized_header_is_refused_before_decoding():
    # 20000 x 20000: refused from the header (PIL's bomb guard or ours) without allocating 1.2 GB.
    with pytest.raises(InvalidArgument, match="too large|decompression bomb"):
        decode_image(huge_png_header(20000, 20000), "start_image", LIMITS)
    with pytest.raises(InvalidArgument, match="too large"):
        decode_image(huge_png_header(5000, 10), "start_image", LIMITS)  # one side over 4096 px
    with pytest.raises(InvalidArgument, match="too large"):
        decode_image(png_bytes(0, size=64), "start_image", Limits(max_image_pixels=1000))


def test_tensor_round_trip_and_errors():
    z = np.arange(12, dtype=np.float32).reshape(3, 4)
    data, shape = encode_tensor(z)
    np.testing.assert_array_equal(decode_tensor(data, shape, "latents"), z)
    with pytest.raises(InvalidArgument, match="needs 48"):
        decode_tensor(data[:-4], shape, "latents")
    with pytest.raises(InvalidArgument, match="dtype"):
        decode_tensor(data, shape, "latents", dtype="float64")
    with pytest.raises(InvalidArgument, match="positive sizes"):
        decode_tensor(b"", [0, 4], "latents")
    with pytest.raises(InvalidArgument, match="NaN"):
        decode_tensor(np.array([1.0, np.nan], "<f4").tobytes(), [2], "latents")


def test_observation_needs_exactly_one_of_image_and_latent():
    with pytest.raises(InvalidArgument, match="exactly one of start_image or start_latent"):
        decode_observation("start", None, None)
    latent = WireTensor(*encode_tensor(np.zeros((2, 2), np.float32)))
    with pytest.raises(InvalidArgument, match="exactly one"):
        decode_observation("start", png_bytes(0), latent)
    assert decode_observation("goal", None, latent).field == "goal_latent"
    assert decode_observation("goal", b"bytes", None).image_bytes == b"bytes"  # decoded later, by the engine


def _smooth_image(side: int) -> np.ndarray:
    """A smooth gradient: its downscaled versions agree whatever the filter."""
    ramp = np.linspace(0, 255, side, dtype=np.float32)
    return np.stack([ramp[None, :].repeat(side, 0), ramp[:, None].repeat(side, 1), np.full((side, side), 90.0)], -1).astype(np.uint8)


@pytest.mark.parametrize("fmt", ["PNG", "JPEG"])
def test_large_images_decode_at_reduced_size_but_at_least_twice_the_target(fmt):
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(_smooth_image(1024)).save(buf, format=fmt)
    full = decode_image(buf.getvalue(), "goal_image", LIMITS)
    reduced = decode_image(buf.getvalue(), "goal_image", LIMITS, target_side=56)
    assert full.shape == (1024, 1024, 3)
    assert 112 <= reduced.shape[0] <= 256 and reduced.shape[0] == reduced.shape[1]
    # What the encoder sees after its own resize to 56 px is nearly the same.
    import torch
    import torch.nn.functional as F

    def to56(image: np.ndarray) -> torch.Tensor:
        x = torch.from_numpy(image).permute(2, 0, 1)[None].float()
        return F.interpolate(x, size=(56, 56), mode="bilinear", antialias=True, align_corners=False)

    assert (to56(full) - to56(reduced)).abs().mean() < 2.0  # of 255
    small = decode_image(png_bytes(3, size=64), "goal_image", LIMITS, target_side=56)
    assert small.shape == (64, 64, 3)  # under 4x the target: decoded as it is
