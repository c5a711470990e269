import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from lfm3d import baselines, features, geometry, groundtruth, metrics


def unit(x):
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_mutual_nn_recovers_a_permutation_among_distractors():
    rng = np.random.default_rng(0)
    d0 = unit(rng.normal(size=(50, 64)))
    perm = rng.permutation(50)
    d1 = unit(np.concatenate([d0[perm] + 0.05 * rng.normal(size=(50, 64)), rng.normal(size=(30, 64))]))
    m, s = baselines.mutual_nearest_neighbours(d0, d1)
    np.testing.assert_array_equal(m, np.argsort(perm))
    assert np.all((s > 0.9) & (s <= 1))
    m, s = baselines.mutual_nearest_neighbours(d0, np.zeros((0, 64)))
    assert np.all(m == -1) and m.shape == (50,)


def test_ratio_test_rejects_ambiguous_matches():
    rng = np.random.default_rng(1)
    d1 = unit(rng.normal(size=(20, 32)))
    d1[1] = unit(d1[0] + 0.01 * rng.normal(size=(1, 32)))[0]    # 0 and 1 nearly identical
    d0 = unit(d1[[0, 5, 7]] + 0.02 * rng.normal(size=(3, 32)))
    m, s = baselines.ratio_test(d0, d1, 0.8)
    assert m[0] == -1, "two equally good candidates: rejected"
    np.testing.assert_array_equal(m[1:], [5, 7])
    assert np.all(s[1:] > 0.2) and s[0] == 0


def test_nocs_filter_keeps_matches_within_d():
    nocs0 = np.array([[0.1, 0.1, 0.1], [0.5, 0.5, 0.5], [0.2, 0.2, 0.2], [np.nan] * 3])
    nocs1 = np.array([[0.1, 0.1, 0.14], [0.5, 0.8, 0.5], [0.2, 0.2, 0.2], [0.3, 0.3, 0.3]])
    m0 = np.array([0, 1, 3, 3])
    s0 = np.full(4, 0.9, np.float32)
    m, s = baselines.nocs_filter(m0, s0, nocs0, nocs1, 0.05)
    np.testing.assert_array_equal(m, [0, -1, -1, -1])   # 0.04 kept; 0.3, 0.17 and NaN dropped
    m, _ = baselines.nocs_filter(m0, s0, nocs0, nocs1, 0.5)
    np.testing.assert_array_equal(m, [0, 1, 3, -1])


def object_scene(rng, n=200):
    """NOCS points of an object, a similarity world_from_nocs, two cameras."""
    nocs = rng.uniform(0.1, 0.9, (n, 3))
    S = np.eye(4)
    S[:3, :3] = 0.3 * Rotation.random(random_state=1).as_matrix()
    S[:3, 3] = [0.05, -0.02, 0.1]
    X = geometry.transform(S, nocs)
    K = geometry.intrinsics(280.0, 280.0, 128.0, 128.0)
    cams = [geometry.look_at(e, S[:3, 3], np.array([0, 0, 1.0]))
            for e in (np.array([0.9, 0.0, 0.3]), np.array([-0.3, 0.8, 0.4]))]   # ~105 deg apart
    return nocs, S, K, cams, [geometry.project(K, c, X)[0] for c in cams]


def test_sparse_pnp_recovers_the_relative_pose():
    rng = np.random.default_rng(2)
    nocs, S, K, cams, (uv0, uv1) = object_scene(rng)
    T = geometry.relative_pose(*cams)
    assert geometry.optical_axis_angle(*cams) > 90
    est = baselines.sparse_pnp_relative_pose(uv0, nocs, uv1, nocs, K, K)
    rot, tra = metrics.relative_pose_error(T, est[:3, :3], est[:3, 3])
    assert rot < 0.05 and tra < 0.1
    # 30 % of wrong NOCS values are rejected by RANSAC
    bad = nocs.copy()
    bad[:60] = rng.uniform(0, 1, (60, 3))
    est = baselines.sparse_pnp_relative_pose(uv0, bad, uv1, nocs, K, K)
    assert metrics.relative_pose_error(T, est[:3, :3], est[:3, 3])[0] < 0.5
    # too few points or unknown NOCS: a failure
    nan = np.full_like(nocs, np.nan)
    assert baselines.sparse_pnp_relative_pose(uv0, nan, uv1, nocs, K, K) is None
    assert baselines.sparse_pnp_relative_pose(uv0[:4], nocs[:4], uv1, nocs, K, K) is None


def test_dense_pnp_on_a_rendered_nocs_map():
    """Dense PnP on an analytic NOCS map: a sphere whose NOCS is a similarity of world points."""
    from test_groundtruth import two_view_sphere  # analytic sphere depth (tests/ is on sys.path)

    pair = two_view_sphere(100.0)
    S = np.eye(4)
    S[:3, :3] = 0.4 * Rotation.random(random_state=3).as_matrix()
    S[:3, 3] = -S[:3, :3] @ np.full(3, 0.5)                       # NOCS centre 0.5 -> origin
    maps = []
    for i in (0, 1):
        X = geometry.unproject_depth(pair[f"K{i}"], pair[f"cam_from_world{i}"], pair[f"depth{i}"])
        maps.append(geometry.transform(np.linalg.inv(S), X.reshape(-1, 3)).reshape(X.shape))
    est = baselines.dense_pnp_relative_pose(maps[0], pair["mask0"], maps[1], pair["mask1"], pair["K0"], pair["K1"])
    T = geometry.relative_pose(pair["cam_from_world0"], pair["cam_from_world1"])
    assert metrics.relative_pose_error(T, est[:3, :3], est[:3, 3])[0] < 0.1
    empty = np.zeros_like(pair["mask0"])
    assert baselines.dense_pnp_relative_pose(maps[0], empty, maps[1], pair["mask1"], pair["K0"], pair["K1"]) is None


def test_pretrained_lightglue_matches_a_homography_pair():
    torch.set_num_threads(1)
    from test_features import blob_image

    model = baselines.kornia_lightglue()
    assert not model.training and model.conf.input_dim == 128
    img0 = blob_image(192, seed=4, n=150)
    H = np.array([[0.95, 0.12, 8.0], [-0.1, 0.97, 12.0], [2e-4, 1e-4, 1.0]])
    import cv2

    img1 = cv2.warpPerspective(img0, H, (192, 192))
    f0 = features.extract(img0, None, "aliked", 200)
    f1 = features.extract(img1, None, "aliked", 200)
    m, s = baselines.lightglue_match(f0, f1, (192, 192), (192, 192))
    gt0, _ = groundtruth.homography_labels(f0["keypoints"], f1["keypoints"], H, (192, 192), (192, 192))
    p, r = metrics.precision_recall(m, gt0)
    assert (m >= 0).sum() > 30 and p > 0.8
    assert np.all((s >= 0) & (s <= 1))
    m, s = baselines.lightglue_match(f0, features.empty_features(128), (192, 192), (192, 192))
    assert np.all(m == -1) and m.shape == (len(f0["keypoints"]),)


def test_lightglue_agrees_with_homography_labels_of_the_data_engine_pairs():
    """`data.homography_pair` (H maps image0 to image1) and `homography_labels` share the
    convention: pretrained LightGlue's matches are mostly labelled correct."""
    torch.set_num_threads(1)
    from test_features import blob_image

    from lfm3d import data

    rng = np.random.default_rng(7)
    hp = data.homography_pair(blob_image(256, seed=5, n=250), rng, (192, 160))
    f0 = features.extract(hp["image0"], None, "aliked", 200)
    f1 = features.extract(hp["image1"], None, "aliked", 200)
    m, _ = baselines.lightglue_match(f0, f1, (192, 160), (192, 160))
    gt0, gt1 = groundtruth.homography_labels(f0["keypoints"], f1["keypoints"], hp["H"], (192, 160), (192, 160))
    p, r = metrics.precision_recall(m, gt0)
    assert (gt0 >= 0).sum() > 20 and p > 0.8 and r > 0.3


def test_points_of_another_shape_are_rejected():
    rng = np.random.default_rng(5)
    nocs, S, K, cams, (uv0, uv1) = object_scene(rng, 40)
    with pytest.raises(ValueError, match=r"pixels must be .*\(N, 2\).*\(40, 3\)"):
        baselines.pnp_pose(nocs, nocs, K)
    with pytest.raises(ValueError, match=r"nocs must be .*\(N, 3\).*\(40, 2\)"):
        baselines.pnp_pose(uv0, uv0, K)
    with pytest.raises(ValueError, match=r"pixels \(40\) and nocs \(39\)"):
        baselines.pnp_pose(uv0, nocs[:39], K)
    with pytest.raises(ValueError, match=r"nocs0 must be .*\(4, 2\)"):
        baselines.nocs_filter(np.zeros(4, int), np.zeros(4), np.zeros((4, 2)), np.zeros((4, 3)), 0.1)
    f = {"keypoints": np.zeros((5, 3), np.float32), "descriptors": np.zeros((5, 128), np.float32)}
    g = {"keypoints": np.zeros((5, 2), np.float32), "descriptors": np.zeros((5, 128), np.float32)}
    with pytest.raises(ValueError, match=r"feats0\['keypoints'\] must be .*\(5, 3\)"):
        baselines.lightglue_match(f, g, (64, 64), (64, 64), model=object())


def test_pnp_ignores_prior_draws_of_the_process_rngs():
    from test_metrics import _disturb_process_rngs

    rng = np.random.default_rng(5)
    nocs, S, K, cams, (uv0, _) = object_scene(rng)
    bad = nocs.copy()
    bad[:120] = rng.uniform(0, 1, (120, 3))                  # 60 % wrong NOCS values
    poses = []
    for seed in (1, 2, 12345):
        _disturb_process_rngs(seed)
        poses.append(baselines.pnp_pose(uv0, bad, K).tobytes())
    assert poses[0] == poses[1] == poses[2]
