import numpy as np
import pytest
import torch

from lfm3d import features


def blob_image(size=128, seed=0, n=60):
    """A textured uint8 RGB image: random Gaussian blobs of random colours."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size]
    img = np.full((size, size, 3), 40.0)
    for _ in range(n):
        cx, cy, s = rng.uniform(0, size), rng.uniform(0, size), rng.uniform(1.5, 5)
        img += rng.uniform(40, 200, 3) * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)


def check_feature_dict(f, dim, mask, k):
    n = len(f["keypoints"])
    assert f["keypoints"].shape == (n, 2) and f["keypoints"].dtype == np.float32
    assert f["scores"].shape == (n,) and f["descriptors"].shape == (n, dim)
    assert f["descriptors"].dtype == np.float32
    assert 0 < n <= k
    assert np.all(np.diff(f["scores"]) <= 0), "scores must be sorted descending (top-k)"
    ix, iy = np.rint(f["keypoints"]).astype(int).T
    assert mask[iy, ix].all(), "every keypoint lies inside the mask"
    np.testing.assert_allclose(np.linalg.norm(f["descriptors"], axis=1), 1.0, atol=1e-4)


@pytest.mark.parametrize("extractor", ["sift", "rootsift", "aliked"])
def test_extract_respects_mask_and_top_k(extractor):
    torch.set_num_threads(1)
    img = blob_image()
    mask = np.zeros(img.shape[:2], bool)
    mask[:, :64] = True
    f = features.extract(img, mask, extractor, max_keypoints=20)
    check_feature_dict(f, 128, mask, 20)
    everything = features.extract(img, None, extractor, max_keypoints=1000)
    assert len(everything["keypoints"]) > len(f["keypoints"])


@pytest.mark.parametrize("extractor", ["sift", "aliked"])
def test_empty_mask_gives_zero_keypoints(extractor):
    img = blob_image(64)
    f = features.extract(img, np.zeros((64, 64), bool), extractor, max_keypoints=50)
    assert f["keypoints"].shape == (0, 2) and f["descriptors"].shape == (0, 128) and f["scores"].shape == (0,)


def test_rootsift_is_sqrt_of_l1_normalised_sift():
    img = blob_image(seed=1)
    s = features.extract(img, None, "sift", 30)
    r = features.extract(img, None, "rootsift", 30)
    np.testing.assert_array_equal(s["keypoints"], r["keypoints"])
    l1 = s["descriptors"] / s["descriptors"].sum(1, keepdims=True)
    np.testing.assert_allclose(r["descriptors"] ** 2, l1, atol=1e-5)


def test_aliked_keypoints_follow_an_image_shift():
    torch.set_num_threads(1)
    img = blob_image(160, seed=2)
    shift = 16
    shifted = np.roll(img, shift, axis=1)
    mask = np.zeros((160, 160), bool)
    mask[20:140, 30:120] = True
    a = features.extract(img, mask, "aliked", 40)["keypoints"]
    b = features.extract(shifted, np.roll(mask, shift, axis=1), "aliked", 40)["keypoints"]
    d = np.linalg.norm((a + [shift, 0])[:, None] - b[None], axis=-1).min(1)
    assert np.mean(d < 1.0) > 0.8


def test_bad_inputs():
    with pytest.raises(ValueError, match="uint8"):
        features.extract(np.zeros((8, 8, 3), np.float32), None, "sift")
    with pytest.raises(ValueError, match="mask shape"):
        features.extract(np.zeros((8, 8, 3), np.uint8), np.ones((4, 4), bool), "sift")
    with pytest.raises(ValueError, match="unknown extractor"):
        features.extract(np.zeros((8, 8, 3), np.uint8), None, "orb")
    with pytest.raises(ValueError, match="superpoint_weights"):
        features.extract(np.zeros((8, 8, 3), np.uint8), None, "superpoint")


# The official superpoint_v1.pth layout (MagicLeap SuperPointPretrainedNetwork), written out
# here independently of the network definition: name -> weight shape (each has a bias too).
SUPERPOINT_LAYOUT = {
    "conv1a": (64, 1, 3, 3), "conv1b": (64, 64, 3, 3), "conv2a": (64, 64, 3, 3), "conv2b": (64, 64, 3, 3),
    "conv3a": (128, 64, 3, 3), "conv3b": (128, 128, 3, 3), "conv4a": (128, 128, 3, 3),
    "conv4b": (128, 128, 3, 3), "convPa": (256, 128, 3, 3), "convPb": (65, 256, 1, 1),
    "convDa": (256, 128, 3, 3), "convDb": (256, 256, 1, 1),
}


def random_superpoint_state(seed=0):
    g = torch.Generator().manual_seed(seed)
    state = {}
    for name, shape in SUPERPOINT_LAYOUT.items():
        state[f"{name}.weight"] = torch.randn(shape, generator=g) * 0.05
        state[f"{name}.bias"] = torch.randn(shape[0], generator=g) * 0.05
    return state


def test_superpoint_loads_official_layout(tmp_path):
    torch.set_num_threads(1)
    path = tmp_path / "superpoint_v1.pth"
    torch.save(random_superpoint_state(), path)
    img = blob_image(100, seed=3)   # not a multiple of 8: padded internally
    mask = np.zeros((100, 100), bool)
    mask[10:90, 10:70] = True
    f = features.extract(img, mask, "superpoint", 25, superpoint_weights=str(path), superpoint_threshold=0.0)
    check_feature_dict(f, 256, mask, 25)
    # the loaded weights are the ones written
    net = features.load_superpoint(str(path))
    torch.testing.assert_close(net.convDb.weight, random_superpoint_state()["convDb.weight"])


def test_superpoint_rejects_other_layout(tmp_path):
    state = random_superpoint_state()
    del state["convPb.bias"]
    path = tmp_path / "wrong.pth"
    torch.save(state, path)
    with pytest.raises(RuntimeError, match="superpoint_v1.pth layout"):
        features.load_superpoint(str(path))
    with pytest.raises(FileNotFoundError):
        features.load_superpoint(str(tmp_path / "absent.pth"))


def test_sample_map_is_exact_on_a_linear_map():
    h, w = 20, 30
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    dense = np.stack([2 * xx + 3 * yy + 1, -xx + 0.5 * yy], -1)
    kp = np.array([[0.0, 0.0], [3.25, 7.5], [28.9, 18.1], [w - 1, h - 1], [w - 1, 4.5]])
    values, valid = features.sample_map(dense, kp)
    assert valid.all()
    expected = np.stack([2 * kp[:, 0] + 3 * kp[:, 1] + 1, -kp[:, 0] + 0.5 * kp[:, 1]], -1)
    np.testing.assert_allclose(values, expected, atol=1e-4)


def test_sample_map_flags_mask_borders_and_nan():
    dense = np.ones((10, 10, 3), np.float32)
    mask = np.zeros((10, 10), bool)
    mask[:, :5] = True                        # columns 0..4 valid
    dense[8, 1] = np.nan                      # a hole inside the mask
    kp = np.array([[3.5, 2.0], [4.5, 2.0], [4.0, 2.0], [1.2, 7.6], [2.5, 5.5]])
    values, valid = features.sample_map(dense, kp, mask)
    np.testing.assert_array_equal(valid, [True, False, True, False, True])
    assert np.isnan(values[~valid]).all() and np.allclose(values[valid], 1.0)
    values, valid = features.sample_map(np.zeros((10, 10)), kp)   # (H,W) map: V = 1
    assert values.shape == (5, 1) and valid.all()


def test_sample_map_rejects_keypoints_outside_the_image():
    with pytest.raises(ValueError, match=r"keypoints\[1\].*outside the 10x8 image"):
        features.sample_map(np.zeros((8, 10, 1)), np.array([[1.0, 1.0], [10.2, 3.0]]))
    with pytest.raises(ValueError, match=r"keypoints\[0\]"):
        features.sample_map(np.zeros((8, 10, 1)), np.array([[np.nan, 1.0]]))
    values, valid = features.sample_map(np.zeros((8, 10, 2)), np.zeros((0, 2)))
    assert values.shape == (0, 2) and valid.shape == (0,)


def test_sample_map_rejects_keypoints_of_another_shape():
    with pytest.raises(ValueError, match=r"keypoints must be .*\(N, 2\).*\(2, 3\)"):
        features.sample_map(np.zeros((8, 10, 1)), np.ones((2, 3)))
    with pytest.raises(ValueError, match=r"kp must be .*\(6,\)"):
        features.check_keypoints(np.ones(6), 8, 10, "kp")
