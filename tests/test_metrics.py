import numpy as np
import pytest

from lfm3d import evaluation, geometry, metrics, report, statistics
from lfm3d.experiments import rows
from lfm3d.experiments.rows import GT_MATCHES


def test_precision_of_planted_outliers():
    rng = np.random.default_rng(0)
    n = 200
    gt0 = rng.permutation(n)                 # every keypoint has a true match
    gt0[:20] = -2                            # 20 ignored keypoints
    matches0 = gt0.copy()
    matches0[:20] = 5                        # predictions from ignored keypoints do not count
    wrong = rng.choice(np.arange(20, n), 45, replace=False)   # 45 of 180 counted are wrong
    matches0[wrong] = (gt0[wrong] + 1) % n
    matches0[rng.choice(np.setdiff1d(np.arange(20, n), wrong), 15, replace=False)] = -1   # 15 not predicted
    p, r = metrics.precision_recall(matches0, gt0)
    assert p == pytest.approx((180 - 45 - 15) / (180 - 15))
    assert r == pytest.approx((180 - 45 - 15) / 180)


def test_pr_curve_sweeps_confidence():
    gt0 = np.array([0, 1, 2, 3, -1, -1])
    matches0 = np.array([0, 1, 3, 3, 4, -1])
    scores = np.array([0.9, 0.6, 0.8, 0.2, 0.5, 0.0])
    record = {"method": "m", "pair": 0, "matches0": matches0, "scores0": scores, "gt0": gt0}
    c = statistics.pr_curve([record], thresholds=[0.0, 0.55, 0.85, 0.95])
    # t=0: 5 predicted (3 correct) ; t=.55: 0,1,2 (2 correct) ; t=.85: 0 ; t=.95: none
    np.testing.assert_allclose(c["precision"], [3 / 5, 2 / 3, 1.0, np.nan])
    np.testing.assert_allclose(c["recall"], [3 / 4, 2 / 4, 1 / 4, 0.0])


def test_auc_on_hand_computed_errors():
    # sorted errors 1, 3, 10 -> curve (0,0),(1,1/3),(3,2/3) closed at t=5 with 2/3:
    # area = 1/6 + 1 + 4/3 = 2.5, over 5 -> 50 %
    assert metrics.pose_auc([10.0, 1.0, 3.0], 5.0) == pytest.approx(50.0)
    assert metrics.pose_auc([0.0, 0.0], 20.0) == pytest.approx(100.0)
    assert metrics.pose_auc([180.0], 5.0) == 0.0
    assert metrics.accuracy_at([1.0, 3.0, 10.0, 180.0], 5.0) == 50.0


def test_bootstrap_intervals_contain_the_estimate_and_shrink():
    rng = np.random.default_rng(1)
    small, large = rng.uniform(0, 30, 30), rng.uniform(0, 30, 3000)
    v, lo, hi = metrics.bootstrap_ci(small, lambda e: metrics.accuracy_at(e, 10), n_boot=500)
    assert lo <= v <= hi
    _, lo2, hi2 = metrics.bootstrap_ci(large, lambda e: metrics.accuracy_at(e, 10), n_boot=500)
    assert hi2 - lo2 < hi - lo
    assert metrics.bootstrap_ci(small, np.mean, seed=3) == metrics.bootstrap_ci(small, np.mean, seed=3)


def test_paired_bootstrap_resolves_a_consistent_small_difference():
    rng = np.random.default_rng(2)
    base = rng.uniform(0, 40, 300)
    better = np.maximum(base - 1.0, 0)       # every pair 1 deg better: a small paired gain
    d, lo, hi = metrics.paired_bootstrap_diff(better, base, np.mean, n_boot=500)
    assert d == pytest.approx(-np.mean(base - better))
    assert hi < 0, "paired resampling resolves the consistent difference"
    _, ulo, uhi = metrics.bootstrap_ci(better, np.mean, n_boot=500)
    assert (uhi - ulo) > 5 * (hi - lo)
    with pytest.raises(ValueError, match="same pairs"):
        metrics.paired_bootstrap_diff(base[:10], base[:11], np.mean)


def synthetic_scene(rng, n=80, angle=40.0):
    X = rng.uniform(-0.2, 0.2, (n, 3))
    K = geometry.intrinsics(300.0, 310.0, 128.0, 120.0)
    eyes = [np.array([0.8, 0.0, 0.2]), 0.8 * np.array([np.cos(np.radians(angle)), np.sin(np.radians(angle)), 0.25])]
    cams = [geometry.look_at(e, np.zeros(3), np.array([0, 0, 1.0])) for e in eyes]
    uv = [geometry.project(K, c, X)[0] for c in cams]
    return K, cams, uv


def test_relative_pose_from_exact_and_contaminated_matches():
    rng = np.random.default_rng(3)
    K, cams, (uv0, uv1) = synthetic_scene(rng)
    T = geometry.relative_pose(*cams)
    R, t, inl = metrics.estimate_relative_pose(uv0, uv1, K, K)
    rot, tra = metrics.relative_pose_error(T, R, t)
    assert rot < 0.05 and tra < 0.5
    uv1_bad = uv1.copy()
    uv1_bad[:20] = rng.uniform(0, 256, (20, 2))              # 25 % outliers
    R, t, inl = metrics.estimate_relative_pose(uv0, uv1_bad, K, K)
    assert metrics.relative_pose_error(T, R, t)[0] < 0.5
    assert inl[20:].mean() > 0.9 and inl[:20].mean() < 0.3


def test_pose_failures_and_bad_intrinsics():
    rng = np.random.default_rng(4)
    K, cams, (uv0, uv1) = synthetic_scene(rng, n=4)
    assert metrics.estimate_relative_pose(uv0, uv1, K, K) is None            # too few matches
    assert metrics.relative_pose_error(np.eye(4), None, None) == (180.0, 180.0)
    with pytest.raises(ValueError, match="K1"):
        metrics.estimate_relative_pose(uv0, uv1, K, K[:2])
    with pytest.raises(ValueError, match="not an intrinsic"):
        metrics.estimate_relative_pose(uv0, uv1, np.diag([-1.0, 1.0, 1.0]), K)
    with pytest.raises(ValueError, match="matched point lists"):
        metrics.estimate_relative_pose(uv0, uv1[:3], K, K)


def test_evaluate_pipeline_on_planted_matches(tmp_path):
    """A callable matcher returning the planted correspondences: ~0 rotation error; a matcher
    returning nothing: a 180 deg failure; tables computed from the records."""
    rng = np.random.default_rng(5)
    K, cams, (uv0, uv1) = synthetic_scene(rng)
    pair = {"rgb0": np.zeros((240, 256, 3), np.uint8), "rgb1": np.zeros((240, 256, 3), np.uint8),
            "K0": K, "K1": K, "cam_from_world0": cams[0], "cam_from_world1": cams[1], "name": "planted"}
    perm = rng.permutation(len(uv1))
    feats = ({"keypoints": uv0.astype(np.float32)}, {"keypoints": uv1[perm].astype(np.float32)})
    planted = evaluation.Method("planted", "none", lambda p, f0, f1: (np.argsort(perm), np.ones(len(perm))))
    empty = evaluation.Method("empty", "none", lambda p, f0, f1: (np.full(len(perm), -1), np.zeros(len(perm))))
    labels = (np.argsort(perm), perm)
    good = evaluation.evaluate_pair(pair, planted, feats, labels, keep_matches=True)
    curve = statistics.pr_curve([{**good, "pair": 0}], [0.5, 1.0])
    np.testing.assert_allclose(curve["precision"], [1.0, 1.0])
    good = {k: v for k, v in good.items() if k not in ("matches0", "scores0", "gt0")}
    bad = evaluation.evaluate_pair(pair, empty, feats, labels)
    assert good["rot_err"] < 0.05 and good["precision"] == 1.0 and good["recall"] == 1.0
    assert bad["rot_err"] == 180.0 and bad["n_matches"] == 0 and bad["recall"] == 0.0
    assert np.isnan(bad["precision"])            # nothing predicted: precision undefined
    truth = evaluation.evaluate_pair(pair, GT_MATCHES, feats, labels)   # the labels as matches
    assert truth["rot_err"] < 0.05 and truth["precision"] == 1.0 and truth["recall"] == 1.0
    assert truth["n_matches"] == len(perm)
    with pytest.raises(ValueError, match="needs the features' labels"):
        evaluation.evaluate_pair(pair, GT_MATCHES, feats, None)

    records = []
    for k, err in enumerate([1.0, 3.0, 10.0, 180.0]):
        records.append({**good, "pair": k, "method": "A", "rot_err": err})
        records.append({**good, "pair": k, "method": "B", "rot_err": err + 6.0})
    rows = {r["method"]: r for r in statistics.summarize(records, n_boot=200)}
    assert rows["A"]["Acc@5"] == 50.0 and rows["B"]["Acc@5"] == 0.0 and rows["B"]["Acc@10"] == 50.0
    assert rows["A"]["AUC@5"] == pytest.approx(metrics.pose_auc([1, 3, 10, 180], 5))
    (diff,) = statistics.paired_differences(records, "A", "Acc@5", n_boot=200)
    assert diff["method"] == "B" and diff["difference"] == -50.0
    report.write_results({"planted": records}, tmp_path, "t", "planted", reference="A", n_boot=100)
    md = (tmp_path / "t.md").read_text()
    assert "| A | 4 | 50.0 [" in md and (tmp_path / "t.csv").exists() and (tmp_path / "t_pairs.csv").exists()


def test_source_nocs_feeds_pnp_like_the_oracle():
    """A NOCS source (view -> map, valid) plugs into the PnP rows; with the true NOCS it gives
    the oracle's pose, and it is called once per view even when several methods use it."""
    from scipy.spatial.transform import Rotation
    from test_groundtruth import two_view_sphere

    pair = two_view_sphere(100.0)
    S = np.eye(4)
    S[:3, :3] = 0.4 * Rotation.random(random_state=3).as_matrix()
    S[:3, 3] = -S[:3, :3] @ np.full(3, 0.5)
    for i in (0, 1):
        X = geometry.unproject_depth(pair[f"K{i}"], pair[f"cam_from_world{i}"], pair[f"depth{i}"])
        pair[f"nocs{i}"] = geometry.transform(np.linalg.inv(S), X.reshape(-1, 3)).reshape(X.shape).astype(np.float32)
        pair[f"rgb{i}"] = np.zeros((*pair[f"depth{i}"].shape, 3), np.uint8)
    calls = []

    def source(view):
        calls.append(1)
        i = 0 if view["rgb"] is pair["rgb0"] else 1
        return np.nan_to_num(pair[f"nocs{i}"]), view["mask"]

    maps = evaluation.source_nocs(source)
    method = evaluation.nocs_methods("test")[1]
    rec = evaluation.evaluate_pair(pair, method, None, nocs_maps=maps)
    rec_again = evaluation.evaluate_pair(pair, method, None, nocs_maps=maps)
    oracle = evaluation.evaluate_pair(pair, rows.DENSE_PNP, None)
    assert rec["rot_err"] == pytest.approx(oracle["rot_err"], abs=1e-6) and rec["rot_err"] < 0.1
    assert rec_again["rot_err"] == rec["rot_err"] and len(calls) == 2


def test_vectorized_summary_matches_the_scalar_definitions():
    rng = np.random.default_rng(6)
    errors = np.concatenate([rng.uniform(0, 25, 40), [180.0] * 10, [5.0, 10.0]])
    rows = rng.choice(errors, size=(7, len(errors)))
    for t in metrics.AUC_THRESHOLDS:
        np.testing.assert_allclose(metrics.pose_auc_rows(rows, t), [metrics.pose_auc(r, t) for r in rows])
    summary = metrics.pose_summary(errors, n_boot=300, seed=2)
    for t in (5.0, 10.0):
        assert summary[f"Acc@{t:g}"] == pytest.approx(
            metrics.bootstrap_ci(errors, lambda e: metrics.accuracy_at(e, t), n_boot=300, seed=2))
        assert summary[f"AUC@{t:g}"] == pytest.approx(
            metrics.bootstrap_ci(errors, lambda e: metrics.pose_auc(e, t), n_boot=300, seed=2))


def test_non_finite_errors_count_as_pose_failures():
    """A NaN or inf error is a failure (180 deg): never a NaN Acc / AUC."""
    errors = [1.0, 2.0, 3.0, float("nan")]
    summary = metrics.pose_summary(errors, n_boot=100)
    failed = metrics.pose_summary([1.0, 2.0, 3.0, 180.0], n_boot=100)
    assert all(np.isfinite(v).all() for v in summary.values())
    assert summary == failed
    assert metrics.pose_summary([float("inf"), -float("inf")], n_boot=50)["AUC@5"] == (0.0, 0.0, 0.0)
    assert metrics.pose_auc(errors, 5.0) == metrics.pose_auc([1.0, 2.0, 3.0, 180.0], 5.0)
    assert metrics.accuracy_at(errors, 5.0) == 75.0


def test_points_of_another_shape_are_rejected_not_reshaped():
    rng = np.random.default_rng(7)
    K, cams, (uv0, uv1) = synthetic_scene(rng, n=30)
    pts3 = np.concatenate([uv0, np.ones((30, 1))], 1)                       # (30,3): once read as (45,2)
    with pytest.raises(ValueError, match=r"pts0 must be .*\(N, 2\).*\(30, 3\)"):
        metrics.estimate_relative_pose(pts3, np.concatenate([uv1, uv1[:15]]), K, K)
    with pytest.raises(ValueError, match=r"pts1 must be .*\(60,\)"):
        metrics.estimate_relative_pose(uv0, uv1.ravel(), K, K)
    bad = uv1.copy()
    bad[3, 0] = np.inf
    with pytest.raises(ValueError, match=r"pts1 must be .*finite"):
        metrics.estimate_relative_pose(uv0, bad, K, K)
    with pytest.raises(ValueError, match=r"pts must be .*\(30, 3\)"):
        metrics.normalize_points(pts3, K)


def test_pose_needs_enough_well_spread_inliers():
    """~100 noise-free matches give the planted pose; 6 (where the 5-point solver's solutions are
    ambiguous: 15-150 deg errors) or collinear points give a failure (None), not a wrong pose."""
    rng = np.random.default_rng(8)
    K, cams, (uv0, uv1) = synthetic_scene(rng, n=100, angle=60.0)
    T = geometry.relative_pose(*cams)
    R, t, inl = metrics.estimate_relative_pose(uv0, uv1, K, K)
    assert metrics.relative_pose_error(T, R, t)[0] < 1.0 and inl.mean() > 0.9
    cfg = metrics.PoseConfig()
    assert cfg.min_inliers > 6 and cfg.min_spread > 0
    for seed in range(10):
        K, cams, (uv0, uv1) = synthetic_scene(np.random.default_rng(100 + seed), n=6, angle=60.0)
        assert metrics.estimate_relative_pose(uv0, uv1, K, K) is None
    # 3D points on a line: collinear in both images
    s = rng.uniform(-1, 1, (100, 1))
    X = np.array([0.02, -0.03, 0.01]) + s * np.array([0.15, 0.1, 0.05])
    uv = [geometry.project(K, c, X)[0] for c in cams]
    assert metrics.estimate_relative_pose(uv[0], uv[1], K, K) is None
    # points on a plane through camera 1's centre: spread in view 0, on a line in view 1
    c1 = geometry.camera_center(cams[1]) / np.linalg.norm(geometry.camera_center(cams[1]))
    up = np.array([0.0, 0.0, 1.0]) - c1[2] * c1                         # in the plane, across c1
    X = rng.uniform(-0.15, 0.15, (100, 1)) * c1 + rng.uniform(-0.15, 0.15, (100, 1)) * up / np.linalg.norm(up)
    uv = [geometry.project(K, c, X)[0] for c in cams]
    spreads = [metrics.inlier_spread(metrics.normalize_points(p, K)) for p in uv]
    assert spreads[0] > 5 * cfg.min_spread and spreads[1] < 1e-6
    assert metrics.estimate_relative_pose(uv[0], uv[1], K, K) is None


def test_cluster_bootstrap_pools_pixels_of_resampled_instances():
    # instance A: 1 pixel of error 10; instance B: 99 pixels of error 0 -> pooled mean 0.1.
    # Resamples of two instances: AA (p=1/4) -> 10, BB (1/4) -> 0, AB/BA (1/2) -> 0.1.
    sums, counts = np.array([[10.0, 1.0], [0.0, 2.0]]), np.array([1, 99])
    mean, lo, hi = metrics.cluster_bootstrap_mean(sums, counts, n_boot=4000, seed=0)
    assert np.allclose(mean, [0.1, 3.0 / 100])
    assert lo[0] == 0.0 and hi[0] == 10.0                      # both ends are single-instance resamples
    idx = metrics.bootstrap_indices(2, 4000, 0)
    stats = sums[idx, 0].sum(1) / counts[idx].sum(1)
    assert set(np.round(stats, 6)) == {0.0, 0.1, 10.0}
    assert abs((stats == 0.1).mean() - 0.5) < 0.03
    one = metrics.cluster_bootstrap_mean(np.array([[2.0]]), np.array([4]))
    assert one[0][0] == one[1][0] == one[2][0] == 0.5           # one instance: no spread


def test_cluster_bootstrap_of_pairs_resamples_whole_instances():
    # 4 instances of 16 pairs, each instance all successes or all failures: a pair-level
    # bootstrap believes in 64 independent pairs; the cluster bootstrap sees 4 instances, and
    # with equal cluster sizes it is exactly the bootstrap of the 4 instance means (same draws).
    clusters = np.repeat(["shoe/0", "shoe/1", "shoe/2", "shoe/3"], 16)
    errors = np.repeat([1.0, 1.0, 90.0, 1.0], 16)
    for idx in metrics.bootstrap_indices(64, 50, 0, clusters):
        taken = np.bincount(idx, minlength=64).reshape(4, 16)
        assert (taken == taken[:, :1]).all()                  # every pair of a drawn instance, as often
        assert len(idx) % 16 == 0
    acc = metrics.pose_summary(errors, 2000, 0, clusters=clusters)["Acc@10"]
    by_instance = metrics.pose_summary(np.array([1.0, 1.0, 90.0, 1.0]), 2000, 0)["Acc@10"]
    assert acc == pytest.approx(by_instance)
    assert acc[0] == 75.0 and acc[1] == 25.0 and acc[2] == 100.0
    pairs = metrics.pose_summary(errors, 2000, 0)["Acc@10"]
    assert pairs[2] - pairs[1] < 0.5 * (acc[2] - acc[1])       # pair bootstrap: far too narrow
    with pytest.raises(ValueError, match="3 labels for 64 pairs"):
        metrics.bootstrap_indices(64, 5, 0, clusters[:3])


def test_summaries_bootstrap_over_the_records_instances():
    recs = [{"method": m, "pair": k, "name": f"p{k}", "instance": f"shoe/{k // 8}", "rot_err": e, "n_matches": 10,
             "predicted": 10, "correct": 5, "gt": 10}
            for m, bad in (("a", 2), ("b", -1)) for k, e in enumerate(np.where(np.arange(32) // 8 == bad, 90.0, 1.0))]
    row = {r["method"]: r for r in statistics.summarize(recs)}
    assert row["a"]["instances"] == 4 and row["a"]["Acc@10"] == 75.0 and row["a"]["Acc@10_lo"] == 25.0
    diff = statistics.paired_differences(recs, "b", "Acc@10")[0]
    assert diff["instances"] == 4 and diff["difference"] == -25.0 and diff["hi"] == 0.0
    real = [{**r, "instance": ""} for r in recs]
    assert statistics.summarize(real)[0]["instances"] == 32            # real pairs: each its own cluster


def test_band_rows_split_records_at_band_edges_and_close_the_last_band():
    recs = [{"method": "m", "pair": k, "instance": f"shoe/{k % 2}", "angle": a, "rot_err": e}
            for k, (a, e) in enumerate([(0.0, 1.0), (29.9, 90.0), (30.0, 1.0), (60.0, 1.0), (61.0, 90.0)])]
    rows = statistics.band_rows(recs, ((0.0, 30.0), (100.0, 110.0), (30.0, 60.0)), "Acc@15", n_boot=50)
    by = {r["band"]: r for r in rows}
    assert list(by) == ["0–30°", "30–60°"]                      # empty band left out; 60.0 in the closed last...
    assert by["0–30°"]["pairs"] == 2 and by["0–30°"]["Acc@15"] == 50.0 and by["0–30°"]["instances"] == 2
    assert by["30–60°"]["pairs"] == 2 and by["30–60°"]["Acc@15"] == 100.0   # ...band, 61 in none
    assert metrics.in_band([0, 30, 60], 30, 60).tolist() == [False, True, False]
    assert metrics.in_band([0, 30, 60], 30, 60, closed=True).tolist() == [False, True, True]


def test_the_ground_truth_row_is_skipped_on_real_pairs_and_real_pairs_are_their_own_clusters():
    rng = np.random.default_rng(5)
    K, cams, (uv0, uv1) = synthetic_scene(rng)
    real = {"rgb0": np.zeros((240, 256, 3), np.uint8), "rgb1": np.zeros((240, 256, 3), np.uint8), "K0": K, "K1": K,
            "cam_from_world0": cams[0], "cam_from_world1": cams[1], "name": "photo", "category": "temple",
            "instance": 0}
    feats = ({"keypoints": uv0.astype(np.float32), "descriptors": np.eye(len(uv0), dtype=np.float32)},
             {"keypoints": uv1.astype(np.float32), "descriptors": np.eye(len(uv1), dtype=np.float32)})
    recs = evaluation.evaluate_pairs([real, real], [GT_MATCHES, evaluation.Method("mnn", "x", "mnn")], 64,
                                     features_of=lambda k, pair, extractor: (*feats, None))
    assert [r["method"] for r in recs] == ["mnn", "mnn"]
    assert [r["instance"] for r in recs] == ["", ""] and statistics.summarize(recs)[0]["instances"] == 2


def _disturb_process_rngs(seed: int) -> None:
    """Draw from, and reseed, every process-wide generator an evaluation could meet."""
    import random

    import cv2
    import torch

    cv2.setRNGSeed(seed)
    cv2.randu(np.zeros((50, 50)), 0, 1)
    np.random.seed(seed)
    np.random.rand(7)
    random.seed(seed)
    torch.manual_seed(seed)
    torch.rand(5)


def hard_matches(seed: int, n: int = 93, outliers: int = 60):
    """Matches where RANSAC has a real choice: two thirds outliers, 1.5 px noise on the rest."""
    rng = np.random.default_rng(seed)
    K, cams, (uv0, uv1) = synthetic_scene(rng, n)
    uv1 = uv1 + rng.normal(0, 1.5, uv1.shape)
    uv1[:outliers] = rng.uniform(0, 256, (outliers, 2))
    return uv0, uv1, K


def test_pose_solver_ignores_prior_draws_of_the_process_rngs():
    """The same matches give bit-identical poses and inliers whatever was drawn before."""
    for scene in range(4):
        uv0, uv1, K = hard_matches(scene)
        answers = []
        for seed in (1, 2, 12345):
            _disturb_process_rngs(seed)
            est = metrics.estimate_relative_pose(uv0, uv1, K, K)
            answers.append(None if est is None else tuple(np.asarray(a).tobytes() for a in est))
        assert answers[0] == answers[1] == answers[2], scene
