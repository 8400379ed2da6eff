"""A PNG writer for single-channel 8- and 16-bit images (labels and depth), compressed by ISA-L.

libpng spends most of its time in zlib's deflate; ISA-L's deflate (``isal.isal_zlib``, the
library behind python-isal) is several times faster at level 1 and its output is ordinary zlib
data that every PNG reader decodes. The container is the minimal one of the PNG specification
(signature, IHDR, one IDAT, IEND, each with its CRC-32), every row with the "Up" filter, which
suits depth (smooth along columns) and labels (mostly constant) alike.

Measured on one 224² indoor frame (2-core dev machine, one thread), against libpng at level 1 with
the RLE strategy and the Sub filter (the previous setting):

    noisy ground depth   0.94 ms → 0.30 ms   61 KB → 64 KB
    clean depth          0.58 ms → 0.06 ms   30 KB →  3 KB

RGB stays with fpng, which is faster again for 8-bit colour (``format.encode_png``).
"""

from __future__ import annotations

import struct
import zlib

import numpy as np
from isal import isal_zlib

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_IEND = struct.pack(">I", 0) + b"IEND" + struct.pack(">I", zlib.crc32(b"IEND"))
_UP = 2  # PNG filter type "Up": each byte minus the byte above it (the row above row 0 is zeros)


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(data, zlib.crc32(kind)))


def encode_gray_png(image: np.ndarray, level: int = 1) -> bytes:
    """PNG bytes of a 2-D uint8 or uint16 image (greyscale, colour type 0)."""
    img = np.asarray(image)
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16) or 0 in img.shape:
        raise ValueError(f"encode_gray_png takes a non-empty 2-D uint8 or uint16 image, not {img.dtype} {img.shape}")
    h, w = img.shape
    bits = 8 * img.dtype.itemsize
    rows = np.ascontiguousarray(img, dtype=img.dtype.newbyteorder(">")).view(np.uint8).reshape(h, -1)
    filtered = np.empty((h, rows.shape[1] + 1), np.uint8)
    filtered[:, 0] = _UP
    filtered[0, 1:] = rows[0]
    np.subtract(rows[1:], rows[:-1], out=filtered[1:, 1:])  # modulo 256, as the filter is defined
    ihdr = struct.pack(">IIBBBBB", w, h, bits, 0, 0, 0, 0)  # greyscale, deflate, filter method 0, no interlace
    idat = isal_zlib.compress(filtered, level)
    return b"".join((_SIGNATURE, _chunk(b"IHDR", ihdr), _chunk(b"IDAT", idat), _IEND))
