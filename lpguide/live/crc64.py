"""OpenIGTLink's CRC-64 (ECMA-182: polynomial 0x42F0E1EBA9EA3693, MSB first, initial value 0,
no final XOR), compiled, eight bytes a step ("slicing by 8").

Every OpenIGTLink message carries the CRC of its body, and 3D Slicer checks it. pyigtl computes it
with crcmod's byte-wise table: 3.7 ms for one frame's ``Image`` and ``Overlay`` (1.3 MB),
a fifth of the live loop's budget. This kernel gives the same values (tests compare it with
crcmod) at several GB/s, and releases the GIL while it runs.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["POLY", "crc64"]

POLY = 0x42F0E1EBA9EA3693


def _tables() -> np.ndarray:
    """``T[k][b]``: the CRC of byte ``b`` followed by ``k`` zero bytes (k = 0..7)."""
    t = np.zeros((8, 256), np.uint64)
    top = 1 << 63
    mask = (1 << 64) - 1
    for b in range(256):
        c = b << 56
        for _ in range(8):
            c = ((c << 1) ^ POLY) & mask if c & top else (c << 1) & mask
        t[0, b] = c
    for k in range(1, 8):
        for b in range(256):
            prev = int(t[k - 1, b])
            t[k, b] = ((prev << 8) & mask) ^ int(t[0, prev >> 56])
    return t


_T = _tables()


@numba.njit(cache=True, nogil=True)
def _crc_kernel(data: np.ndarray, crc: np.uint64, T: np.ndarray) -> np.uint64:  # pragma: no cover - compiled
    n = data.shape[0]
    c = np.uint64(crc)
    s8, s16, s24 = np.uint64(8), np.uint64(16), np.uint64(24)
    s32, s40, s48, s56 = np.uint64(32), np.uint64(40), np.uint64(48), np.uint64(56)
    ff = np.uint64(0xFF)
    i = 0
    while i + 8 <= n:
        w = ((np.uint64(data[i]) << s56) | (np.uint64(data[i + 1]) << s48)
             | (np.uint64(data[i + 2]) << s40) | (np.uint64(data[i + 3]) << s32)
             | (np.uint64(data[i + 4]) << s24) | (np.uint64(data[i + 5]) << s16)
             | (np.uint64(data[i + 6]) << s8) | np.uint64(data[i + 7]))
        c ^= w
        c = (T[7, (c >> s56) & ff] ^ T[6, (c >> s48) & ff] ^ T[5, (c >> s40) & ff]
             ^ T[4, (c >> s32) & ff] ^ T[3, (c >> s24) & ff] ^ T[2, (c >> s16) & ff]
             ^ T[1, (c >> s8) & ff] ^ T[0, c & ff])
        i += 8
    while i < n:  # the last bytes, one at a time
        c = (c << s8) ^ T[0, ((c >> s56) ^ np.uint64(data[i])) & ff]
        i += 1
    return c


def crc64(data, crc: int = 0) -> int:
    """The CRC-64 of ``data`` (bytes, or a contiguous numpy array's bytes), continuing from ``crc``
    (the CRC of what came before it: ``crc64(b, crc64(a)) == crc64(a + b)``)."""
    a = np.frombuffer(data, np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) else \
        np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    return int(_crc_kernel(a, np.uint64(crc), _T))
