"""Labels and depth are resized in register with the RGB (caml_seg.data.torch_dataset.resize)."""

from __future__ import annotations

import numpy as np

from caml_seg.data.torch_dataset import resize


def test_label_downsample_takes_the_block_under_each_output_pixel():
    # A 3x downsample of 3x3 blocks shifted by two pixels: input pixel j lies in block (j + 2) // 3,
    # so output pixel r, which covers input pixels 3r..3r+2, holds one pixel of block r and two of
    # block r + 1 (3r+1, 3r+2). Its label is block r + 1's: the majority, the one INTER_AREA weighs
    # most in the RGB, and the one under the pixel's centre 3r + 1. Sampling floor(3r) would read
    # block r instead.
    rng = np.random.default_rng(0)
    n = 8
    blocks = rng.permutation((n + 1) ** 2).reshape(n + 1, n + 1).astype(np.uint8)  # each block its own label
    big = np.kron(blocks, np.ones((3, 3), np.uint8))[2:2 + 3 * n, 2:2 + 3 * n]
    expected = blocks[1:, 1:]
    for r in range(n):  # the expected label is the majority of each 3x3 cell, as INTER_AREA weighs RGB
        for c in range(n):
            vals, counts = np.unique(big[3 * r:3 * r + 3, 3 * c:3 * c + 3], return_counts=True)
            assert vals[np.argmax(counts)] == expected[r, c]
    out = resize(big, n, "label")
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out, expected)


def test_depth_stays_within_half_an_input_pixel_of_the_rgb_at_224_to_96():
    # A horizontal ramp (value = column index) resized both ways: the RGB path (INTER_AREA) gives each
    # output pixel the mean column it covers, (c + 1/2)·s − 1/2; the depth path must pick a column
    # within half an input pixel of that (plain floor(c·s) sampling is (s − 1)/2 = 0.67 px off).
    s_in, s_out = 224, 96
    ramp = np.tile(np.arange(s_in, dtype=np.uint16), (s_in, 1))
    depth = resize(ramp, s_out, "depth").astype(np.float64)
    rgb = resize(np.repeat(ramp.astype(np.float32)[..., None], 3, axis=2), s_out, "rgb")[..., 0]
    centre = (np.arange(s_out) + 0.5) * s_in / s_out - 0.5
    np.testing.assert_allclose(rgb[0], centre, atol=0.06)  # INTER_AREA: about the mean column
    assert np.abs(depth - rgb).max() <= 0.56
    assert abs(float((depth - rgb).mean())) < 0.1  # no systematic offset
