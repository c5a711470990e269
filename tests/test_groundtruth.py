import numpy as np
import pytest

from lfm3d import geometry, groundtruth, metrics

RADIUS = 0.15
SIZE = (240, 320)   # (H, W)


def sphere_depth(K, cam_from_world, shape=SIZE, radius=RADIUS):
    """Analytic depth (z) of a sphere at the origin: first ray-sphere intersection per pixel."""
    uv = geometry.pixel_grid(*shape).reshape(-1, 2)
    rays_cam = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(K).T   # z = 1
    R = cam_from_world[:3, :3]
    c = geometry.camera_center(cam_from_world)
    d = rays_cam @ R                                     # world directions (R^T d)
    a, b, cc = (d * d).sum(1), 2 * d @ c, c @ c - radius ** 2
    disc = b * b - 4 * a * cc
    s = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0)
    return np.where((disc >= 0) & (s > 0), s, 0.0).reshape(shape).astype(np.float32)


def two_view_sphere(angle_deg=60.0):
    K = geometry.intrinsics(400.0, 400.0, 159.5, 119.5)
    cams = []
    for a in (0.0, np.radians(angle_deg)):
        eye = 0.6 * np.array([np.cos(a), np.sin(a), 0.25])
        cams.append(geometry.look_at(eye, np.zeros(3), np.array([0.0, 0.0, 1.0])))
    depths = [sphere_depth(K, c) for c in cams]
    return {"K0": K, "K1": K, "cam_from_world0": cams[0], "cam_from_world1": cams[1],
            "depth0": depths[0], "depth1": depths[1], "mask0": depths[0] > 0, "mask1": depths[1] > 0}


def facing(cam, X, min_cos=0.3):
    """Points X (N,3) on the sphere facing the camera, away from grazing angles."""
    c = geometry.camera_center(cam)
    return (X / RADIUS * (c - X)).sum(1) / np.linalg.norm(c - X, axis=1) > min_cos


def planted_points(rng, n=300, min_sep=0.03):
    X = geometry.random_unit_vectors(rng, n) * RADIUS
    keep = []
    for i in range(n):                     # spread points so reprojections are far apart
        if all(np.linalg.norm(X[i] - X[j]) > min_sep for j in keep):
            keep.append(i)
    return X[keep]


def test_planted_sphere_gives_exact_correspondences_and_pose():
    rng = np.random.default_rng(0)
    pair = two_view_sphere()
    X = planted_points(rng)
    # visible in view 0, and either clearly visible or clearly hidden in view 1 (no grazing angles)
    X = X[facing(pair["cam_from_world0"], X)
          & (facing(pair["cam_from_world1"], X) | ~facing(pair["cam_from_world1"], X, -0.1))]
    both = facing(pair["cam_from_world1"], X)
    kp0, _ = geometry.project(pair["K0"], pair["cam_from_world0"], X)
    kp1_all, _ = geometry.project(pair["K1"], pair["cam_from_world1"], X[both])
    perm = rng.permutation(len(kp1_all))
    kp1 = kp1_all[perm]                                   # shuffled order in view 1
    # a keypoint on the background of view 0 has no depth
    kp0 = np.concatenate([kp0, [[2.0, 2.0]]])
    gt0, gt1 = groundtruth.match_labels(kp0, kp1, pair)

    expected = np.full(len(kp0), -99)
    expected[np.flatnonzero(both)] = np.argsort(perm)     # index of each point in kp1
    np.testing.assert_array_equal(gt0[:-1][both], expected[:-1][both])
    assert np.all(np.isin(gt0[:-1][~both], [-1, -2])), "occluded points are never matched"
    assert (gt0[:-1][~both] == -1).sum() > 0
    assert gt0[-1] == -2, "no depth -> ignored"
    assert np.all(gt1 >= 0) and np.array_equal(gt0[gt1], np.arange(len(kp1)))

    # the ground-truth correspondences give the planted relative pose
    m = gt0 >= 0
    R, t, _ = metrics.estimate_relative_pose(kp0[m], kp1[gt0[m]], pair["K0"], pair["K1"])
    T = geometry.relative_pose(pair["cam_from_world0"], pair["cam_from_world1"])
    rot_err, t_err = metrics.relative_pose_error(T, R, t)
    assert rot_err < 0.1 and t_err < 0.5


def test_unmatched_when_far_and_ignored_when_ambiguous():
    rng = np.random.default_rng(1)
    pair = two_view_sphere(30.0)
    X = planted_points(rng, 200, 0.05)
    X = X[facing(pair["cam_from_world0"], X) & facing(pair["cam_from_world1"], X)][:6]
    kp0, _ = geometry.project(pair["K0"], pair["cam_from_world0"], X)
    kp1, _ = geometry.project(pair["K1"], pair["cam_from_world1"], X)
    kp1 = kp1 + np.array([[0, 0], [10, 0], [4, 0], [0, 0], [0, 0], [0, 0]])  # 10 px: unmatched; 4 px: ignored
    gt0, gt1 = groundtruth.match_labels(kp0, kp1, pair)
    np.testing.assert_array_equal(gt0, [0, -1, -2, 3, 4, 5])
    np.testing.assert_array_equal(gt1, [0, -1, -2, 3, 4, 5])


def test_zero_keypoints_and_outside_keypoints():
    pair = two_view_sphere()
    kp0 = np.array([[160.0, 120.0], [1.0, 1.0]])
    gt0, gt1 = groundtruth.match_labels(kp0, np.zeros((0, 2)), pair)
    np.testing.assert_array_equal(gt0, [-1, -2])
    assert gt1.shape == (0,) and gt1.dtype == np.int64
    gt0, gt1 = groundtruth.match_labels(np.zeros((0, 2)), np.zeros((0, 2)), pair)
    assert gt0.shape == (0,) and gt1.shape == (0,)
    with pytest.raises(ValueError, match="outside"):
        groundtruth.match_labels(np.array([[330.0, 5.0]]), kp0, pair)


def test_homography_labels_recover_the_planted_matches():
    rng = np.random.default_rng(2)
    H = np.array([[0.9, 0.1, 12.0], [-0.05, 1.1, -6.0], [1e-4, -2e-4, 1.0]])
    w1, h1 = 140, 100
    kp0 = rng.uniform([0, 0], [160, 120], size=(60, 2))
    warped = geometry.apply_homography(H, kp0)
    inside = (warped[:, 0] >= 0) & (warped[:, 0] < w1 - 1) & (warped[:, 1] >= 0) & (warped[:, 1] < h1 - 1)
    # keep well-separated keypoints so nearest neighbours are unambiguous
    sep = np.linalg.norm(warped[:, None] - warped[None], axis=-1) + np.eye(60) * 1e9
    ok = sep.min(1) > 12
    kp0, warped, inside = kp0[ok], warped[ok], inside[ok]
    idx_in = np.flatnonzero(inside)
    perm = rng.permutation(len(idx_in))
    kp1 = warped[idx_in][perm] + rng.normal(0, 0.3, (len(idx_in), 2))
    gt0, gt1 = groundtruth.homography_labels(kp0, kp1, H, (w1, h1))
    expected = np.full(len(kp0), -1)
    expected[idx_in[perm]] = np.arange(len(idx_in))
    np.testing.assert_array_equal(gt0, expected)
    np.testing.assert_array_equal(gt1[gt0[gt0 >= 0]], np.flatnonzero(gt0 >= 0))
    assert (gt0 == -1).sum() == (~inside).sum() > 0


def test_rendered_pair_labels_agree_with_an_independent_check():
    """On a rendered pair, every ground-truth match (a) reprojects within 3 px when recomputed
    with the full-resolution depth unprojection, and (b) has agreeing rendered NOCS values (a
    signal the labelling never reads)."""
    from lfm3d import data, features, shapes
    from lfm3d.render import Renderer

    rng = np.random.default_rng(5)
    with Renderer() as renderer:
        pair = data.sample_pair(shapes.make_object("shoe", 0), rng, (15.0, 30.0), renderer, image_size=192)
    f0 = features.extract(pair["rgb0"], pair["mask0"], "aliked", 300)
    f1 = features.extract(pair["rgb1"], pair["mask1"], "aliked", 300)
    gt0, gt1 = groundtruth.match_labels(f0["keypoints"], f1["keypoints"], pair)
    i = np.flatnonzero(gt0 >= 0)
    assert len(i) >= 10
    X0 = geometry.unproject_depth(pair["K0"], pair["cam_from_world0"], pair["depth0"])
    px = np.rint(f0["keypoints"][i]).astype(int)
    uv, _ = geometry.project(pair["K1"], pair["cam_from_world1"], X0[px[:, 1], px[:, 0]])
    err = np.linalg.norm(uv - f1["keypoints"][gt0[i]], axis=1)
    assert np.all(err < 3.0 + 1.5), "within the 3 px threshold (+ the rounding of a pixel look-up)"
    n0 = pair["nocs0"][px[:, 1], px[:, 0]]
    px1 = np.rint(f1["keypoints"][gt0[i]]).astype(int)
    n1 = pair["nocs1"][px1[:, 1], px1[:, 0]]
    assert np.nanmedian(np.linalg.norm(n0 - n1, axis=1)) < 0.03
    np.testing.assert_array_equal(gt1[gt0[i]], i)


def test_occluded_point_is_unmatched_even_next_to_a_keypoint():
    """A view-0 point hidden behind the sphere in view 1 reprojects onto the front surface;
    a view-1 keypoint planted exactly there is another 3D point, so the hidden one is -1."""
    pair = two_view_sphere(120.0)
    rng = np.random.default_rng(2)
    X = planted_points(rng, 300, 0.03)
    hidden = X[facing(pair["cam_from_world0"], X) & ~facing(pair["cam_from_world1"], X, -0.3)][:1]
    kp0, _ = geometry.project(pair["K0"], pair["cam_from_world0"], hidden)
    kp1, _ = geometry.project(pair["K1"], pair["cam_from_world1"], hidden)   # lands on the front side
    assert pair["depth1"][int(round(kp1[0, 1])), int(round(kp1[0, 0]))] > 0, "lands on the object"
    gt0, gt1 = groundtruth.match_labels(kp0, kp1, pair)
    assert gt0[0] == -1
    assert gt1[0] == -1, "no view-0 keypoint is its correspondence"


def test_keypoints_of_another_shape_are_rejected_not_reshaped():
    pair = two_view_sphere()
    good = np.array([[160.0, 120.0], [150.0, 110.0]])
    bad = np.array([[160.0, 120.0, 1.0], [150.0, 110.0, 1.0]])          # (2,3): once read as (3,2)
    for args, name in (((bad, good), "kp0"), ((good, bad), "kp1")):
        with pytest.raises(ValueError, match=rf"{name} must be .*\(N, 2\).*\(2, 3\)"):
            groundtruth.match_labels(*args, pair)
        with pytest.raises(ValueError, match=rf"{name} must be .*\(2, 3\)"):
            groundtruth.homography_labels(*args, np.eye(3), (320, 240))
    with pytest.raises(ValueError, match=r"kp1 must be .*finite"):
        groundtruth.homography_labels(good, np.array([[np.nan, 1.0]]), np.eye(3), (320, 240))
    with pytest.raises(ValueError, match=r"points must be .*\(4,\)"):
        geometry.apply_homography(np.eye(3), np.zeros(4))


def swapped(pair):
    """The pair with its views exchanged."""
    out = dict(pair)
    for key in ("K", "cam_from_world", "depth", "mask"):
        out[f"{key}0"], out[f"{key}1"] = pair[f"{key}1"], pair[f"{key}0"]
    return out


def test_labels_are_symmetric_when_keypoints_leave_the_other_image():
    """Each view's object is cut by the other's frame (shifted principal points): keypoints of
    either view that reproject outside the other image are unmatched (-1) alike, and swapping
    the views swaps the labels."""
    pair = two_view_sphere(30.0)
    for i, shift in ((0, -110.0), (1, 110.0)):
        K = pair[f"K{i}"].copy()
        K[0, 2] += shift
        pair[f"K{i}"] = K
        pair[f"depth{i}"] = sphere_depth(K, pair[f"cam_from_world{i}"])
        pair[f"mask{i}"] = pair[f"depth{i}"] > 0
    rng = np.random.default_rng(3)
    kps = []
    for i in (0, 1):
        ys, xs = np.nonzero(pair[f"mask{i}"][2:-2, 2:-2])
        pick = rng.choice(len(xs), 150, replace=False)
        kps.append(np.stack([xs[pick] + 2, ys[pick] + 2], 1) + rng.uniform(-0.4, 0.4, (150, 2)))
    gt0, gt1 = groundtruth.match_labels(kps[0], kps[1], pair)
    sw1, sw0 = groundtruth.match_labels(kps[1], kps[0], swapped(pair))
    np.testing.assert_array_equal(sw0, gt0)
    np.testing.assert_array_equal(sw1, gt1)
    # some keypoints of each view leave the other image, and they are unmatched
    cfg = groundtruth.GTConfig()
    for i, j in ((0, 1), (1, 0)):
        _, has_depth, inside, _, _ = groundtruth._reproject(
            kps[i], pair[f"depth{i}"], pair[f"mask{i}"], pair[f"K{i}"], pair[f"cam_from_world{i}"],
            pair[f"depth{j}"], pair[f"K{j}"], pair[f"cam_from_world{j}"], cfg)
        gt = (gt0, gt1)[i]
        outside = has_depth & ~inside
        assert outside.sum() > 5, f"view {i}"
        assert np.all(gt[outside] == -1), f"view {i}: {np.unique(gt[outside])}"
    # the same rule for homography pairs: swapping the images (and inverting H) swaps the labels
    H = np.array([[1.0, 0.05, 60.0], [-0.02, 1.0, 10.0], [0.0, 0.0, 1.0]])
    a, b = rng.uniform([0, 0], [320, 240], (80, 2)), rng.uniform([0, 0], [200, 160], (90, 2))
    h0, h1 = groundtruth.homography_labels(a, b, H, (200, 160), (320, 240))
    s1, s0 = groundtruth.homography_labels(b, a, np.linalg.inv(H), (320, 240), (200, 160))
    np.testing.assert_array_equal(s0, h0)
    np.testing.assert_array_equal(s1, h1)
    assert (h1 == -1).sum() > 0
