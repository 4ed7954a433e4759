"""The client's codec against the server's: what one side encodes, the other decodes to the same array."""

from __future__ import annotations

import numpy as np
import pytest

from client import codec as client_codec
from client.errors import ProtocolError
from protos import codec as wire
from server import codec as server_codec
from server.errors import InvalidArgument
from server.settings import Limits

pytestmark = pytest.mark.unit


def test_a_client_image_decodes_on_the_server_pixel_for_pixel_and_back():
    image = np.random.default_rng(0).integers(0, 256, (24, 40, 3), dtype=np.uint8)
    on_server = server_codec.decode_image(client_codec.encode_png(image), "start_image", Limits())
    np.testing.assert_array_equal(on_server, image)
    np.testing.assert_array_equal(client_codec.decode_image(wire.encode_png(on_server)), image)


def test_a_client_latent_decodes_on_the_server_and_a_server_tensor_on_the_client():
    latent = np.random.default_rng(1).normal(size=(2, 8, 5)).astype(np.float64)  # any float dtype is sent as float32
    data, shape = client_codec.latent_to_bytes(latent)
    np.testing.assert_array_equal(server_codec.decode_tensor(data, shape, "goal_latent"), latent.astype(np.float32))
    body = client_codec.latent_to_json(latent)
    assert server_codec.decode_tensor(server_codec.b64decode(body["data"], "goal_latent"), body["shape"], "x").shape == (2, 8, 5)
    sent, sent_shape = wire.encode_tensor(latent)
    np.testing.assert_array_equal(client_codec.latent_from_bytes(sent, sent_shape), latent.astype(np.float32))


@pytest.mark.parametrize("data", [b"", b"not an image at all", wire.encode_png(np.zeros((4, 4, 3), np.uint8))[:30]])
def test_bad_image_bytes_are_a_protocol_error_on_the_client_and_invalid_argument_on_the_server(data):
    with pytest.raises(ProtocolError, match="could not be decoded"):
        client_codec.decode_image(data)
    with pytest.raises(InvalidArgument) as info:
        server_codec.decode_image(data, "goal_image", Limits())
    assert info.value.field == "goal_image"


def test_short_tensor_bytes_and_bad_base64_say_the_same_on_both_sides():
    data, shape = wire.encode_tensor(np.ones((3, 4), np.float32))
    with pytest.raises(ProtocolError, match=r"states\[0\]: holds 44 bytes, but shape \[3, 4\] needs 48"):
        client_codec.latent_from_bytes(data[:-4], shape, "states[0]")
    with pytest.raises(InvalidArgument, match=r"holds 44 bytes, but shape \[3, 4\] needs 48"):
        server_codec.decode_tensor(data[:-4], shape, "states[0]")
    with pytest.raises(ProtocolError, match="frames is not valid base64"):
        client_codec.b64decode("not base64!", "frames")
    with pytest.raises(InvalidArgument, match="frames: is not valid base64"):
        server_codec.b64decode("not base64!", "frames")


def test_what_the_client_refuses_to_send():
    with pytest.raises(ValueError, match="uint8"):
        client_codec.encode_png(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match="finite"):
        client_codec.latent_to_bytes(np.array([1.0, np.nan]))
    with pytest.raises(ValueError, match="float array"):
        client_codec.latent_to_bytes(np.array([1, 2]))
