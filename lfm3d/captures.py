"""Pairs files (`lfm3d.realdata`'s format) from captures with known camera poses: a folder with a
`transforms.json` as NeRF tools write it, a COLMAP text model, or an Objectron sequence (its
video and annotation protobuf, the paper's real test set). Pairs are the frames whose optical
axes make an angle in a band (the paper: 90-120 deg).

Conventions of the inputs (the pairs file has OpenCV cameras, pixel centres at integers):
- transforms.json: per frame `file_path` (relative to the file; `.png` added when it has no
  suffix) and `transform_matrix`, camera-to-world with OpenGL camera axes (x right, y up, z
  backwards); intrinsics `fl_x`, `fl_y` (or `camera_angle_x`), `cx`, `cy` (default: the image
  centre), `w`, `h`, distortion `k1 k2 k3 p1 p2` (OpenCV's radial-tangential model), all at the
  top level with per-frame overrides; an optional per-frame `mask_path`.
- COLMAP text model: `cameras.txt` (`CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`, models
  SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV) and `images.txt` (`IMAGE_ID QW QX QY QZ
  TX TY TZ CAMERA_ID NAME`, then a line of 2D points), world-to-camera, OpenCV camera axes;
  optional masks `<masks>/<NAME>.png` (COLMAP's own mask naming).
- Objectron: the annotation file is a `Sequence` message (`objectron_schema`): per frame its
  video frame index, the ARKit camera (camera-to-world `transform`, row-major 4x4, camera axes
  as OpenGL; `intrinsics` row-major 3x3 for the `image_resolution_width` x `_height` sensor
  image) and the annotated objects; each object's box in the world (`rotation` row-major 3x3,
  `translation`, `scale`: corners rotation @ (scale * (+-0.5, +-0.5, +-0.5)) + translation).
  Only frames with exactly one annotated instance are used; the object's mask is the convex
  hull of its projected box (frames where a corner lies behind the camera or the hull misses the
  image are left out). A video stored turned a quarter (portrait frames of a landscape sensor,
  as Objectron's are: the sensor image turned 90 deg clockwise) gets the turned camera.
The three give the principal point with the image's top-left corner at 0 (a pixel centre at
+0.5): cx_opencv = cx - 0.5. A frame whose image is the camera's size resized keeps its
aspect ratio and gets scaled intrinsics; a distorted frame is undistorted (same K); undistorted
frames, video frames and box masks are written as PNG into `<out stem>_frames/` beside the
pairs file, other images and masks are referenced where they are.

API: `transforms_frames(path)`, `colmap_frames(model, images, masks)`,
`objectron_frames(annotation, video)` -> [Frame]; `write_capture_pairs(frames, out, band,
max_pairs, every)` -> the written entries.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from . import geometry, io, realdata
from .metrics import check_intrinsics

OPENGL_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])   # flips y and z; its own inverse
# The camera of a sensor image turned 90 deg clockwise: x' = -y, y' = x.
TURNED_FROM_SENSOR = np.array([[0.0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


@dataclass(eq=False)
class Frame:
    """One calibrated frame. K (3,3) OpenCV pixels of an image of `size` (width, height);
    cam_from_world (4,4) OpenCV axes; the image is the file `image` or frame `video_index` of
    `video`; dist: OpenCV distortion (k1, k2, p1, p2[, k3]) or None; mask: a mask file, or
    box (8,3) world corners whose projected hull is the mask."""

    name: str
    K: np.ndarray
    size: tuple[int, int]
    cam_from_world: np.ndarray
    image: Path | None = None
    video: Path | None = None
    video_index: int = -1
    dist: np.ndarray | None = None
    mask: Path | None = None
    box: np.ndarray | None = None


def opencv_K(fx: float, fy: float, cx: float, cy: float, where: str) -> np.ndarray:
    """K (3,3) OpenCV (pixel centres at integers) of a principal point given with the image's
    corner at 0 (COLMAP, NeRF tools, ARKit)."""
    return check_intrinsics(geometry.intrinsics(fx, fy, cx - 0.5, cy - 0.5), where)


def _numbers(values, count: int | None, where: str) -> np.ndarray:
    try:
        a = np.asarray(values, np.float64).reshape(-1)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: expected numbers, got {str(values)[:80]}") from e
    if (count is not None and a.size != count) or not np.isfinite(a).all():
        raise ValueError(f"{where}: expected {count or 'some'} finite numbers, got {str(values)[:80]}")
    return a


def _rigid(T: np.ndarray, where: str) -> np.ndarray:
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise ValueError(f"{where}: not a rigid camera pose (rotation + translation)")
    return T


def _read_text(path: Path, what: str) -> str:
    if not path.is_file():
        raise FileNotFoundError(f"no {what} {path}")
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: the {what} is not UTF-8 text ({e})") from e


# ----------------------------------------------------------------------- transforms.json
def transforms_frames(path: str | Path) -> list[Frame]:
    """The frames of a NeRF-style transforms.json (module docstring); `path` is the file or
    its folder."""
    path = Path(path)
    path = path / "transforms.json" if path.is_dir() else path
    try:
        meta = json.loads(_read_text(path, "transforms file"))
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list) or not meta["frames"]:
        raise ValueError(f"{path}: expected an object with a non-empty list 'frames'")
    frames = []
    for k, f in enumerate(meta["frames"]):
        where = f"{path} frame {k}"
        if not isinstance(f, dict) or not isinstance(f.get("file_path"), str) or "transform_matrix" not in f:
            raise ValueError(f"{where}: a frame needs 'file_path' and 'transform_matrix'")
        def get(key, default=None):      # a number of the frame, else of the file, else `default`
            value = f.get(key, meta.get(key, default))
            return None if value is None else float(_numbers(value, 1, f"{where} {key}")[0])

        if get("w") is None or get("h") is None:
            raise ValueError(f"{where}: no image size 'w' / 'h'")
        w, h = int(get("w")), int(get("h"))
        if w < 1 or h < 1:
            raise ValueError(f"{where}: image size {w}x{h} is not positive")
        if get("fl_x") is None and get("camera_angle_x") is None:
            raise ValueError(f"{where}: no focal length ('fl_x' or 'camera_angle_x')")
        fx = get("fl_x") if get("fl_x") is not None else 0.5 * w / np.tan(0.5 * get("camera_angle_x"))
        K = opencv_K(fx, get("fl_y", fx), get("cx", w / 2), get("cy", h / 2), f"{where} intrinsics")
        c2w = _rigid(_numbers(f["transform_matrix"], 16, f"{where} transform_matrix").reshape(4, 4), where)
        dist = np.array([get(key, 0.0) for key in ("k1", "k2", "p1", "p2", "k3")])
        image = path.parent / f["file_path"]
        if not image.suffix and not image.exists():
            image = image.with_suffix(".png")
        mask = path.parent / f["mask_path"] if isinstance(f.get("mask_path"), str) else None
        frames.append(Frame(f"{k:05d}_{image.stem}", K, (w, h), geometry.invert(c2w @ OPENGL_FROM_OPENCV),
                            image=image, dist=dist if dist.any() else None, mask=mask))
    return frames


# ----------------------------------------------------------------------- COLMAP
# model -> how its parameters read: (fx, fy, cx, cy, [k1, k2, p1, p2]) from PARAMS
COLMAP_MODELS = {
    "SIMPLE_PINHOLE": (3, lambda p: (p[0], p[0], p[1], p[2], ())),
    "PINHOLE": (4, lambda p: (p[0], p[1], p[2], p[3], ())),
    "SIMPLE_RADIAL": (4, lambda p: (p[0], p[0], p[1], p[2], (p[3], 0, 0, 0))),
    "RADIAL": (5, lambda p: (p[0], p[0], p[1], p[2], (p[3], p[4], 0, 0))),
    "OPENCV": (8, lambda p: (p[0], p[1], p[2], p[3], tuple(p[4:8]))),
}


def _data_lines(text: str) -> list[tuple[int, str]]:
    """(line number, line) of a COLMAP text file, comments left out (empty lines kept: an image
    without 2D points has an empty points line)."""
    lines = [(n, line.strip()) for n, line in enumerate(text.splitlines(), start=1) if not line.startswith("#")]
    while lines and not lines[-1][1]:
        lines.pop()
    return lines


def colmap_frames(model: str | Path, images: str | Path, masks: str | Path | None = None) -> list[Frame]:
    """The frames of a COLMAP text model (folder with cameras.txt and images.txt; module
    docstring), images in the folder `images`, masks (optional) in `masks`."""
    model, images = Path(model), Path(images)
    if not images.is_dir():
        raise FileNotFoundError(f"no images folder {images}")
    cameras = {}
    path = model / "cameras.txt"
    for n, line in _data_lines(_read_text(path, "COLMAP cameras file")):
        parts = line.split()
        if not parts:
            continue
        where = f"{path}:{n}"
        if len(parts) < 4 or parts[1] not in COLMAP_MODELS:
            raise ValueError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS with MODEL one of "
                             f"{', '.join(COLMAP_MODELS)}, got {line[:80]!r}")
        count, read = COLMAP_MODELS[parts[1]]
        p = _numbers(parts[4:], count, f"{where} {parts[1]} parameters")
        fx, fy, cx, cy, dist = read(p)
        dist = np.array(dist, np.float64)
        size = _numbers(parts[2:4], 2, f"{where} WIDTH HEIGHT")
        if np.any(size < 1) or np.any(size != np.round(size)):
            raise ValueError(f"{where}: WIDTH HEIGHT must be positive integers, got {parts[2]} {parts[3]}")
        cameras[parts[0]] = (opencv_K(fx, fy, cx, cy, f"{where} intrinsics"), (int(size[0]), int(size[1])),
                             dist if dist.any() else None)
    if not cameras:
        raise ValueError(f"{path}: holds no camera")
    path = model / "images.txt"
    lines = _data_lines(_read_text(path, "COLMAP images file"))
    frames = []
    for n, line in lines[::2]:
        parts = line.split()
        where = f"{path}:{n}"
        if len(parts) < 10:
            raise ValueError(f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {line[:80]!r}")
        q = _numbers(parts[1:5], 4, f"{where} quaternion")
        if abs(np.linalg.norm(q) - 1) > 1e-3:
            raise ValueError(f"{where}: the quaternion {q.tolist()} is not a unit quaternion")
        if parts[8] not in cameras:
            raise ValueError(f"{where}: camera {parts[8]} is not in cameras.txt")
        K, size, dist = cameras[parts[8]]
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
        T[:3, 3] = _numbers(parts[5:8], 3, f"{where} translation")
        name = " ".join(parts[9:])
        frames.append(Frame(f"{len(frames):05d}_{Path(name).stem}", K, size, T, image=images / name, dist=dist,
                            mask=Path(masks) / f"{name}.png" if masks else None))
    if not frames:
        raise ValueError(f"{path}: holds no image")
    return frames


# ----------------------------------------------------------------------- Objectron
@lru_cache(maxsize=1)
def objectron_schema() -> dict:
    """Message classes {"Sequence", "FrameAnnotation", "ObjectAnnotation", "Object", "ARCamera"}
    of the fields this reader uses of Objectron's annotation format (its published field numbers
    and types; other fields are skipped when parsing)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    F = descriptor_pb2.FieldDescriptorProto
    messages = {
        "ARCamera": [("transform", 3, F.TYPE_FLOAT, True, None), ("image_resolution_width", 5, F.TYPE_INT32, False, None),
                     ("image_resolution_height", 6, F.TYPE_INT32, False, None),
                     ("intrinsics", 7, F.TYPE_FLOAT, True, None)],
        "Object": [("id", 1, F.TYPE_INT32, False, None), ("category", 2, F.TYPE_STRING, False, None),
                   ("rotation", 4, F.TYPE_FLOAT, True, None), ("translation", 5, F.TYPE_FLOAT, True, None),
                   ("scale", 6, F.TYPE_FLOAT, True, None)],
        "ObjectAnnotation": [("object_id", 1, F.TYPE_INT32, False, None), ("visibility", 3, F.TYPE_FLOAT, False, None)],
        "FrameAnnotation": [("frame_id", 1, F.TYPE_INT32, False, None),
                            ("annotations", 2, F.TYPE_MESSAGE, True, "ObjectAnnotation"),
                            ("camera", 3, F.TYPE_MESSAGE, False, "ARCamera"), ("timestamp", 4, F.TYPE_DOUBLE, False, None)],
        "Sequence": [("objects", 1, F.TYPE_MESSAGE, True, "Object"),
                     ("frame_annotations", 2, F.TYPE_MESSAGE, True, "FrameAnnotation")],
    }
    package = "lfm3d.objectron"
    file = descriptor_pb2.FileDescriptorProto(name="lfm3d_objectron.proto", package=package, syntax="proto3")
    for name, fields in messages.items():
        message = file.message_type.add(name=name)
        for field_name, number, kind, repeated, type_name in fields:
            message.field.add(name=field_name, number=number, type=kind,
                              label=F.LABEL_REPEATED if repeated else F.LABEL_OPTIONAL,
                              type_name=f".{package}.{type_name}" if type_name else None)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file)
    return {name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{package}.{name}"))
            for name in messages}


BOX_CORNERS = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])


def video_frame_size(video: Path) -> tuple[int, int]:
    """(width, height) of the first frame of `video`, or ValueError naming it."""
    capture = cv2.VideoCapture(str(video)) if video.is_file() else None
    ok, frame = capture.read() if capture is not None else (False, None)
    if capture is not None:
        capture.release()
    if not ok:
        raise ValueError(f"cannot read video {video}: missing, unreadable or without frames")
    return frame.shape[1], frame.shape[0]


def box_mask(K: np.ndarray, cam_from_world: np.ndarray, box: np.ndarray, shape: tuple[int, int]) -> np.ndarray | None:
    """(H,W) bool: the convex hull of the box corners (8,3) projected into the image, or None when
    a corner lies behind the camera or the hull misses the image."""
    uv, z = geometry.project(K, cam_from_world, box)
    if np.any(z <= 1e-6):
        return None
    mask = np.zeros(shape, np.uint8)
    cv2.fillConvexPoly(mask, cv2.convexHull(np.round(uv * 16).astype(np.int32)), 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool) if mask.any() else None


def objectron_frames(annotation: str | Path, video: str | Path) -> list[Frame]:
    """The frames of an Objectron sequence with exactly one annotated instance (module
    docstring), their cameras in the video's orientation."""
    annotation, video = Path(annotation), Path(video)
    if not annotation.is_file():
        raise FileNotFoundError(f"no Objectron annotation file {annotation}")
    schema = objectron_schema()
    sequence = schema["Sequence"]()
    try:
        sequence.ParseFromString(annotation.read_bytes())
    except Exception as e:  # protobuf raises DecodeError (and others on garbage)
        raise ValueError(f"{annotation}: not an Objectron annotation (Sequence protobuf): {e}") from e
    if not sequence.frame_annotations:
        raise ValueError(f"{annotation}: holds no annotated frame (not an Objectron annotation file?)")
    boxes = {}
    for obj in sequence.objects:
        where = f"{annotation} object {obj.id}"
        R = _numbers(obj.rotation, 9, f"{where} rotation").reshape(3, 3)
        t, s = _numbers(obj.translation, 3, f"{where} translation"), _numbers(obj.scale, 3, f"{where} scale")
        boxes[obj.id] = (BOX_CORNERS * s) @ R.T + t
    width, height = video_frame_size(video)
    frames = []
    for k, fa in enumerate(sequence.frame_annotations):
        if len(fa.annotations) != 1:
            continue
        where = f"{annotation} frame {fa.frame_id}"
        if fa.annotations[0].object_id not in boxes:
            raise ValueError(f"{where}: its annotation names object {fa.annotations[0].object_id}, which the sequence lacks")
        cam = fa.camera
        w, h = cam.image_resolution_width, cam.image_resolution_height
        if w <= 0 or h <= 0:
            raise ValueError(f"{where}: the camera has no image resolution")
        k9 = _numbers(cam.intrinsics, 9, f"{where} intrinsics")
        fx, fy, cx, cy = k9[0], k9[4], k9[2], k9[5]
        T = geometry.invert(_rigid(_numbers(cam.transform, 16, f"{where} camera transform").reshape(4, 4), where)
                            @ OPENGL_FROM_OPENCV)
        if (width > height) != (w > h):     # portrait video of a landscape sensor: the turned camera
            K, size, T = opencv_K(fy, fx, h - cy, cx, f"{where} intrinsics"), (h, w), TURNED_FROM_SENSOR @ T
        else:
            K, size = opencv_K(fx, fy, cx, cy, f"{where} intrinsics"), (w, h)
        box = boxes[fa.annotations[0].object_id]
        if box_mask(K, T, box, size[::-1]) is None:
            continue
        frames.append(Frame(f"{k:05d}_frame{fa.frame_id}", K, size, T, video=video, video_index=fa.frame_id, box=box))
    if not frames:
        raise ValueError(f"{annotation}: no frame shows exactly one annotated instance with its box in view")
    return frames


def read_video_frames(video: Path, indices: set[int]) -> dict[int, np.ndarray]:
    """{index: rgb (H,W,3) uint8} of the frames `indices` of `video`, one pass; ValueError when
    the video ends first."""
    capture = cv2.VideoCapture(str(video))
    out, index = {}, 0
    try:
        while len(out) < len(indices) and capture.grab():
            if index in indices:
                ok, frame = capture.retrieve()
                if ok:
                    out[index] = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
            index += 1
    finally:
        capture.release()
    lost = sorted(indices - set(out))
    if lost:
        raise ValueError(f"video {video} has no frame {lost[0]} (it ends after {index} frames)")
    return out


# ----------------------------------------------------------------------- pairs file
def fit_intrinsics(frame: Frame, shape: tuple[int, ...]) -> np.ndarray:
    """The frame's K for its image of `shape` (H,W,...): scaled when the image is the camera's
    size resized; ValueError when it is not (another aspect ratio)."""
    (w, h), (W, H) = frame.size, (shape[1], shape[0])
    sx, sy = W / w, H / h
    if abs(sx - sy) > 0.01 * max(sx, sy) + 1.0 / min(w, h):
        raise ValueError(f"frame {frame.name}: its image is {W}x{H}, its camera {w}x{h}: not a resize of it")
    return frame.K if (W, H) == (w, h) else realdata.scaled_intrinsics(frame.K, sx, sy)


def _prepare(frame: Frame, rgb: np.ndarray, folder: Path, out_dir: Path) -> tuple[str, np.ndarray, str | None]:
    """(image path relative to out_dir, K, mask path or None) of a frame in the pairs file,
    writing into `folder` what has no file of its own (undistorted, video or box-masked)."""
    K = fit_intrinsics(frame, rgb.shape)
    realdata.check_fits(K, rgb.shape, f"frame {frame.name}")
    mask = realdata.read_mask(frame.mask, rgb.shape[:2]) if frame.mask else None
    image = frame.image
    if frame.dist is not None:
        maps = cv2.initUndistortRectifyMap(K, frame.dist, None, K, (rgb.shape[1], rgb.shape[0]), cv2.CV_32FC1)
        rgb = cv2.remap(rgb, *maps, cv2.INTER_LINEAR)
        if mask is not None:
            mask = cv2.remap(mask.astype(np.uint8), *maps, cv2.INTER_NEAREST) > 0
        image = None
    if frame.box is not None:
        mask = box_mask(K, frame.cam_from_world, frame.box, rgb.shape[:2])
    folder.mkdir(parents=True, exist_ok=True)
    if image is None:
        image = folder / f"{frame.name}.png"
        cv2.imwrite(str(image), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    mask_path = frame.mask if frame.mask and frame.dist is None and frame.box is None else None
    if mask is not None and mask_path is None:
        mask_path = folder / f"{frame.name}_mask.png"
        cv2.imwrite(str(mask_path), mask.astype(np.uint8) * 255)
    rel = lambda p: os.path.relpath(p, out_dir) if p is not None else None  # noqa: E731
    return rel(image), K, rel(mask_path)


def select_pairs(frames: list[Frame], band: tuple[float, float], max_pairs: int) -> list[tuple[int, int, float]]:
    """(i, j, angle) of at most `max_pairs` frame pairs with optical-axis angle in [lo, hi) and
    a baseline (evenly spread over all such pairs, in frame order); ValueError when none."""
    pairs = realdata.view_pairs_in_band(frames, band)
    if not pairs:
        angles = [geometry.optical_axis_angle(frames[0].cam_from_world, f.cam_from_world) for f in frames[1:]]
        raise ValueError(f"no pair of the {len(frames)} frames has an optical-axis angle in [{band[0]:g}, {band[1]:g}) "
                         f"deg (the first frame's to the others: {min(angles, default=0):.1f} to "
                         f"{max(angles, default=0):.1f} deg)")
    picks = np.unique(np.linspace(0, len(pairs) - 1, min(max_pairs, len(pairs))).round().astype(int))
    return [pairs[p] for p in picks]


def write_capture_pairs(frames: list[Frame], out: str | Path, band: tuple[float, float] = (90.0, 120.0),
                        max_pairs: int = 100, every: int = 1) -> list[dict]:
    """Write the pairs file `out` (JSON, `realdata.load_pairs_file`'s format) of the pairs of
    `frames[::every]` in the angle `band` (`select_pairs`); returns its entries. Every entry
    passes the pairs file's checks (`realdata.entry_cameras`, `check_fits`)."""
    out = Path(out)
    frames = frames[::every]
    pairs = select_pairs(frames, band, max_pairs)
    used = sorted({i for i, _, _ in pairs} | {j for _, j, _ in pairs})
    videos = {}
    for f in (frames[i] for i in used if frames[i].video is not None):
        videos.setdefault(f.video, set()).add(f.video_index)
    decoded = {video: read_video_frames(video, indices) for video, indices in videos.items()}
    folder = out.parent / f"{out.stem}_frames"
    prepared = {}
    for i in used:
        f = frames[i]
        rgb = decoded[f.video][f.video_index] if f.video is not None else realdata.read_rgb(f.image)
        prepared[i] = _prepare(f, rgb, folder, out.parent)
    entries = []
    for i, j, angle in pairs:
        T = geometry.relative_pose(frames[i].cam_from_world, frames[j].cam_from_world)
        (image0, K0, mask0), (image1, K1, mask1) = prepared[i], prepared[j]
        entry = {"image0": image0, "image1": image1, "K0": K0.tolist(), "K1": K1.tolist(),
                 "R_1_0": T[:3, :3].tolist(), "t_1_0": T[:3, 3].tolist(), "angle": round(angle, 3),
                 "name": f"{frames[i].name}-{frames[j].name}"}
        entry.update({k: v for k, v in (("mask0", mask0), ("mask1", mask1)) if v is not None})
        realdata.entry_cameras(entry, f"pair {entry['name']}")
        entries.append(entry)
    io.write_json(out, entries)
    return entries
