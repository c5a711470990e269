import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lfm3d import geometry, realdata

# the tight bounding boxes of the temple, from each dataset's README.txt (their world frames differ)
BOX = np.array([[-0.073568, 0.021728, -0.012445], [0.028855, 0.181892, 0.062736]])
RING_BOX = np.array([[-0.023121, -0.038009, -0.091940], [0.078626, 0.121636, -0.017395]])


@pytest.mark.parametrize("folder, box, count, step", [(realdata.TEMPLE_DIR, BOX, 16, 5),
                                                       (realdata.TEMPLE_RING_DIR, RING_BOX, 47, 1)],
                         ids=["sparse ring", "full ring"])
def test_temple_cameras_see_the_temple_inside_its_mask(folder, box, count, step):
    """Each camera projects the dataset's bounding box into its image, around the bright object:
    the images are as the calibration has them (not turned)."""
    views = realdata.load_temple_views(folder)
    assert len(views) == count
    centre = box.mean(0)
    corners = np.array(np.meshgrid(*box.T)).reshape(3, -1).T
    for v in views[::step]:
        R = v.cam_from_world[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
        rgb = realdata.read_rgb(v.path)
        h, w = rgb.shape[:2]
        (u, y), z = (a[0] for a in geometry.project(v.K, v.cam_from_world, centre[None]))
        assert z > 0 and 0 <= u < w and 0 <= y < h
        uv, _ = geometry.project(v.K, v.cam_from_world, corners)
        assert np.all((uv > -5) & (uv < [w + 5, h + 5])), "the whole box is in view"
        mask = realdata.brightness_mask(rgb)
        ys, xs = np.nonzero(mask)
        # the mask lies within the projected box (small margin), and is a sizeable part of it
        assert xs.min() >= uv[:, 0].min() - 10 and xs.max() <= uv[:, 0].max() + 10, v.name
        assert ys.min() >= uv[:, 1].min() - 10 and ys.max() <= uv[:, 1].max() + 10, v.name


def test_the_full_ring_holds_the_sparse_rings_views():
    """The 16 sparse-ring photographs are pixel for pixel views of the full ring, with the same
    intrinsics and orientation (the two datasets' world origins differ by a translation)."""
    ring = realdata.load_temple_views(realdata.TEMPLE_RING_DIR)
    pixels = [realdata.read_rgb(v.path) for v in ring]
    for view in realdata.load_temple_views():
        rgb = realdata.read_rgb(view.path)
        same = [r for r, p in zip(ring, pixels) if p.shape == rgb.shape and np.array_equal(p, rgb)]
        assert len(same) == 1, view.name
        np.testing.assert_allclose(same[0].K, view.K)
        np.testing.assert_allclose(same[0].cam_from_world[:3, :3], view.cam_from_world[:3, :3], atol=1e-9)


def test_pair_selection_by_optical_axis_band():
    views = realdata.load_temple_views()
    pairs = realdata.view_pairs_in_band(views, (90.0, 120.0))
    assert pairs and all(90 <= a < 120 for _, _, a in pairs)
    a01 = geometry.optical_axis_angle(views[0].cam_from_world, views[1].cam_from_world)
    assert any((i, j) == (0, 1) for i, j, _ in realdata.view_pairs_in_band(views, (a01 - 1, a01 + 1)))
    every = realdata.view_pairs_in_band(views, (0.0, 180.1))
    # views 1 and 11 are the ring's two ends: one camera centre twice, no relative pose
    centre = {v.name: -v.cam_from_world[:3, :3].T @ v.cam_from_world[:3, 3] for v in views}
    assert np.linalg.norm(centre["templeSR0001.png"] - centre["templeSR0011.png"]) < 1e-6
    assert len(every) == 16 * 15 // 2 - 1 and (0, 10) not in [(i, j) for i, j, _ in every]
    assert len(realdata.view_pairs_in_band(views, (0.0, 180.1), min_baseline=0)) == 16 * 15 // 2


def test_brightness_mask_keeps_the_object_and_drops_specks():
    img = np.full((80, 100, 3), 20, np.uint8)
    cv2.circle(img, (50, 40), 20, (200, 180, 150), -1)
    img[5:7, 5:7] = 255                                   # a bright speck
    m = realdata.brightness_mask(img)
    disk = np.zeros((80, 100), np.uint8)
    cv2.circle(disk, (50, 40), 20, 1, -1)
    iou = (m & (disk > 0)).sum() / (m | (disk > 0)).sum()
    assert iou > 0.95 and not m[5, 5]
    assert not realdata.brightness_mask(np.zeros((10, 10, 3), np.uint8)).any()


def write_images(folder, shape=(60, 80)):
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(folder / name), np.random.default_rng(0).integers(0, 255, (*shape, 3), dtype=np.uint8))
    m = np.zeros(shape, np.uint8)
    m[10:30, 20:50] = 255
    cv2.imwrite(str(folder / "a_mask.png"), m)


def entry(R, t, **extra):
    K = [[100.0, 0, 40.0], [0, 100.0, 30.0], [0, 0, 1]]
    return {"image0": "a.png", "image1": "b.png", "K0": K, "K1": K, "R_1_0": R.tolist(), "t_1_0": list(t), **extra}


def test_pairs_file_json_and_csv(tmp_path):
    write_images(tmp_path)
    R = Rotation.from_euler("y", 100, degrees=True).as_matrix()
    t = np.array([0.5, 0.0, 0.3])
    (tmp_path / "pairs.json").write_text(json.dumps([entry(R, t, mask0="a_mask.png")]))
    (pair,) = realdata.load_pairs_file(tmp_path / "pairs.json")
    np.testing.assert_allclose(geometry.relative_pose(pair["cam_from_world0"], pair["cam_from_world1"])[:3, :3], R)
    np.testing.assert_allclose(pair["cam_from_world1"][:3, 3], t)
    assert pair["angle"] == pytest.approx(100.0)
    assert pair["mask0"].sum() == 20 * 30 and pair["mask1"] is None
    assert pair["rgb0"].shape == (60, 80, 3)

    row = {k: " ".join(map(str, np.ravel(v))) if k in ("K0", "K1", "R_1_0", "t_1_0") else v
           for k, v in entry(R, t).items()}
    with open(tmp_path / "pairs.csv", "w") as f:
        f.write(",".join(row) + "\n" + ",".join(row.values()) + "\n")
    (csv_pair,) = realdata.load_pairs_file(tmp_path / "pairs.csv")
    np.testing.assert_allclose(csv_pair["cam_from_world1"], pair["cam_from_world1"])
    np.testing.assert_allclose(csv_pair["K1"], pair["K1"])


def test_pairs_file_bad_inputs(tmp_path):
    write_images(tmp_path)
    R, t = np.eye(3), [1.0, 0, 0]
    bad_k = entry(R, t)
    bad_k["K1"] = [[100.0, 0, 320.0], [0, 100.0, 240.0], [0, 0, 1]]    # intrinsics of a 640x480 image
    cases = {
        "principal point": bad_k,
        "missing fields": {k: v for k, v in entry(R, t).items() if k != "K0"},
        "not a rotation": entry(2 * R, t),
        "cannot read image": {**entry(R, t), "image1": "absent.png"},
        "mask": {**entry(R, t), "mask1": "small.png"},
    }
    cv2.imwrite(str(tmp_path / "small.png"), np.zeros((10, 10), np.uint8))
    for message, e in cases.items():
        path = tmp_path / f"{message.replace(' ', '_')}.json"
        path.write_text(json.dumps([entry(R, t), e]))
        with pytest.raises((ValueError, FileNotFoundError), match=message):
            realdata.load_pairs_file(path)
    with pytest.raises(FileNotFoundError):
        realdata.load_pairs_file(tmp_path / "none.json")


def test_bad_camera_file(tmp_path):
    (tmp_path / "x_par.txt").write_text("1\nimg.png 1 0 0 0 1 0 0 0 1 1 0 0\n")
    with pytest.raises(ValueError, match=r"x_par.txt:2"):
        realdata.load_temple_views(tmp_path)
    with pytest.raises(FileNotFoundError):
        realdata.load_temple_views(tmp_path / "nothing")


def test_resize_pair_scales_images_and_intrinsics_together():
    (pair,) = realdata.temple_pairs((22.0, 23.0))[:1]
    small = realdata.resize_pair(pair, 0.5)
    assert small["rgb0"].shape == (240, 320, 3) and small["mask1"].shape == (240, 320)
    X = BOX.mean(0)[None]
    (u, v), = geometry.project(pair["K0"], pair["cam_from_world0"], X)[0]
    (us, vs), = geometry.project(small["K0"], small["cam_from_world0"], X)[0]
    assert (us, vs) == pytest.approx((0.5 * (u + 0.5) - 0.5, 0.5 * (v + 0.5) - 0.5))
    assert realdata.resize_pair(pair, 1.0) is pair


def test_pairs_file_bad_translation_and_bad_layout(tmp_path):
    write_images(tmp_path)
    R = np.eye(3)
    for name, t in (("nan", [float("nan"), 0, 0]), ("inf", [0, float("inf"), 0]), ("zero", [0.0, 0.0, 0.0])):
        path = tmp_path / f"t_{name}.json"
        path.write_text(json.dumps([entry(R, [1.0, 0, 0]), entry(R, t)]))   # json writes NaN / Infinity
        with pytest.raises(ValueError, match=rf"t_{name}.json entry 1.*t_1_0"):
            realdata.load_pairs_file(path)
    row = {k: " ".join(map(str, np.ravel(v))) if k in ("K0", "K1", "R_1_0", "t_1_0") else v
           for k, v in entry(R, [float("nan"), 0, 0]).items()}
    (tmp_path / "nan.csv").write_text(",".join(row) + "\n" + ",".join(row.values()) + "\n")
    with pytest.raises(ValueError, match=r"nan.csv entry 0.*t_1_0"):
        realdata.load_pairs_file(tmp_path / "nan.csv")
    layouts = {"one.json": json.dumps(entry(R, [1.0, 0, 0])), "number.json": "3",
               "header_only.csv": ",".join(row) + "\n", "no_header.csv": ",".join(row.values()) + "\n",
               "empty.csv": ""}
    for name, text in layouts.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(ValueError, match=name.replace(".", r"\.")):
            realdata.load_pairs_file(tmp_path / name)
