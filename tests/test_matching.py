"""`lfm3d match` and `lfm3d.match_images` on the real temple photographs and on bad inputs."""
import json

import cv2
import numpy as np
import pytest

import lfm3d
from lfm3d import geometry, matching, realdata, signals
from lfm3d.__main__ import main

TEMPLE = realdata.TEMPLE_DIR
K_TEMPLE = ["1520.4", "0", "302.32", "0", "1525.9", "246.87", "0", "0", "1"]


def test_cli_on_a_narrow_temple_pair_writes_figure_and_json_and_recovers_the_pose(tmp_path, capsys):
    """Views 1 and 2 of the temple ring are 23 deg apart: the pretrained matcher's relative
    rotation is within 3 deg of the calibrated one (measured 1.5 deg)."""
    figure, record = tmp_path / "m.png", tmp_path / "m.json"
    args = [str(TEMPLE / "templeSR0001.png"), str(TEMPLE / "templeSR0002.png"), "--out", str(figure),
            "--json", str(record), "--model", "pretrained", "--box0", "150", "50", "450", "430",
            "--box1", "150", "50", "450", "430", "--K0", *K_TEMPLE, "--K1", "1520.4"]
    assert main(["match", *args]) == 0
    printed = capsys.readouterr().out
    assert "relative pose from" in printed and "pose: passes the trust checks" in printed
    assert cv2.imread(str(figure)) is not None
    out = json.loads(record.read_text())
    assert out["pose_warnings"] == []
    views = realdata.load_temple_views()
    truth = geometry.relative_pose(views[0].cam_from_world, views[1].cam_from_world)
    assert geometry.rotation_error_deg(truth[:3, :3], np.array(out["R"])) < 3.0
    assert out["num_inliers"] >= 50 and len(out["matches"]) == len(out["confidence"])
    kp0, kp1 = np.array(out["keypoints0"]), np.array(out["keypoints1"])
    assert all(out["matches0"][i] == j for i, j in out["matches"]) and len(out["matches0"]) == len(kp0)
    assert (kp0[:, 0] >= 150).all() and (kp0[:, 0] <= 450).all() and len(kp1) > 0   # inside the box's mask


@pytest.fixture
def images(tmp_path):
    rgb = realdata.read_rgb(TEMPLE / "templeSR0001.png")
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), rgb[..., ::-1])
    (tmp_path / "not_an_image.png").write_text("hello")
    cv2.imwrite(str(tmp_path / "small_mask.png"), np.full((10, 10), 255, np.uint8))
    cv2.imwrite(str(tmp_path / "empty_mask.png"), np.zeros(rgb.shape[:2], np.uint8))
    return tmp_path, path


@pytest.mark.parametrize("extra, message", [
    (["IMAGE=missing.png"], "cannot read image"),
    (["IMAGE=not_an_image.png"], "cannot read image"),
    (["--mask0", "small_mask.png"], "must be the same size"),
    (["--mask0", "empty_mask.png"], "is empty"),
    (["--box0", "0", "0", "9999", "10"], "does not fit the image"),
    (["--box0", "50", "50", "10", "100"], "does not fit the image"),
    (["--mask0", "empty_mask.png", "--box0", "0", "0", "10", "10"], "not both"),
    (["--K0", "1", "2", "3", "--K1", "900"], "9 numbers"),
    (["--K0", "-100", "--K1", "900"], "not an intrinsic matrix"),
    (["--max-keypoints", "0"], "--max-keypoints"),
    (["--resize", "4"], "resize must be"),
    (["--out", "no/such/folder/m.png"], "does not exist"),
])
def test_cli_bad_inputs_are_one_line_and_exit_code_2(images, extra, message, capsys, monkeypatch):
    folder, path = images
    monkeypatch.chdir(folder)
    image1 = str(path)
    args = ["match", str(path), image1, "--out", str(folder / "m.png"), "--model", "pretrained"]
    for e in list(extra):
        if e.startswith("IMAGE="):
            args[2] = e.split("=", 1)[1]
            extra = [x for x in extra if x != e]
    if "--out" in extra:
        i = args.index("--out")
        del args[i:i + 2]
    assert main(args + extra) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (folder / "m.png").exists()


def test_too_few_matches_says_so_and_still_writes_the_figure(images, capsys):
    folder, path = images
    args = ["match", str(path), str(path), "--out", str(folder / "m.png"), "--model", "pretrained",
            "--box0", "300", "200", "306", "206", "--box1", "300", "200", "306", "206", "--K0", "1500", "--K1", "1500"]
    assert main(args) == 0
    assert "no relative pose" in capsys.readouterr().out
    assert (folder / "m.png").exists()


def test_mask_from_box_finds_the_object_and_intrinsics_and_resize_are_consistent():
    rgb = np.full((120, 160, 3), 20, np.uint8)
    rgb[30:90, 50:110] = (230, 200, 40)                       # a bright square on a dark ground
    mask = matching.mask_from_box(rgb, (40, 20, 120, 100))
    truth = np.zeros((120, 160), bool)
    truth[30:90, 50:110] = True
    assert (mask == truth).mean() > 0.97
    K = matching.intrinsics(200, rgb.shape)
    assert np.allclose(K, [[200, 0, 79.5], [0, 200, 59.5], [0, 0, 1]])
    X = np.array([[0.1, -0.05, 1.2]])
    uv, _ = geometry.project(K, np.eye(4), X)
    small, m, K2 = matching.resize_view(rgb, mask, K, 80)      # half size
    uv2, _ = geometry.project(K2, np.eye(4), X)
    assert small.shape == (60, 80, 3) and m.shape == (60, 80)
    assert np.allclose(uv2, (uv + 0.5) / 2 - 0.5)               # pixel centres at integers


def test_match_images_is_the_package_call_and_a_memoized_source_runs_once_a_view():
    calls = []

    def source(view):
        calls.append(1)
        return np.zeros(view["rgb"].shape[:2] + (1,), np.float32), np.ones(view["rgb"].shape[:2], bool)

    cached = signals.memoized_source(source)
    rgb0, rgb1 = (np.random.default_rng(i).integers(0, 255, (64, 64, 3), dtype=np.uint8) for i in (0, 1))

    def match(pair, f0, f1):
        cached({"rgb": pair["rgb0"]}), cached({"rgb": pair["rgb1"]})
        n = len(f0["keypoints"])
        return np.full(n, -1), np.zeros(n, np.float32)

    out = lfm3d.match_images(rgb0, rgb1, match, extractor="sift", max_keypoints=64, source=cached)
    assert len(calls) == 2 and out["signal0"].shape == (64, 64, 1) and out["matches"].shape == (0, 2)
    assert "no intrinsics" in out["message"]
