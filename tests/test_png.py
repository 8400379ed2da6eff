"""The dataset format's PNG encoder (``caml_seg.data.format.encode_png``: fpng for RGB, libpng
through OpenCV for depth and labels) writes PNGs that two independent decoders, Pillow's own and
libpng through OpenCV, read back to exactly the input, with the PNG colour type and bit depth of
each image kind; and what the format does not store is refused."""

import io

import cv2
import numpy as np
import pytest
from PIL import Image

from caml_seg.data.format import ImageFiles, encode_png, read_png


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
    yield "noise rgb", rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    yield "flat rgb", np.full((16, 16, 3), (10, 200, 30), np.uint8)  # channel order shows
    yield "one pixel rgb", np.array([[[1, 2, 3]]], np.uint8)
    yield "strided rgb", rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)[::3, ::2]


#: Pillow's mode for each dtype and channel count: 8-bit RGB, 16-bit grey, 8-bit grey.
PIL_MODES = {(np.dtype(np.uint8), 3): "RGB", (np.dtype(np.uint16), 1): "I;16", (np.dtype(np.uint8), 1): "L"}


@pytest.mark.parametrize("name,img", list(_images()), ids=[n for n, _ in _images()])
def test_decoders_read_back_the_exact_image(name, img):
    data = encode_png(img)
    pil = Image.open(io.BytesIO(data))
    pil.load()  # Pillow checks every chunk's CRC while decoding
    assert pil.format == "PNG" and pil.size == (img.shape[1], img.shape[0])
    channels = 1 if img.ndim == 2 else 3
    assert pil.mode == PIL_MODES[(img.dtype, channels)]
    assert np.array_equal(np.asarray(pil).astype(np.int64), img.astype(np.int64))
    by_libpng = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if channels == 3:
        by_libpng = by_libpng[..., ::-1]  # OpenCV decodes to BGR
    assert by_libpng.dtype == img.dtype and np.array_equal(by_libpng, img)


def test_image_files_are_what_read_png_and_pillow_read(tmp_path):
    rng = np.random.default_rng(1)
    files = ImageFiles(tmp_path)
    depth = rng.integers(0, 65536, (20, 30), dtype=np.uint16)
    rgb = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    files.write_image("seq", "ground", "depth", "000007", depth)
    files.write_image("seq", "ground", "rgb", "000007", rgb, clean=True)
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")if p.is_file()) == [
        "seq/ground/clean/rgb/000007.png", "seq/ground/depth/000007.png"]  # no temporary files left
    assert np.array_equal(read_png(tmp_path / "seq/ground/depth/000007.png", "depth"), depth)
    assert np.array_equal(np.asarray(Image.open(tmp_path / "seq/ground/clean/rgb/000007.png")), rgb)
    with pytest.raises(Exception, match="label image has 3 channel"):
        files.write_image("seq", "ground", "label", "000007", rgb)
    with pytest.raises(ValueError, match="not a PNG"):
        files.write_png("seq", "ground", "rgb", "000008", b"\xff\xd8 a JPEG")


@pytest.mark.parametrize("bad", [np.zeros((4, 4), np.float32), np.zeros((4, 4, 3), np.uint16),
                                 np.zeros((4, 4, 4), np.uint8), np.zeros((0, 5), np.uint8),
                                 np.zeros(7, np.uint8)])
def test_other_images_are_refused(bad):
    with pytest.raises(ValueError, match="RGB uint8"):
        encode_png(bad)
