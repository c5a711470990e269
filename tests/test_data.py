"""Pairs and datasets against geometric truth, determinism, resume, sharding, homographies."""
import json
import os
import shutil

import cv2
import numpy as np
import pytest
from test_render import ray_box_hits, textured_box

from lfm3d import data as D
from lfm3d import geometry as g
from lfm3d import io
from lfm3d import render as R
from lfm3d import shards


@pytest.fixture(scope="module")
def renderer():
    with R.Renderer() as r:
        yield r


@pytest.fixture
def boxes(monkeypatch):
    """Datasets build their objects through `data.cached_object`: use textured boxes."""
    monkeypatch.setattr(D, "cached_object", lambda category, instance, seed=0, source="procedural": textured_box(
        seed=instance, category=category, instance=instance))
    rng = np.random.default_rng(5)
    photos = tuple(rng.integers(0, 256, size=(60, 90, 3), dtype=np.uint8) for _ in range(2))
    monkeypatch.setattr(D, "background_images", lambda: photos)


def views_of(pair):
    return [R.View(*(pair[f"{k}{i}"] for k in D.PAIR_KEYS)) for i in (0, 1)]


def bilinear(image, uv):
    """image (H,W[,C]) sampled at uv (N,2) and whether all 4 neighbours exist."""
    H, W = image.shape[:2]
    u0, v0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (u0 >= 0) & (v0 >= 0) & (u0 + 1 < W) & (v0 + 1 < H)
    u0, v0 = np.clip(u0, 0, W - 2), np.clip(v0, 0, H - 2)
    a, b = uv[:, 0] - u0, uv[:, 1] - v0
    if image.ndim == 3:
        a, b = a[:, None], b[:, None]
    out = ((1 - a) * (1 - b) * image[v0, u0] + a * (1 - b) * image[v0, u0 + 1]
           + (1 - a) * b * image[v0 + 1, u0] + a * b * image[v0 + 1, u0 + 1])
    return out, ok


@pytest.fixture(scope="module")
def wide_pairs(renderer):
    box = textured_box()
    rng = np.random.default_rng(7)
    return box, [D.sample_pair(box, rng, (90.0, 120.0), renderer, image_size=160) for _ in range(4)]


def test_pair_keys_types_and_angle_band(wide_pairs):
    box, pairs = wide_pairs
    for pair in pairs:
        for i in (0, 1):
            H, W = pair[f"depth{i}"].shape
            assert pair[f"rgb{i}"].shape == (H, W, 3) and pair[f"rgb{i}"].dtype == np.uint8
            assert pair[f"depth{i}"].dtype == np.float32 and pair[f"mask{i}"].dtype == bool
            assert pair[f"nocs{i}"].dtype == np.float32 and pair[f"nocs{i}"].shape == (H, W, 3)
            assert pair[f"K{i}"].shape == (3, 3) and pair[f"cam_from_world{i}"].shape == (4, 4)
            assert max(H, W) == 160
        angle = g.optical_axis_angle(pair["cam_from_world0"], pair["cam_from_world1"])
        assert 90.0 <= angle <= 120.0 and np.isclose(angle, pair["angle"])
        assert pair["category"] == "box" and pair["instance"] == 0
        assert np.array_equal(pair["world_from_nocs"], box.world_from_nocs)


def test_other_angle_band():
    box = textured_box()
    rng = np.random.default_rng(0)
    with R.Renderer() as r:
        for _ in range(3):
            pair = D.sample_pair(box, rng, (20.0, 30.0), r, image_size=64)
            assert 20.0 <= g.optical_axis_angle(pair["cam_from_world0"], pair["cam_from_world1"]) <= 30.0
    with pytest.raises(ValueError):
        D.sample_pair(box, rng, (120.0, 90.0))


def test_view0_depth_reprojects_onto_view1_depth_surface_subpixel(wide_pairs):
    for _, pair in [(None, p) for p in wide_pairs[1]]:
        v0, v1 = views_of(pair)
        uv0, uv1, ok = D.covisible(v0, v1)
        assert ok.mean() >= 0.1 and D.covisible_fraction(v1, v0) >= 0.1  # the sampler's guarantee
        X0 = g.unproject(v0.K, v0.cam_from_world, uv0[ok].astype(float), v0.depth[uv0[ok, 1], uv0[ok, 0]].astype(float))
        # view 1's surface at the projected location (bilinear in its world points, only where all
        # four neighbours lie on the object and on the same face: depth jumps are skipped)
        X1_map = g.unproject_depth(v1.K, v1.cam_from_world, v1.depth)
        X1, inside = bilinear(np.nan_to_num(X1_map), uv1[ok])
        m, _ = bilinear(v1.mask.astype(float), uv1[ok])
        good = inside & (m == 1.0)
        z1 = g.transform(v1.cam_from_world, X0[good])[:, 2]
        err_px = np.linalg.norm(X1[good] - X0[good], axis=1) * v1.K[0, 0] / z1
        assert good.sum() > 50
        assert np.median(err_px) < 0.1 and err_px.mean() < 0.5


def test_nocs_equals_inverse_world_from_nocs_of_unprojected_point_and_ray_box(wide_pairs):
    box, pairs = wide_pairs
    for pair in pairs:
        for i in (0, 1):
            K, T, depth, nocs = pair[f"K{i}"], pair[f"cam_from_world{i}"], pair[f"depth{i}"], pair[f"nocs{i}"]
            X = g.unproject_depth(K, T, depth)
            mask = pair[f"mask{i}"]
            expected = g.transform(np.linalg.inv(pair["world_from_nocs"]), X[mask])
            assert np.allclose(nocs[mask], np.clip(expected, 0, 1), atol=1e-6)
            assert np.isnan(nocs[~mask]).all() and np.nanmin(nocs) >= 0 and np.nanmax(nocs) <= 1
            # independent: the surface point is where the pixel's ray first hits the box
            v, u = np.nonzero(mask)
            hits = ray_box_hits(K, T, np.stack([u, v], 1).astype(float))
            hit = np.isfinite(hits[:, 0])
            err = np.abs(g.transform(box.nocs_from_world, hits[hit]) - nocs[v[hit], u[hit]])
            assert hit.mean() > 0.98 and np.median(err) < 1e-4


def test_covisible_fraction_rule(renderer):
    box = textured_box()
    K = g.intrinsics(120, 120, 63.5, 47.5)
    front = R.Camera(K, g.look_at([0.8, 0, 0], [0, 0, 0], [0, 0, 1]), 128, 96)
    back = R.Camera(K, g.look_at([-0.8, 0, 0], [0, 0, 0], [0, 0, 1]), 128, 96)
    # from the side, with the principal point moved so that part of the box leaves the frame
    side = R.Camera(g.intrinsics(120, 120, 18.0, 47.5), g.look_at([0.6, 0.6, 0], [0, 0, 0], [0, 0, 1]), 128, 96)
    vf, vb, vs = (renderer.render(box, c) for c in (front, back, side))
    assert D.covisible_fraction(vf, vf) == 1.0
    assert D.covisible_fraction(vf, vb) == 0.0  # only the +x face vs only the -x face
    # expected: the front's surface points (ray-box) that land inside the side image (the +x
    # face faces the side camera, and a box does not occlude itself)
    v, u = np.nonzero(vf.mask)
    uv, _ = g.project(side.K, side.cam_from_world, ray_box_hits(front.K, front.cam_from_world, np.stack([u, v], 1).astype(float)))
    inside = (np.rint(uv[:, 0]) >= 0) & (np.rint(uv[:, 0]) < 128) & (np.rint(uv[:, 1]) >= 0) & (np.rint(uv[:, 1]) < 96)
    assert 0.2 < inside.mean() < 0.8
    assert abs(D.covisible_fraction(vf, vs) - inside.mean()) < 0.03


def test_homography_pair_maps_a_marker_exactly():
    rng = np.random.default_rng(0)
    photo = np.full((240, 240, 3), 30, np.uint8)
    yy, xx = np.mgrid[0:240, 0:240]
    blob = np.exp(-((xx - 120.3) ** 2 + (yy - 119.6) ** 2) / (2 * 5.0 ** 2))
    photo[..., 1] = np.clip(30 + 220 * blob, 0, 255).astype(np.uint8)
    for _ in range(5):
        p = D.homography_pair(photo, rng, (96, 96))
        assert p["image0"].shape == p["image1"].shape == (96, 96, 3) and p["H"].shape == (3, 3)

        def centroid(img):
            w = np.clip(img[..., 1].astype(float) - 30, 0, None)
            w[w < 0.05 * w.max()] = 0
            return np.array([(w * xx[:96, :96]).sum(), (w * yy[:96, :96]).sum()]) / w.sum()

        c0 = centroid(p["image0"])
        predicted = g.apply_homography(p["H"], c0[None])[0]
        assert np.linalg.norm(centroid(p["image1"]) - predicted) < 0.3


def test_random_homography_is_plausible():
    rng = np.random.default_rng(1)
    size = (120, 80)
    ones = np.ones((80, 120), np.uint8)
    for _ in range(20):
        H = D.random_homography(rng, size)
        covered = cv2.warpPerspective(ones, H, size).mean()
        assert covered >= 0.45  # min_overlap 0.5 of the frame, up to pixel discretization
        assert np.linalg.det(H[:2, :2]) > 0  # no mirror


def small_config(**kw):
    base = dict(categories=("box", "crate"), instances=(0, 1), n_pairs=5, angle_range=(60.0, 90.0),
                image_size=48, seed=3, pairs_per_shard=2, backgrounds="plain")
    base.update(kw)
    return D.PairSetConfig(**base)


def shard_bytes(root):
    return {p.name: p.read_bytes() for p in sorted(root.iterdir())}


def test_write_pairs_deterministic_readable_and_assigned(tmp_path, boxes):
    cfg = small_config()
    a, b = tmp_path / "a", tmp_path / "b"
    D.write_pairs(a, cfg, progress=False)
    D.write_pairs(b, cfg, progress=False)
    assert shard_bytes(a) == shard_bytes(b)
    assert sorted(shard_bytes(a)) == ["manifest.json", "shard-00000.npz", "shard-00001.npz", "shard-00002.npz"]
    ds = D.PairDataset(a)
    assert len(ds) == 5 and ds.params["angle_range"] == [60.0, 90.0]
    for j in range(5):
        pair = ds[j]
        assert pair["category"] == cfg.categories[j % 2] and pair["instance"] == cfg.instances[(j // 2) % 2]
        assert 60.0 <= g.optical_axis_angle(pair["cam_from_world0"], pair["cam_from_world1"]) <= 90.0
        assert pair["rgb0"].dtype == np.uint8 and pair["mask1"].dtype == bool
    assert np.array_equal(ds[-1]["depth0"], ds[4]["depth0"])
    with pytest.raises(IndexError):
        ds[5]
    # another seed gives other pairs; the same root with other parameters is refused
    D.write_pairs(tmp_path / "c", small_config(seed=4), progress=False)
    assert shard_bytes(tmp_path / "c")["shard-00000.npz"] != shard_bytes(a)["shard-00000.npz"]
    with pytest.raises(ValueError, match="different dataset"):
        D.write_pairs(a, small_config(seed=4), progress=False)


def test_resume_after_interruption_redoes_only_broken_shards(tmp_path, boxes):
    cfg = small_config()
    ref, root = tmp_path / "ref", tmp_path / "run"
    D.write_pairs(ref, cfg, progress=False)
    shutil.copytree(ref, root)
    # simulate a crash: shard 1 truncated, shard 2 missing, a leftover temporary file of shard 2
    data = (root / "shard-00001.npz").read_bytes()
    (root / "shard-00001.npz").write_bytes(data[: len(data) // 2])
    (root / "shard-00002.npz").unlink()
    (root / ".shard-00002.npz.abc123.tmp").write_bytes(b"partial")
    stale = os.path.getmtime(root / ".shard-00002.npz.abc123.tmp") - shards.STALE_TMP_SECONDS - 1
    os.utime(root / ".shard-00002.npz.abc123.tmp", (stale, stale))       # a dead writer's
    (root / ".shard-00001.npz.def456.tmp").write_bytes(b"in progress")  # a live writer's: kept
    untouched = (root / "shard-00000.npz").stat().st_mtime_ns
    with pytest.raises(io.CorruptFileError, match="shard-00001.npz"):
        D.PairDataset(root)[2]
    with pytest.raises(FileNotFoundError, match="shard-00002.npz"):
        D.PairDataset(root)[4]
    D.write_pairs(root, cfg, progress=False)
    assert (root / "shard-00000.npz").stat().st_mtime_ns == untouched
    assert (root / ".shard-00001.npz.def456.tmp").read_bytes() == b"in progress"
    (root / ".shard-00001.npz.def456.tmp").unlink()
    assert shard_bytes(root) == shard_bytes(ref)  # also: the stale temporary file was removed


def test_independent_shard_writers_compose(tmp_path, boxes):
    cfg = small_config()
    D.write_pairs(tmp_path / "full", cfg, progress=False)
    D.write_pairs(tmp_path / "split", cfg, shard=(1, 2), progress=False)
    assert sorted(p.name for p in (tmp_path / "split").glob("*.npz")) == ["shard-00001.npz"]
    assert D.PairDataset(tmp_path / "split").missing_shards() == ["shard-00000.npz", "shard-00002.npz"]
    D.write_pairs(tmp_path / "split", cfg, shard=(0, 2), progress=False)
    assert shard_bytes(tmp_path / "split") == shard_bytes(tmp_path / "full")
    with pytest.raises(ValueError):
        D.write_pairs(tmp_path / "split", cfg, shard=(2, 2), progress=False)


def test_unseen_categories_take_their_own_test_pair_count():
    """`unseen_test_pairs` sets the test pairs of an unseen category (release: 32), the seen
    ones keep `test_pairs`; 0 means `test_pairs` for both."""
    from dataclasses import replace

    from lfm3d.experiments import datasets
    from lfm3d.experiments.scales import get_scale
    from lfm3d.shapes import SEEN_CATEGORIES, UNSEEN_CATEGORIES

    smoke = get_scale("smoke")
    fewer = replace(smoke, data=replace(smoke.data, unseen_test_pairs=1))
    assert datasets.pair_config(fewer, "test", UNSEEN_CATEGORIES).n_pairs == len(UNSEEN_CATEGORIES)
    assert datasets.pair_config(fewer, "test", SEEN_CATEGORIES).n_pairs == smoke.data.test_pairs * len(SEEN_CATEGORIES)
    assert datasets.pair_config(smoke, "test", UNSEEN_CATEGORIES).n_pairs == smoke.data.test_pairs * 4
    with pytest.raises(ValueError, match="apart"):
        datasets.pair_config(fewer, "test", ("shoe", "chair"))
    release = get_scale("release").data
    assert (release.test_pairs, release.unseen_test_pairs, release.test_instances) == (64, 32, 16)


def test_ensure_pairs_uses_scale_splits_and_caches(tmp_path, monkeypatch, boxes):
    from lfm3d.experiments import datasets
    from lfm3d.experiments.scales import get_scale

    monkeypatch.setenv("LFM3D_RUNS", str(tmp_path))
    d = get_scale("smoke").data
    test = datasets.ensure_pairs("smoke", "test", categories=("box",), progress=False)
    assert len(test) == d.test_pairs
    held_out = range(d.train_instances, d.train_instances + d.test_instances)
    for j in range(len(test)):
        pair = test[j]
        assert pair["instance"] in held_out
        assert d.test_angle[0] <= pair["angle"] <= d.test_angle[1]
        assert max(pair["depth0"].shape) == d.image_size
    assert test.root.parent == tmp_path / "smoke" / "pairs"
    mtimes = {p: p.stat().st_mtime_ns for p in test.root.iterdir()}
    again = datasets.ensure_pairs("smoke", "test", categories=("box",), progress=False)
    assert again.root == test.root and {p: p.stat().st_mtime_ns for p in again.root.iterdir()} == mtimes
    train_cfg = datasets.pair_config("smoke", "train", ("box",))
    assert train_cfg.instances == tuple(range(d.train_instances)) and train_cfg.angle_range == d.train_angle
    val_cfg = datasets.pair_config("smoke", "val", ("box",))   # held-out training-range instances, test band
    assert val_cfg.instances == tuple(range(*get_scale("smoke").train.val_instances))
    assert val_cfg.angle_range == d.test_angle and not set(val_cfg.instances) & set(train_cfg.instances)
    with pytest.raises(ValueError, match="split"):
        datasets.pair_config("smoke", "validation", ("box",))


def test_homography_dataset_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    photos = [rng.integers(0, 256, size=(100, 140, 3), dtype=np.uint8) for _ in range(2)]
    cfg = D.HomographySetConfig(n_pairs=3, image_size=32, seed=1, pairs_per_shard=2)
    D.write_homography_pairs(tmp_path / "h", cfg, photos=photos, progress=False)
    D.write_homography_pairs(tmp_path / "h2", cfg, photos=photos, progress=False)
    assert shard_bytes(tmp_path / "h") == shard_bytes(tmp_path / "h2")
    ds = shards.ShardDataset(tmp_path / "h")
    assert len(ds) == 3 and ds[2]["image1"].shape == (32, 32, 3) and ds[2]["H"].shape == (3, 3)


def test_cli_render_pair_and_categories(tmp_path, boxes, monkeypatch, capsys):
    from lfm3d import shapes
    from lfm3d.__main__ import main

    monkeypatch.setattr(shapes, "CATEGORIES", ("box", "crate"))
    assert main(["categories"]) == 0
    assert capsys.readouterr().out.split() == ["box", "crate"]
    out = tmp_path / "pair.npz"
    args = ["render-pair", "--category", "box", "--seed", "4", "--out", str(out), "--min-angle", "40",
            "--max-angle", "50", "--image-size", "64"]
    assert main(args) == 0
    pair = io.load_npz(out)
    for key in ("rgb", "depth", "mask", "nocs", "K", "cam_from_world"):
        assert f"{key}0" in pair and f"{key}1" in pair
    assert pair["world_from_nocs"].shape == (4, 4)
    assert 40 <= g.optical_axis_angle(pair["cam_from_world0"], pair["cam_from_world1"]) <= 50
    first = out.read_bytes()
    assert main(args) == 0 and out.read_bytes() == first  # the seed fixes the pair
    assert main(["render-pair", "--category", "nope", "--out", str(tmp_path / "x.npz")]) == 2
    assert "unknown category" in capsys.readouterr().err
    assert main(["write-pairs", "--shard", "3/2"]) == 2
    assert capsys.readouterr().err.startswith("lfm3d write-pairs: --shard: K/N needs 0 <= K < N")


def test_cli_write_pairs_shards(tmp_path, boxes, monkeypatch):
    from lfm3d.__main__ import main
    from lfm3d import shapes

    monkeypatch.setattr(shapes, "CATEGORIES", (*shapes.CATEGORIES, "box"))    # --categories takes known names

    monkeypatch.setenv("LFM3D_RUNS", str(tmp_path))
    assert main(["write-pairs", "--scale", "smoke", "--split", "test", "--categories", "box", "--shard", "0/2"]) == 0
    root = next((tmp_path / "smoke" / "pairs").iterdir())
    assert sorted(p.name for p in root.glob("*.npz")) == ["shard-00000.npz"]


WRITER = """
import sys
sys.path.insert(0, {tests!r})
from lfm3d import data as D
from test_render import textured_box
D.cached_object = lambda category, instance, seed=0, source="procedural": textured_box(seed=instance, category=category, instance=instance)
D.write_pairs({root!r}, D.PairSetConfig(**{config!r}), progress=False)
"""


def test_killed_writer_leaves_no_truncated_shard_and_rerun_completes(tmp_path, boxes):
    import dataclasses
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    cfg = small_config(n_pairs=8, pairs_per_shard=1, image_size=64)
    root = tmp_path / "killed"
    script = WRITER.format(tests=str(Path(__file__).parent), root=str(root),
                           config={k: v for k, v in dataclasses.asdict(cfg).items() if k != "cameras"})
    child = subprocess.Popen([sys.executable, "-c", script], cwd=Path(__file__).parent.parent)
    try:
        deadline = time.time() + 60
        while not (root / "shard-00002.npz").exists() and child.poll() is None and time.time() < deadline:
            time.sleep(0.01)
        child.send_signal(signal.SIGKILL)
    finally:
        child.wait()
    written = sorted(root.glob("shard-*.npz"))
    assert 3 <= len(written) < 8  # killed mid-way
    for path in written:  # whatever exists is whole
        io.load_npz(path)
    D.write_pairs(tmp_path / "ref", cfg, progress=False)
    D.write_pairs(root, cfg, progress=False)
    assert shard_bytes(root) == shard_bytes(tmp_path / "ref")


def tiny_items(rng, indices):
    """Items of varying image size (like the views' aspect ratios), a scalar and a string."""
    return [{"image": rng.integers(0, 256, (8 + j % 3, 10, 3), dtype=np.uint8), "angle": float(j) + 0.5,
             "H": np.eye(3) * j, "name": f"item{j}"} for j in indices]


def rewrite_shard(path, change):
    arrays = io.load_npz(path)
    change(arrays)
    io.save_npz(path, arrays)


def test_shard_schema_is_recorded_checked_on_read_and_repaired_on_write(tmp_path):
    ref, root = tmp_path / "ref", tmp_path / "run"
    schema = {"image": ("u", (None, None, 3)), "angle": ("f", ()), "H": ("f", (3, 3)), "name": ("U", ())}
    for folder in (ref, root):
        shards.write_shards(folder, "tiny", {"seed": 0}, 5, 2, tiny_items, progress=False, schema=schema)
    manifest = shards.ShardDataset(root).manifest
    assert manifest["schema"]["image"] == {"kind": "u", "shape": [None, None, 3]}
    assert manifest["schema"]["H"] == {"kind": "f", "shape": [3, 3]}

    def renamed(a):
        a["0001_angel"] = a.pop("0001_angle")

    def string_angle(a):
        a["0000_angle"] = np.asarray("2.5")

    def wrong_shape(a):
        a["0000_H"] = np.eye(4)

    for shard, change, key in ((1, renamed, "angle"), (0, string_angle, "angle"), (2, wrong_shape, "H")):
        name = f"shard-{shard:05d}.npz"
        rewrite_shard(root / name, change)
        with pytest.raises(io.CorruptFileError, match=rf"{name}.*'{key}'"):
            shards.ShardDataset(root)[2 * shard]
        if key == "angle":
            with pytest.raises(io.CorruptFileError, match=rf"{name}.*'{key}'"):
                shards.ShardDataset(root).column("angle")
        untouched = {p.name: p.stat().st_mtime_ns for p in root.glob("shard-*.npz") if p.name != name}
        shards.write_shards(root, "tiny", {"seed": 0}, 5, 2, tiny_items, progress=False, schema=schema)
        assert shard_bytes(root) == shard_bytes(ref), f"{name} repaired"
        assert {p: (root / p).stat().st_mtime_ns for p in untouched} == untouched
    # without a declared schema, dtype kinds and ranks are inferred from the items and checked too
    inferred = tmp_path / "inferred"
    shards.write_shards(inferred, "tiny", {"seed": 0}, 5, 2, tiny_items, progress=False)
    assert shards.ShardDataset(inferred).manifest["schema"]["image"] == {"kind": "u", "shape": [None, None, None]}
    rewrite_shard(inferred / "shard-00001.npz", renamed)
    with pytest.raises(io.CorruptFileError, match=r"shard-00001.npz.*'angle'"):
        shards.ShardDataset(inferred)[3]
    shards.write_shards(inferred, "tiny", {"seed": 0}, 5, 2, tiny_items, progress=False)
    assert shards.ShardDataset(inferred)[3]["angle"] == 3.5
    bad = lambda rng, indices: [{**item, "angle": "x"} for item in tiny_items(rng, indices)]
    with pytest.raises(ValueError, match=r"shard-00000.npz.*'angle'"):
        shards.write_shards(tmp_path / "bad", "tiny", {"seed": 0}, 5, 2, bad, progress=False, schema=schema)


def test_cli_write_pairs_repairs_a_shard_of_the_wrong_schema(tmp_path, boxes, monkeypatch):
    from lfm3d.__main__ import main
    from lfm3d import shapes

    monkeypatch.setattr(shapes, "CATEGORIES", (*shapes.CATEGORIES, "box"))    # --categories takes known names

    monkeypatch.setenv("LFM3D_RUNS", str(tmp_path))
    args = ["write-pairs", "--scale", "smoke", "--split", "test", "--categories", "box", "--shard", "0/2"]
    assert main(args) == 0
    root = next((tmp_path / "smoke" / "pairs").iterdir())
    good = (root / "shard-00000.npz").read_bytes()
    rewrite_shard(root / "shard-00000.npz", lambda a: a.update({"0000_angle": np.asarray("100.0")}))
    with pytest.raises(io.CorruptFileError, match=r"shard-00000.npz.*'angle'"):
        D.PairDataset(root)[0]
    assert main(args) == 0
    assert (root / "shard-00000.npz").read_bytes() == good


TINY_SCHEMA = {"image": ("u", (None, None, 3)), "angle": ("f", ()), "H": ("f", (3, 3)), "name": ("U", ())}


def sleepy_items(rng, indices):
    import time

    time.sleep(0.05)
    return tiny_items(rng, indices)


def concurrent_writer(root, barrier, delay):
    """One of two processes writing the same dataset; storage is slow (fsync 0.3 s), so each
    writer's temporary file lives a while, and the other starts its shard meanwhile."""
    import time

    fsync = os.fsync

    def slow_fsync(fd):
        time.sleep(0.3)
        fsync(fd)

    os.fsync = slow_fsync
    barrier.wait()
    time.sleep(delay)
    shards.write_shards(root, "tiny", {"seed": 0}, 4, 1, sleepy_items, progress=False, schema=TINY_SCHEMA)


def test_two_writers_of_one_folder_both_succeed(tmp_path):
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    barrier = ctx.Barrier(2)
    root = tmp_path / "shared"
    writers = [ctx.Process(target=concurrent_writer, args=(str(root), barrier, delay)) for delay in (0.0, 0.15)]
    for w in writers:
        w.start()
    for w in writers:
        w.join(120)
    assert [w.exitcode for w in writers] == [0, 0]
    shards.write_shards(tmp_path / "ref", "tiny", {"seed": 0}, 4, 1, tiny_items, progress=False, schema=TINY_SCHEMA)
    assert shard_bytes(root) == shard_bytes(tmp_path / "ref")   # and no temporary file left


def test_damaged_manifest_is_a_clear_error_naming_it(tmp_path):
    root = tmp_path / "ds"
    shards.write_shards(root, "tiny", {"seed": 0}, 3, 2, tiny_items, progress=False, schema=TINY_SCHEMA)
    text = (root / "manifest.json").read_text()
    for damaged in (text[: len(text) // 2], "[1, 2]", json.dumps({"kind": "tiny"})):
        (root / "manifest.json").write_text(damaged)
        with pytest.raises(io.CorruptFileError, match=r"ds/manifest\.json"):
            shards.ShardDataset(root)
        with pytest.raises(io.CorruptFileError, match=r"ds/manifest\.json"):
            shards.write_shards(root, "tiny", {"seed": 0}, 3, 2, tiny_items, progress=False, schema=TINY_SCHEMA)


def test_cli_render_pair_bad_arguments_are_one_line_and_exit_code_2(tmp_path, boxes, monkeypatch, capsys):
    from lfm3d import shapes
    from lfm3d.__main__ import main

    monkeypatch.setattr(shapes, "CATEGORIES", ("box",))
    rendered = []
    monkeypatch.setattr(D, "sample_pair", lambda *a, **k: rendered.append(1))   # must not be reached
    (tmp_path / "file").write_text("")
    base = ["render-pair", "--category", "box", "--out", str(tmp_path / "pair.npz")]
    cases = {
        "--seed": ["--seed", "-1"],
        "--object-seed": ["--object-seed", "-3"],
        "--image-size": ["--image-size", "0"],
        "--image-size ": ["--image-size", "15"],
        "--min-angle": ["--min-angle", "-5"],
        "--max-angle": ["--max-angle", "181"],
        "--min-angle ": ["--min-angle", "120", "--max-angle", "90"],
        "--out": ["--out", str(tmp_path / "absent" / "pair.npz")],
        "--out ": ["--out", str(tmp_path / "file" / "pair.npz")],
        "--out  ": ["--out", str(tmp_path)],
    }
    for name, extra in cases.items():
        assert main(base + extra) == 2, name
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"lfm3d render-pair: {name.strip()}") and "Traceback" not in err, err
    assert not rendered
    if os.geteuid() != 0:   # root may write anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        assert main(base[:-1] + [str(locked / "pair.npz")]) == 2
        assert "cannot write in the folder" in capsys.readouterr().err
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-m", "lfm3d", "render-pair", "--category", "nope", "--seed", "-1",
                             "--out", str(tmp_path / "x.npz")], capture_output=True, text=True, timeout=120,
                            cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert result.returncode == 2 and result.stderr.count("\n") == 1 and "Traceback" not in result.stderr


def test_cli_docstring_has_no_extension_point_wording():
    import lfm3d.__main__ as cli

    assert "COMMANDS" not in cli.__doc__ and "appending" not in cli.__doc__
