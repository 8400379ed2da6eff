"""What one robot sends another: a feature map serialised for the radio link.

In CAML the drone runs its own RGB encoder and sends the ground robot the stride-32 feature map
(512 × 7 × 7 at 224²); the ground robot fuses it with its own and decodes. This module is the wire
format, so that package sizes are the bytes actually sent, not a hand calculation:

    magic "CAMLFM1" (7 bytes) | dtype code (1 byte: 0 = float32, 1 = float16)
    | ndim (1 byte) | ndim × uint32 little-endian dims | raw little-endian values, C order

A 512×7×7 map is 100,352 bytes of values in float32 (50,176 in float16) plus a 21-byte header.
"""

from __future__ import annotations

import struct

import numpy as np

MAGIC = b"CAMLFM1"
DTYPES = {0: np.dtype("<f4"), 1: np.dtype("<f2")}
CODES = {"float32": 0, "float16": 1}


def encode_feature_map(values, dtype: str = "float32") -> bytes:
    """Serialise one feature map (any array-like or torch tensor, e.g. (C, h, w)) as ``dtype``."""
    if dtype not in CODES:
        raise ValueError(f"dtype must be one of {list(CODES)}, got {dtype!r}")
    if hasattr(values, "detach"):  # a torch tensor, without importing torch here
        values = values.detach().cpu().float().numpy()
    arr = np.ascontiguousarray(np.asarray(values), dtype=DTYPES[CODES[dtype]])
    header = MAGIC + struct.pack("<BB", CODES[dtype], arr.ndim) + struct.pack(f"<{arr.ndim}I", *arr.shape)
    return header + arr.tobytes()


def decode_feature_map(data: bytes) -> np.ndarray:
    """Inverse of :func:`encode_feature_map`; raises ValueError on a malformed package."""
    if data[: len(MAGIC)] != MAGIC:
        raise ValueError("not a caml-seg feature-map package (bad magic)")
    pos = len(MAGIC)
    code, ndim = struct.unpack_from("<BB", data, pos)
    pos += 2
    if code not in DTYPES:
        raise ValueError(f"unknown dtype code {code}")
    shape = struct.unpack_from(f"<{ndim}I", data, pos)
    pos += 4 * ndim
    dt = DTYPES[code]
    expected = int(np.prod(shape)) * dt.itemsize
    if len(data) - pos != expected:
        raise ValueError(f"package holds {len(data) - pos} value bytes, shape {shape} needs {expected}")
    return np.frombuffer(data, dtype=dt, offset=pos).reshape(shape)
