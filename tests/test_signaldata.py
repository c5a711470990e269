"""Single-view training crops of the signal networks (lfm3d.signaldata) against independent truth."""
import numpy as np
import pytest

from lfm3d import geometry
from lfm3d import signaldata as sd
from lfm3d.data import cached_object
from lfm3d.render import Renderer, elevation_deg
from lfm3d.signals import oracle_map, square_box

OBJECTS = [("shoe", 1000), ("shoe", 1001)]


@pytest.fixture(scope="module")
def renderer():
    with Renderer() as r:
        yield r


@pytest.mark.parametrize("upright", [1.0, 0.0])
def test_crop_nocs_target_lies_on_each_pixel_centre_ray_and_is_the_visible_surface(renderer, upright):
    obj = cached_object(*OBJECTS[0])
    dist = sd.CropDistribution(upright_fraction=upright)
    for seed in range(3):
        c = sd.render_crop(renderer, obj, np.random.default_rng(seed), 48, "nocs", dist, supersample=3)
        centre, radius = sd.bounding_sphere(obj)
        camera, elev = sd.crop_camera(np.random.default_rng(seed), sd.object_vertices(obj), centre, radius, 48, dist)
        assert c["mask"].any() and np.isclose(c["elevation"], elev)
        # truth 1: the target's surface point projects onto the pixel's centre
        v, u = np.nonzero(c["mask"])
        X = geometry.transform(obj.world_from_nocs, c["target"][v, u].astype(np.float64))
        uv, _ = geometry.project(camera.K, camera.cam_from_world, X)
        assert np.abs(uv - np.stack([u, v], 1)).max() < 0.05
        # truth 2: the oracle NOCS of the same camera rendered directly at crop resolution
        direct = renderer.render(obj, camera)
        gt, valid = oracle_map(direct, "nocs")
        assert (c["mask"] != valid).mean() < 0.01          # silhouette pixels may differ by depth precision
        both = c["mask"] & valid
        diff = np.abs(c["target"][both] - gt[both]).max(1)
        assert (diff < 1e-3).mean() > 0.99    # a few pixels on a part's edge may see the other part
        assert not c["target"][~c["mask"]].any()


def test_inverse_depth_target_is_one_over_the_rendered_depth(renderer):
    obj = cached_object(*OBJECTS[1])
    c = sd.render_crop(renderer, obj, np.random.default_rng(5), 40, "inverse_depth", supersample=1)
    centre, radius = sd.bounding_sphere(obj)
    camera, _ = sd.crop_camera(np.random.default_rng(5), sd.object_vertices(obj), centre, radius, 40)
    direct = renderer.render(obj, camera)
    assert c["target"].shape == (40, 40, 1) and np.array_equal(c["mask"], direct.mask)
    assert np.allclose(c["target"][c["mask"], 0], 1.0 / direct.depth[direct.mask], rtol=1e-6)


def test_eval_crops_are_the_inference_crop_and_jitter_moves_and_scales_the_box(renderer):
    obj = cached_object(*OBJECTS[0])
    for seed in range(4):
        c = sd.render_crop(renderer, obj, np.random.default_rng(seed), 64, "nocs", sd.EVAL_CROPS)
        x0, y0, side = square_box(c["mask"], (64, 64), 0.05)   # what NetworkSource would crop
        assert abs(side - 64) < 2.5 and min(x0, y0) > -2.5 and max(x0, y0) + side < 66.5
    sides = [square_box(sd.render_crop(renderer, obj, np.random.default_rng(s), 64, "nocs",
                                       sd.CropDistribution(margin=(0.3, 0.3)))["mask"], (64, 64), 0.0)[2]
             for s in range(3)]
    assert all(abs(s - 64 / 1.3) < 2.5 for s in sides)


def test_crop_set_is_deterministic_per_crop_sharded_and_instances_contiguous(tmp_path):
    full = sd.render_crops(OBJECTS, 5, 7, 24, "nocs", supersample=1)
    assert full["rgb"].shape == (5, 24, 24, 3) and full["rgb"].dtype == np.uint8
    assert full["target"].shape == (5, 24, 24, 3) and full["target"].dtype == np.float32
    assert full["mask"].shape == (5, 24, 24) and full["mask"].dtype == bool
    assert list(full["instance"]) == [1000, 1000, 1000, 1001, 1001]   # objects[j * 2 // 5]
    part = sd.render_crops(OBJECTS, 5, 7, 24, "nocs", supersample=1, start=3, stop=5)
    assert np.array_equal(part["rgb"], full["rgb"][3:]) and np.array_equal(part["target"], full["target"][3:])
    config = sd.CropSetConfig(categories=("shoe",), instances=(1000, 1001), count=5, size=24, seed=7,
                              crops_per_shard=2, supersample=1)
    root = sd.write_crops(tmp_path / "crops", config, shard=(1, 2), progress=False)
    sd.write_crops(root, config, shard=(0, 2), progress=False)
    back = sd.load_crops(root)
    for k in sd.CROP_KEYS:
        assert np.array_equal(back[k], full[k]), k


def test_upright_views_are_oversampled_and_elevations_cover_the_band(renderer):
    obj = cached_object(*OBJECTS[0])
    centre, radius = sd.bounding_sphere(obj)
    verts = sd.object_vertices(obj)
    rolls, elevs = [], []
    for seed in range(300):
        cam, elev = sd.crop_camera(np.random.default_rng(seed), verts, centre, radius, 32)
        # image up (-y axis of the camera) against the world up projected into the image
        R = cam.cam_from_world[:3, :3]
        up_img = (R @ np.array([0, 0, 1.0]))[:2]
        rolls.append(np.degrees(np.arctan2(up_img[0], -up_img[1])))
        elevs.append(elevation_deg(geometry.camera_center(cam.cam_from_world) - centre))
        assert np.isclose(elevs[-1], elev, atol=1e-6)
    rolls, elevs = np.abs(np.array(rolls)), np.array(elevs)
    steep = np.abs(elevs) > 75     # near the poles the up vector projects to almost nothing
    frac = (rolls[~steep] <= 25.5).mean()
    assert 0.7 < frac < 0.9        # 0.75 upright + 0.25 * 25/180 of the uniform ones
    assert elevs.min() < -60 and elevs.max() > 60
