"""The OpenIGTLink packing done here rather than by pyigtl: the compiled CRC-64 against crcmod's
(pyigtl's), and the IMAGE messages byte for byte against pyigtl's own."""

from __future__ import annotations

import numpy as np
import pytest

pyigtl = pytest.importorskip("pyigtl")
crcmod = pytest.importorskip("crcmod")

from lpguide.live.crc64 import crc64  # noqa: E402
from lpguide.live.igtl import image_packet  # noqa: E402


def test_crc64_is_openigtlinks():
    ref = crcmod.mkCrcFun(0x142F0E1EBA9EA3693, rev=False, initCrc=0, xorOut=0)  # as pyigtl makes it
    rng = np.random.default_rng(3)
    for n in (0, 1, 7, 8, 9, 15, 16, 17, 63, 64, 65, 1001, 123_457):
        b = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc64(b) == ref(b), n
        cut = n // 3
        assert crc64(b[cut:], crc64(b[:cut])) == ref(b), n  # continued over pieces
    assert crc64(b"123456789") == 0x6C40DF5F0B497347  # CRC-64/ECMA-182's check value
    img = rng.integers(0, 256, (31, 17, 3), dtype=np.uint8)
    assert crc64(img) == ref(img.tobytes())  # an array's bytes, as they lie


@pytest.mark.parametrize("shape", [(880, 367), (880, 367, 3), (5, 7), (1, 1, 3), (2, 3, 4)])
def test_image_packet_is_pyigtls_message(shape):
    rng = np.random.default_rng(len(shape) * 100 + shape[0])
    img = rng.integers(0, 256, shape, dtype=np.uint8)
    M = np.array([[0.1, 0.02, 0.3, 10.5], [0.01, -0.12, 0.2, -3.25], [0.0, 0.05, 0.9, 100.125], [0, 0, 0, 1]])
    for ts in (1766640000.123456, 0.5, 12.999999999, 0.0):
        ours = image_packet(img, M, ts, "Overlay").pack()
        theirs = pyigtl.ImageMessage(img[None], ijk_to_world_matrix=M, world_coordinate_system="ras",
                                     timestamp=ts, device_name="Overlay").pack()
        assert ours == theirs, (shape, ts)


def test_image_packet_refuses_a_volume():
    with pytest.raises(ValueError, match="2-D gray"):
        image_packet(np.zeros((2, 3, 4, 5), np.uint8), np.eye(4), 0.0, "Image")
