"""Real image pairs: the Middlebury templeSparseRing views shipped in `data/templeSparseRing/`
(Seitz, Curless, Diebel, Scharstein, Szeliski 2006) and a generic pairs file for a user's own
data (`lfm3d.captures` writes one from a NeRF-style transforms.json, a COLMAP model or an
Objectron sequence).

Real pairs are pair dicts like the rendered ones but without depth or NOCS: `rgb0/1`, `K0/1`,
`cam_from_world0/1`, `mask0/1` (None when unknown), `angle`, `name`.

Pairs file (JSON): a list of objects, paths relative to the file's folder,
    {"image0": "a.png", "image1": "b.png",
     "K0": [[fx,0,cx],[0,fy,cy],[0,0,1]], "K1": [...],
     "R_1_0": 3x3 rotation cam1_from_cam0, "t_1_0": [tx,ty,tz] (any scale),
     "mask0": "a_mask.png", "mask1": "b_mask.png"}      # masks optional (non-zero = object)
or a CSV with columns image0,image1,K0,K1,R_1_0,t_1_0[,mask0,mask1], the matrices as 9 / 3
space-separated numbers, row-major.
"""
from __future__ import annotations

import csv
import itertools
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from . import geometry
from .metrics import check_intrinsics

TEMPLE_DIR = Path(__file__).resolve().parents[1] / "data" / "templeSparseRing"
TEMPLE_RING_DIR = TEMPLE_DIR.parent / "templeRing"     # the full ring of the same temple, 47 views


def imread(path: str | Path, flags: int = cv2.IMREAD_COLOR, what: str = "image") -> np.ndarray:
    """`cv2.imread` (EXIF orientation applied) of a whole, readable image file, or ValueError
    naming it: missing, not an image, or truncated / damaged (OpenCV only warns on a truncated
    JPEG or PNG and returns the partly grey image; Pillow's full decode notices)."""
    path = Path(path)
    if path.is_file():
        try:                                # first, so that OpenCV's decoder prints nothing on a damaged file
            with Image.open(path) as im:
                im.load()
        except UnidentifiedImageError:      # a format only OpenCV reads, or none
            pass
        except (OSError, SyntaxError, ValueError) as e:
            raise ValueError(f"{what} {path} is truncated or damaged: {e}") from e
    image = cv2.imread(str(path), flags) if path.is_file() else None
    if image is None:
        raise ValueError(f"cannot read {what} {path}: missing, unreadable or not an image")
    return image


def exif_rotated(path: str | Path) -> bool:
    """Whether the image file carries an EXIF orientation that turns it (readers then show it
    rotated or mirrored)."""
    try:
        with Image.open(path) as im:
            return im.getexif().get(0x0112, 1) not in (0, 1)
    except (OSError, UnidentifiedImageError):
        return False


def read_rgb(path: str | Path) -> np.ndarray:
    """(H,W,3) uint8 RGB, or ValueError naming the file (`imread`)."""
    return cv2.cvtColor(imread(path), cv2.COLOR_BGR2RGB)


def read_mask(path: str | Path, shape: tuple[int, int]) -> np.ndarray:
    m = imread(path, cv2.IMREAD_GRAYSCALE, "mask")
    if m.shape != shape:
        raise ValueError(f"mask {path} is {m.shape}, its image is {shape}")
    return m > 0


def brightness_mask(rgb: np.ndarray, threshold: int = 60, open_px: int = 5) -> np.ndarray:
    """Object mask of a bright object on a dark background: grey > threshold, a morphological
    opening, then the largest connected component (H,W) bool."""
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    m = (gray > threshold).astype(np.uint8)
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((open_px, open_px), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m)
    if n <= 1:
        return np.zeros(m.shape, bool)
    return labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))


@dataclass(frozen=True)
class CalibratedPhoto:
    name: str
    path: Path
    K: np.ndarray
    cam_from_world: np.ndarray


def load_temple_views(folder: str | Path = TEMPLE_DIR) -> list[CalibratedPhoto]:
    """Views of a Middlebury `*_par.txt` (first line: count; then `name k11..k33 r11..r33 t1 t2 t3`,
    P = K [R | t]), sorted by name."""
    folder = Path(folder)
    pars = sorted(folder.glob("*_par.txt"))
    if not pars:
        raise FileNotFoundError(f"no *_par.txt camera file in {folder}")
    lines = pars[0].read_text().split("\n")
    views = []
    for k, line in enumerate(lines[1:], start=2):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 22:
            raise ValueError(f"{pars[0]}:{k}: expected a name and 21 numbers, got {len(parts)} fields")
        v = np.array(parts[1:], np.float64)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = v[9:18].reshape(3, 3), v[18:21]
        views.append(CalibratedPhoto(parts[0], folder / parts[0], check_intrinsics(v[:9].reshape(3, 3), f"{parts[0]} K"), T))
    if len(views) != int(lines[0].split()[0]):
        raise ValueError(f"{pars[0]} announces {lines[0].split()[0]} views, holds {len(views)}")
    return sorted(views, key=lambda w: w.name)


def view_pairs_in_band(views: list, band: tuple[float, float], min_baseline: float = 0.01
                       ) -> list[tuple[int, int, float]]:
    """(i, j, angle) for i < j of views (anything with `cam_from_world`) whose optical axes make
    an angle in [low, high) degrees and whose camera centres are more than `min_baseline` of the
    views' extent (the largest distance between two centres) apart: the same viewpoint twice (a
    ring's two ends) has no relative pose to estimate."""
    centres = np.array([geometry.camera_center(v.cam_from_world) for v in views]).reshape(-1, 3)
    apart = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    least = min_baseline * apart.max(initial=0.0)
    out = []
    for i, j in itertools.combinations(range(len(views)), 2):
        a = geometry.optical_axis_angle(views[i].cam_from_world, views[j].cam_from_world)
        if band[0] <= a < band[1] and apart[i, j] > least:
            out.append((i, j, a))
    return out


def temple_pairs(band: tuple[float, float], folder: str | Path = TEMPLE_DIR, mask_threshold: int = 60
                 ) -> list[dict]:
    """Real pair dicts of the temple views whose optical-axis angle lies in `band`, each with a
    brightness mask (the background cloth otherwise draws matches)."""
    views = load_temple_views(folder)
    cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def load(i):
        if i not in cache:
            rgb = read_rgb(views[i].path)
            cache[i] = (rgb, brightness_mask(rgb, mask_threshold))
        return cache[i]

    pairs = []
    for i, j, angle in view_pairs_in_band(views, band):
        (rgb0, m0), (rgb1, m1) = load(i), load(j)
        pairs.append({"rgb0": rgb0, "rgb1": rgb1, "mask0": m0, "mask1": m1,
                      "K0": views[i].K, "K1": views[j].K,
                      "cam_from_world0": views[i].cam_from_world, "cam_from_world1": views[j].cam_from_world,
                      "angle": angle, "name": f"{Path(views[i].name).stem}-{Path(views[j].name).stem}",
                      "view0": views[i].name, "view1": views[j].name,   # lets evaluation reuse features
                      "category": "temple", "instance": 0})
    return pairs


def resize_pair(pair: dict, factor: float) -> dict:
    """The pair with both images (and masks) resized by `factor` and intrinsics to match
    (pixel centres at integers: u' = factor (u + 0.5) - 0.5)."""
    if factor == 1.0:
        return pair
    out = dict(pair)
    for i in (0, 1):
        rgb = pair[f"rgb{i}"]
        size = (max(1, round(rgb.shape[1] * factor)), max(1, round(rgb.shape[0] * factor)))
        out[f"rgb{i}"] = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        if pair.get(f"mask{i}") is not None:
            out[f"mask{i}"] = cv2.resize(pair[f"mask{i}"].astype(np.uint8), size,
                                         interpolation=cv2.INTER_NEAREST) > 0
        out[f"K{i}"] = scaled_intrinsics(pair[f"K{i}"], factor, factor)
    return out


def scaled_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K (3,3) of the image resized by sx (width) and sy (height), pixel centres at integers:
    u' = sx (u + 0.5) - 0.5."""
    return np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]]) @ K


# ------------------------------------------------------------------------------- pairs file
def _matrix(value, shape, where: str) -> np.ndarray:
    try:
        a = np.array(value.split() if isinstance(value, str) else value, np.float64)
    except (TypeError, ValueError, OverflowError) as e:
        raise ValueError(f"{where}: expected {int(np.prod(shape))} numbers, got {str(value)[:80]}") from e
    if a.size != int(np.prod(shape)):
        raise ValueError(f"{where}: expected {int(np.prod(shape))} numbers, got {a.size}")
    return a.reshape(shape)


FOCAL_RANGE = (0.1, 20.0)   # plausible focal lengths, in units of the image's longer side


def check_fits(K: np.ndarray, shape: tuple[int, ...], where: str) -> np.ndarray:
    """K (3,3) checked against its image of `shape` (H,W,...): the principal point inside the
    image and each focal length within FOCAL_RANGE x the longer side (0.1x is a fisheye's
    170 deg field of view, 20x a 3 deg telephoto); otherwise intrinsics of another image size or
    not in pixels, a ValueError naming `where`."""
    h, w = shape[:2]
    if not (0 <= K[0, 2] <= w and 0 <= K[1, 2] <= h):
        raise ValueError(f"{where}: principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) is outside the "
                         f"{w}x{h} image: intrinsics for another image size?")
    lo, hi = (f * max(h, w) for f in FOCAL_RANGE)
    for f in (K[0, 0], K[1, 1]):
        if not lo <= f <= hi:
            raise ValueError(f"{where}: focal length {f:g} pixels is implausible for the {w}x{h} image: it must "
                             f"lie between {FOCAL_RANGE[0]:g}x and {FOCAL_RANGE[1]:g}x the longer side "
                             f"({lo:g} to {hi:g} pixels)")
    return K


REQUIRED_FIELDS = ("image0", "image1", "K0", "K1", "R_1_0", "t_1_0")


def entry_cameras(e: dict, where: str) -> tuple[list[np.ndarray], np.ndarray]:
    """The checked cameras of one pairs-file entry `e` (module docstring): ([K0, K1] (3,3),
    cam_from_world1 (4,4) = [R_1_0 | t_1_0]), or ValueError naming `where`: missing fields,
    paths that are no strings, intrinsics, a rotation, a finite non-zero translation."""
    missing = [f for f in REQUIRED_FIELDS if not e.get(f)]
    if missing:
        raise ValueError(f"{where}: missing fields {missing}")
    paths = [f for f in ("image0", "image1", "mask0", "mask1", "name") if e.get(f) is not None and not isinstance(e[f], str)]
    if paths:
        raise ValueError(f"{where}: {paths[0]} must be a string (a path relative to the file), got {e[paths[0]]!r}")
    K = [check_intrinsics(_matrix(e[f"K{i}"], (3, 3), f"{where} K{i}"), f"{where} K{i}") for i in (0, 1)]
    R = _matrix(e["R_1_0"], (3, 3), f"{where} R_1_0")
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise ValueError(f"{where}: R_1_0 is not a rotation")
    t = _matrix(e["t_1_0"], (3,), f"{where} t_1_0")
    if not np.isfinite(t).all():
        raise ValueError(f"{where}: t_1_0 = {t.tolist()} is not finite")
    if np.linalg.norm(t) < 1e-12:
        raise ValueError(f"{where}: t_1_0 is zero (no baseline: the translation direction is undefined)")
    T1 = np.eye(4)
    T1[:3, :3], T1[:3, 3] = R, t
    return K, T1


def load_pairs_file(path: str | Path) -> list[dict]:
    """Real pair dicts from a JSON or CSV pairs file (format in the module docstring). View 0 is
    the world frame: cam_from_world0 = I, cam_from_world1 = [R_1_0 | t_1_0]. Every entry's
    fields are checked before any image is read: the layout (a list of objects / a CSV with its
    header, at least one pair), intrinsics, a rotation, a finite non-zero translation (a zero
    one has no direction: the pose error is undefined)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such pairs file: {path}")
    if not path.is_file():
        raise ValueError(f"{path}: the pairs file is a folder (or not a regular file); give a .json or .csv file")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: the pairs file is not UTF-8 text ({e})") from e
    if path.suffix.lower() == ".csv":
        reader = csv.DictReader(text.splitlines())
        entries = list(reader)
        header = reader.fieldnames or []
        absent = [c for c in REQUIRED_FIELDS if c not in header]
        if absent:
            raise ValueError(f"{path}: the first line must be the header {','.join(REQUIRED_FIELDS)}"
                             f"[,mask0,mask1]; it lacks {absent} (no header, or an empty file?)")
    else:
        try:
            entries = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON ({e})") from e
        if not isinstance(entries, list):
            raise ValueError(f"{path}: a JSON pairs file holds a list of pair objects, got a {type(entries).__name__}")
        for k, e in enumerate(entries):
            if not isinstance(e, dict):
                raise ValueError(f"{path} entry {k}: a pair is an object with fields {list(REQUIRED_FIELDS)}, "
                                 f"got a {type(e).__name__}")
    if not entries:
        raise ValueError(f"{path}: holds no pairs")
    cameras = [entry_cameras(e, f"{path} entry {k}") for k, e in enumerate(entries)]
    pairs = []
    for k, (e, (K, T1)) in enumerate(zip(entries, cameras)):
        where = f"{path} entry {k}"
        rgb = [read_rgb(path.parent / e[f"image{i}"]) for i in (0, 1)]
        for i in (0, 1):
            check_fits(K[i], rgb[i].shape, f"{where} K{i}")
        masks = [read_mask(path.parent / e[f"mask{i}"], rgb[i].shape[:2]) if e.get(f"mask{i}") else None
                 for i in (0, 1)]
        pairs.append({"rgb0": rgb[0], "rgb1": rgb[1], "mask0": masks[0], "mask1": masks[1],
                      "K0": K[0], "K1": K[1], "cam_from_world0": np.eye(4), "cam_from_world1": T1,
                      "angle": geometry.optical_axis_angle(np.eye(4), T1),
                      "name": e.get("name", f"{Path(e['image0']).stem}-{Path(e['image1']).stem}")})
    return pairs
