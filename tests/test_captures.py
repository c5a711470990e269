"""Pairs files from captures: views rendered with known cameras, written as a NeRF-style
transforms.json, a COLMAP text model and an Objectron sequence (video + annotation protobuf),
read back; the recovered relative poses and intrinsics must be the planted ones."""
import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lfm3d import captures, data, geometry, realdata
from lfm3d.__main__ import main
from lfm3d.render import Camera, Renderer, bounding_sphere

AZIMUTHS = (0.0, 105.0, 210.0, 315.0)      # at 15 deg elevation: 100, 100, 100 deg apart in turn
W, H = 96, 72


def cameras(width=W, height=H, f=(110.0, 104.0)):
    """Known cameras (K, cam_from_world) around the shoe, each rolled a little."""
    obj = data.cached_object("shoe", 0)
    centre, _ = bounding_sphere(obj)
    out = []
    for k, az in enumerate(AZIMUTHS):
        a, e = np.radians(az), np.radians(15.0)
        eye = centre + 0.75 * np.array([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)])
        fx = f[0] + 3 * k        # views 1 and 2 with square pixels (COLMAP's SIMPLE_ models)
        K = geometry.intrinsics(fx, fx if k in (1, 2) else f[1] + 3 * k, width / 2 - 0.5 + k, height / 2 - 0.5 - k)
        out.append((K, geometry.look_at(eye, centre, [0, 0, 1], roll_deg=5.0 * k)))
    return obj, out


@pytest.fixture(scope="module")
def views():
    """[(rgb, mask, K, cam_from_world)] of the landscape cameras, on a photo (texture across the
    whole frame, where a lens distorts most)."""
    obj, cams = cameras()
    photo = data.background_photos()[0]
    with Renderer() as renderer:
        return [(v.rgb, v.mask, K, T) for K, T in cams
                for v in [renderer.render(obj, Camera(K, T, W, H), background=photo)]]


def expected_pairs(Ts, band=(90.0, 120.0)):
    return {(i, j) for i in range(len(Ts)) for j in range(i + 1, len(Ts))
            if band[0] <= geometry.optical_axis_angle(Ts[i], Ts[j]) < band[1]}


def check_pairs(out, Ks, Ts, frame_of_name, atol_K=1e-6):
    """The pairs file `out` read by the pairs-file reader: every pair in the band, its
    intrinsics and relative pose the planted ones."""
    pairs = realdata.load_pairs_file(out)
    found = set()
    for pair in pairs:
        i, j = (frame_of_name(part) for part in pair["name"].split("-"))
        found.add((i, j))
        np.testing.assert_allclose(pair["K0"], Ks[i], atol=atol_K)
        np.testing.assert_allclose(pair["K1"], Ks[j], atol=atol_K)
        np.testing.assert_allclose(pair["cam_from_world1"], geometry.relative_pose(Ts[i], Ts[j]), atol=1e-5)
    assert found == expected_pairs(Ts) and len(found) == 3
    return pairs


def distort(rgb, K, dist):
    """The image a lens with OpenCV distortion `dist` takes of the pinhole image `rgb`."""
    h, w = rgb.shape[:2]
    grid = geometry.pixel_grid(h, w).reshape(-1, 1, 2).astype(np.float32)
    src = cv2.undistortPoints(grid, K, dist, P=K).reshape(h, w, 2)
    return cv2.remap(rgb, src[..., 0], src[..., 1], cv2.INTER_LINEAR)


def test_transforms_json_opengl_axes_resized_frames_distortion_overrides(tmp_path, views):
    """A NeRF-tool capture: camera-to-world in OpenGL axes, principal point from the image
    corner, intrinsics for 96x72 while the images are saved at 48x36 (resized export), frame 3
    with its own focal length and distortion, frame 1 with a mask."""
    dist = np.array([-0.3, 0.1, 0.003, -0.002])          # k1 k2 p1 p2
    frames, Ks = [], []
    for k, (rgb, mask, K, T) in enumerate(views):
        if k == 3:
            rgb = distort(rgb, K, dist)
        small = cv2.resize(rgb, (W // 2, H // 2), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(tmp_path / f"f{k}.png"), cv2.cvtColor(small, cv2.COLOR_RGB2BGR))
        frame = {"file_path": f"f{k}", "transform_matrix": (geometry.invert(T) @ captures.OPENGL_FROM_OPENCV).tolist(),
                 "cx": K[0, 2] + 0.5, "cy": K[1, 2] + 0.5}
        if k == 3:
            frame.update(fl_x=K[0, 0], fl_y=K[1, 1], **dict(zip(("k1", "k2", "p1", "p2"), dist.tolist())))
        if k == 1:
            small_mask = cv2.resize(mask.astype(np.uint8), (W // 2, H // 2), interpolation=cv2.INTER_NEAREST)
            cv2.imwrite(str(tmp_path / "m1.png"), small_mask * 255)
            frame["mask_path"] = "m1.png"
        frames.append(frame)
        Ks.append(realdata.scaled_intrinsics(K, 0.5, 0.5))
    # the top-level focal lengths hold for frames 0-2 only when they share them: give each its own
    # through a per-frame override except frame 0, which uses the top level
    for k in (1, 2):
        frames[k].update(fl_x=views[k][2][0, 0], fl_y=views[k][2][1, 1])
    meta = {"fl_x": views[0][2][0, 0], "fl_y": views[0][2][1, 1], "w": W, "h": H, "frames": frames}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    out = tmp_path / "out" / "pairs.json"
    out.parent.mkdir()
    assert main(["pairs-from-capture", "--format", "transforms", str(tmp_path), "--out", str(out)]) == 0
    pairs = check_pairs(out, Ks, [v[3] for v in views], lambda name: int(name[-1]))
    # frame 1's mask is referenced, frame 3's image undistorted back to the pinhole view
    by_name = {p["name"]: p for p in pairs}
    assert by_name["00001_f1-00002_f2"]["mask0"] is not None and by_name["00001_f1-00002_f2"]["mask1"] is None
    undistorted = by_name["00002_f2-00003_f3"]["rgb1"].astype(float)
    pinhole = cv2.resize(views[3][0], (W // 2, H // 2), interpolation=cv2.INTER_AREA).astype(float)
    distorted = cv2.imread(str(tmp_path / "f3.png"))[..., ::-1].astype(float)
    inner = np.s_[4:-4, 4:-4]
    blur = lambda image: cv2.GaussianBlur(image.astype(np.float32), (0, 0), 1.5)  # noqa: E731 (geometry, not resampling noise)
    error, before = (np.abs(blur(image) - blur(pinhole))[inner].mean() for image in (undistorted, distorted))
    print(f"mean abs difference to the pinhole view: {before:.2f} distorted, {error:.2f} undistorted")
    assert error < 0.4 * before


def write_colmap(folder, views, models):
    cams, imgs = ["# Camera list", ""], ["# Image list"]
    for k, ((rgb, mask, K, T), model) in enumerate(zip(views, models)):
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
        params = {"PINHOLE": [fx, fy, cx, cy], "SIMPLE_PINHOLE": [fx, cx, cy], "SIMPLE_RADIAL": [fx, cx, cy, 0.0],
                  "OPENCV": [fx, fy, cx, cy, 0, 0, 0, 0]}[model]
        cams.append(f"{k + 1} {model} {W} {H} " + " ".join(f"{p:.12g}" for p in params))
        qx, qy, qz, qw = Rotation.from_matrix(T[:3, :3]).as_quat()
        t = T[:3, 3]
        imgs.append(f"{k + 1} {qw:.15g} {qx:.15g} {qy:.15g} {qz:.15g} {t[0]:.15g} {t[1]:.15g} {t[2]:.15g} {k + 1} "
                    f"view {k}.jpg")
        imgs.append("" if k % 2 else "10.5 20.5 -1 30.0 40.0 7")       # 2D points: none, or some
        cv2.imwrite(str(folder / "images" / f"view {k}.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imwrite(str(folder / "masks" / f"view {k}.jpg.png"), mask.astype(np.uint8) * 255)
    (folder / "sparse").mkdir()
    (folder / "sparse" / "cameras.txt").write_text("\n".join(cams) + "\n")
    (folder / "sparse" / "images.txt").write_text("\n".join(imgs) + "\n")


def test_colmap_text_model_every_camera_model(tmp_path, views):
    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    Ks = [v[2] for v in views]
    write_colmap(tmp_path, views, ["PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "OPENCV"])
    out = tmp_path / "pairs.json"
    assert main(["pairs-from-capture", "--format", "colmap", str(tmp_path / "sparse"), "--images",
                 str(tmp_path / "images"), "--masks", str(tmp_path / "masks"), "--out", str(out),
                 "--min-angle", "90", "--max-angle", "120"]) == 0
    pairs = check_pairs(out, Ks, [v[3] for v in views], lambda name: int(name[-1]))
    for pair in pairs:
        assert pair["mask0"].sum() > 100 and pair["mask1"].sum() > 100


def test_objectron_sequence_portrait_video_box_mask(tmp_path):
    """An Objectron-like sequence: a landscape ARKit sensor of 192x144 (OpenGL camera axes),
    the video portrait 72x96 (the sensor image turned 90 deg clockwise, at half size), the
    object's box from its mesh; a frame with two instances is left out."""
    pytest.importorskip("google.protobuf", reason="the Objectron reader needs the protobuf package")
    schema = captures.objectron_schema()
    obj, cams = cameras(width=H, height=W)                      # the portrait video's cameras
    verts = np.concatenate([p.vertices for p in obj.parts])
    lo, hi = verts.min(0), verts.max(0)
    sequence = schema["Sequence"]()
    box = sequence.objects.add(id=7, category="shoe")
    box.rotation.extend(np.eye(3).reshape(-1).tolist())
    box.translation.extend(((lo + hi) / 2).tolist())
    box.scale.extend((hi - lo).tolist())
    writer = cv2.VideoWriter(str(tmp_path / "video.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (H, W))
    masks = []
    with Renderer() as renderer:
        for k, (K, T) in enumerate(cams + cams[:1]):
            view = renderer.render(obj, Camera(K, T, H, W), background=(90, 120, 150))
            masks.append(view.mask)
            writer.write(cv2.cvtColor(view.rgb, cv2.COLOR_RGB2BGR))
            # back to the landscape sensor at twice the size: K_video = [[fy, 0, h - cy], [0, fx, cx]]
            fx, fy = 2 * K[1, 1], 2 * K[0, 0]
            cx, cy = 2 * (K[1, 2] + 0.5), 2 * H - 2 * (K[0, 2] + 0.5)
            sensor_from_world = captures.TURNED_FROM_SENSOR.T @ T
            frame = sequence.frame_annotations.add(frame_id=k)
            frame.camera.transform.extend((geometry.invert(sensor_from_world) @ captures.OPENGL_FROM_OPENCV)
                                          .reshape(-1).tolist())
            frame.camera.intrinsics.extend([fx, 0, cx, 0, fy, cy, 0, 0, 1])
            frame.camera.image_resolution_width, frame.camera.image_resolution_height = 2 * W, 2 * H
            frame.annotations.add(object_id=7)
            if k == len(cams):                                    # a second instance: not used
                frame.annotations.add(object_id=7)
    writer.release()
    (tmp_path / "annotation.pbdata").write_bytes(sequence.SerializeToString())
    out = tmp_path / "pairs.json"
    assert main(["pairs-from-capture", "--format", "objectron", str(tmp_path / "annotation.pbdata"), "--video",
                 str(tmp_path / "video.avi"), "--out", str(out)]) == 0
    pairs = check_pairs(out, [K for K, _ in cams], [T for _, T in cams], lambda name: int(name.split("frame")[1]),
                        atol_K=1e-4)
    for pair in pairs:
        i = int(pair["name"].split("-")[0].split("frame")[1])
        assert pair["rgb0"].shape == (W, H, 3)
        # the box's hull holds the object and not much more
        assert (pair["mask0"] & masks[i]).sum() >= 0.98 * masks[i].sum()
        assert pair["mask0"].sum() < 4 * masks[i].sum()


def test_bad_captures_are_one_line_errors(tmp_path, capsys):
    def run(*argv):
        code = main(["pairs-from-capture", *argv])
        err = capsys.readouterr().err
        assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
        return err

    out = str(tmp_path / "pairs.json")
    assert "no transforms file" in run("--format", "transforms", str(tmp_path), "--out", out)
    (tmp_path / "transforms.json").write_text('{"frames": [{"file_path": "a.png"}]}')
    assert "frame 0: a frame needs 'file_path' and 'transform_matrix'" in run("--format", "transforms",
                                                                               str(tmp_path), "--out", out)
    assert "needs --images" in run("--format", "colmap", str(tmp_path), "--out", out)
    assert "--min-angle 120 must be below" in run("--format", "transforms", str(tmp_path), "--out", out,
                                                   "--min-angle", "120", "--max-angle", "90")
    (tmp_path / "cameras.txt").write_text("1 FISHEYE 96 72 1 2 3\n")
    assert "cameras.txt:1: expected CAMERA_ID MODEL" in run("--format", "colmap", str(tmp_path), "--images",
                                                            str(tmp_path), "--out", out)
    (tmp_path / "annotation.pbdata").write_bytes(b"\xff\xfe garbage \x00" * 10)
    err = run("--format", "objectron", str(tmp_path / "annotation.pbdata"), "--video", str(tmp_path / "v.avi"),
              "--out", out)
    assert "annotation.pbdata" in err or "protobuf" in err


def test_pairs_are_chosen_by_angle_band_and_spread():
    _, cams = cameras()
    frames = [captures.Frame(f"f{k}", K, (W, H), T) for k, (K, T) in enumerate(cams)]
    assert [(i, j) for i, j, _ in captures.select_pairs(frames, (90.0, 120.0), 100)] == [(0, 1), (1, 2), (2, 3)]
    assert [(i, j) for i, j, _ in captures.select_pairs(frames, (90.0, 120.0), 2)] == [(0, 1), (2, 3)]
    assert [(i, j) for i, j, _ in captures.select_pairs(frames, (30.0, 60.0), 100)] == [(0, 3)]
    with pytest.raises(ValueError, match=r"no pair of the 4 frames has an optical-axis angle in \[150, 180\)"):
        captures.select_pairs(frames, (150.0, 180.0), 100)
    twins = [frames[0], captures.Frame("g", frames[0].K, (W, H), frames[0].cam_from_world)]
    with pytest.raises(ValueError, match="no pair"):          # no baseline: no pair
        captures.select_pairs(twins, (0.0, 10.0), 100)
