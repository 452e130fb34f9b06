"""The shared image-preprocessing config (spec §4), checked against hand-worked numbers."""

import json

import numpy as np
import pytest

from laptnet_cli.errors import LaptnetError
from laptnet_cli.preprocessing import ImagePreprocessing


def test_default_for_nuscenes_size_is_lss_eval():
    p = ImagePreprocessing.lss_eval((1600, 900))
    assert p.final_dim == (128, 352)
    assert p.resize == 0.22
    assert p.crop == (0, 48, 352, 176)
    assert p.resized_size == (352, 198)
    assert p.to_dict() == {"image_size": [1600, 900], "final_dim": [128, 352], "resize": 0.22,
                           "crop": [0, 48, 352, 176]}


def test_other_final_dim_and_given_resize():
    # 256 x 704: r = max(256/900, 704/1600) = 0.44; resized 704 x 396; y0 = int(0.89*396) - 256 = 352 - 256 = 96.
    p = ImagePreprocessing.lss_eval((1600, 900), (256, 704))
    assert (p.resize, p.crop) == (0.44, (0, 96, 704, 352))
    # A given resize 0.3: resized 480 x 270; x0 = int((480-352)/2) = 64; y0 = int(0.89*270) - 128 = 240 - 128 = 112.
    q = ImagePreprocessing.lss_eval((1600, 900), resize=0.3)
    assert q.crop == (64, 112, 416, 240)


def test_intrinsics_hand_worked():
    p = ImagePreprocessing.lss_eval((1600, 900))
    K = np.array([[1000.0, 0, 800], [0, 1000.0, 450], [0, 0, 1]])
    # f' = 0.22*1000 = 220; cx' = 0.22*800 - 0 = 176; cy' = 0.22*450 - 48 = 51.
    expected = np.array([[220.0, 0, 176], [0, 220.0, 51], [0, 0, 1]])
    np.testing.assert_allclose(p.intrinsics(K), expected, rtol=0, atol=1e-12)
    # Broadcasts over a stack of cameras.
    assert p.intrinsics(np.stack([K, K])).shape == (2, 3, 3)


def test_projected_point_lines_up_with_image_feature():
    """A bright disk drawn at a point's projection in the raw image ends up where K' projects it."""
    p = ImagePreprocessing.lss_eval((1600, 900))
    K = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]])
    for point in ([2.0, 1.0, 10.0], [-5.0, 0.3, 12.0], [3.5, 1.2, 7.0]):
        x, y, z = point
        u0, v0 = K[0, 0] * x / z + K[0, 2], K[1, 1] * y / z + K[1, 2]
        yy, xx = np.mgrid[0:900, 0:1600]
        # Pixel (i, j) covers [j, j+1) x [i, i+1): its centre is (j + 0.5, i + 0.5).
        img = (((xx + 0.5 - u0) ** 2 + (yy + 0.5 - v0) ** 2) <= 30.0**2).astype(np.float32) * 255
        out = p.apply_to_image(img)
        assert out.shape == (128, 352)
        rows, cols = np.mgrid[0:128, 0:352]
        w = out.astype(np.float64)
        cu, cv = (w * (cols + 0.5)).sum() / w.sum(), (w * (rows + 0.5)).sum() / w.sum()
        up, vp, _ = p.intrinsics(K) @ np.array([x / z, y / z, 1.0])
        assert abs(cu - up) < 0.1 and abs(cv - vp) < 0.1, (cu, up, cv, vp)


def test_apply_to_image_colour_and_padding_outside_the_resized_image():
    # 100 x 50 into 64 x 64: r = max(64/50, 64/100) = 1.28; resized 128 x 64;
    # y0 = int(0.89*64) - 64 = -8, x0 = int((128-64)/2) = 32: the top 8 rows fall outside -> zeros.
    p = ImagePreprocessing.lss_eval((100, 50), (64, 64))
    assert p.crop == (32, -8, 96, 56)
    img = np.full((50, 100, 3), 200, np.uint8)
    out = p.apply_to_image(img)
    assert out.shape == (64, 64, 3) and out.dtype == np.uint8
    assert (out[:8] == 0).all() and (out[8:] == 200).all()
    with pytest.raises(LaptnetError, match="expected 100 x 50"):
        p.apply_to_image(np.zeros((100, 50, 3), np.uint8))


def test_dict_round_trip_and_comparison():
    p = ImagePreprocessing.lss_eval((1600, 900))
    q = ImagePreprocessing.from_dict(json.loads(json.dumps(p.to_dict())))
    assert q == p
    p.ensure_same(q, "manifest.json")
    other = ImagePreprocessing.lss_eval((1600, 900), (256, 704))
    with pytest.raises(LaptnetError) as err:
        p.ensure_same(other, "out/manifest.json")
    msg = str(err.value)
    assert "out/manifest.json" in msg and "final_dim [128, 352] vs [256, 704]" in msg and "resize 0.22 vs 0.44" in msg
    assert "image_size" not in msg and "\n" not in msg
    with pytest.raises(LaptnetError, match="lacks crop"):
        ImagePreprocessing.from_dict({"image_size": [1, 1], "final_dim": [1, 1], "resize": 1.0}, "m.json")


def test_factor_validation():
    p = ImagePreprocessing.lss_eval((1600, 900))
    assert p.check_factors([16, 8, 4]) == (16, 8, 4)
    assert p.pooled_shape(16) == (8, 22)
    with pytest.raises(LaptnetError, match="--downsample: factor 5 does not divide the final size 128 x 352"):
        p.check_factors([16, 5])
    with pytest.raises(LaptnetError, match="factor 64 does not divide"):  # 352 % 64 != 0
        p.check_factors([64])
    for bad in ([0], [-8], [8, 8], []):
        with pytest.raises(LaptnetError, match="--downsample"):
            p.check_factors(bad)


def test_bad_configs():
    with pytest.raises(LaptnetError, match="--crop: box"):
        ImagePreprocessing((1600, 900), (128, 352), 0.22, (0, 48, 352, 170))
    with pytest.raises(LaptnetError, match="--resize"):
        ImagePreprocessing.lss_eval((1600, 900), resize=-1.0)
    with pytest.raises(LaptnetError, match="--final-dim"):
        ImagePreprocessing.lss_eval((1600, 900), (0, 352))
