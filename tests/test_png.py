"""caml_seg.data.png writes PNGs that two independent decoders (libpng through OpenCV, and
Pillow's own decoder) read back to exactly the input."""

import io
import struct
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image

from caml_seg.data.format import encode_png
from caml_seg.data.png import encode_gray_png


def _images():
    rng = np.random.default_rng(0)
    yield "noise u16", rng.integers(0, 65536, (37, 53), dtype=np.uint16)
    yield "noise u8", rng.integers(0, 256, (64, 64), dtype=np.uint8)
    yield "extremes u16", np.array([[0, 65535, 1], [256, 255, 65280]], np.uint16)  # high/low bytes differ
    yield "one pixel", np.array([[40000]], np.uint16)
    yield "labels", np.repeat(np.arange(12, dtype=np.uint8), 8).reshape(8, 12)
    yield "one row", rng.integers(0, 256, (1, 300), dtype=np.uint8)
    yield "one column", rng.integers(0, 65536, (300, 1), dtype=np.uint16)
    yield "strided view", rng.integers(0, 65536, (40, 60), dtype=np.uint16)[::2, 1::3]


@pytest.mark.parametrize("name,img", list(_images()), ids=[n for n, _ in _images()])
def test_decoders_read_back_the_exact_image(name, img):
    data = encode_gray_png(img)
    by_libpng = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert by_libpng.dtype == img.dtype and np.array_equal(by_libpng, img)
    pil = Image.open(io.BytesIO(data))
    pil.load()  # Pillow checks every chunk's CRC while decoding
    assert pil.size == (img.shape[1], img.shape[0])
    assert np.array_equal(np.asarray(pil).astype(np.int64), img.astype(np.int64))
    assert encode_png(img) == data  # the dataset writer's path for depth and labels


def test_container_is_the_minimal_png_layout():
    img = np.arange(12, dtype=np.uint16).reshape(3, 4) * 1000
    data = encode_gray_png(img)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, []
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        (crc,) = struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])
        assert crc == zlib.crc32(kind + body), kind
        chunks.append((kind, body))
        pos += 12 + n
    assert [k for k, _ in chunks] == [b"IHDR", b"IDAT", b"IEND"]
    assert struct.unpack(">IIBBBBB", chunks[0][1]) == (4, 3, 16, 0, 0, 0, 0)
    # the Up filter by hand: row 0 as it is, later rows minus the row above, byte by byte
    raw = zlib.decompress(chunks[1][1])
    rows = [raw[i * 9:(i + 1) * 9] for i in range(3)]
    be = img.astype(">u2").view(np.uint8).reshape(3, 8)
    assert all(r[0] == 2 for r in rows)
    assert list(rows[0][1:]) == list(be[0])
    assert list(rows[2][1:]) == [(int(a) - int(b)) % 256 for a, b in zip(be[2], be[1])]


@pytest.mark.parametrize("bad", [np.zeros((4, 4), np.float32), np.zeros((4, 4, 3), np.uint16),
                                 np.zeros((0, 5), np.uint8), np.zeros(7, np.uint8)])
def test_other_images_are_refused(bad):
    with pytest.raises(ValueError, match="2-D uint8 or uint16"):
        encode_gray_png(bad)
