"""Wide-baseline pairs of rendered views and homography pairs, written as shard datasets
(lfm3d.shards).

A *pair* is a dict of numpy arrays (the convention every stage uses):
`rgb0 (H,W,3) uint8, depth0 (H,W) float32 m (0 = no object), mask0 (H,W) bool,
nocs0 (H,W,3) float32 in [0,1] (NaN outside the mask), K0 (3,3), cam_from_world0 (4,4)` and the
same with `1`, `world_from_nocs (4,4)`, `category` (str), `instance` (int), `angle` (deg).

Co-visibility rule (`covisible_fraction`): a view-0 object pixel is co-visible when its
unprojected surface point projects inside view 1 onto an object pixel whose depth agrees with
the point's depth in view 1 within `depth_tolerance` (1 cm; the objects are 30 cm). A pair is
kept when at least `min_covisible` (10 %) of view 0's object pixels are co-visible in view 1
and of view 1's in view 0.

Pair sets and homography pairs are shard datasets (`lfm3d.shards`: atomic, byte-deterministic,
resumable, shardable, checked against `PAIR_SCHEMA` / `HOMOGRAPHY_SCHEMA`).

API: `sample_pair(obj, rng, angle_range, renderer)` -> pair; `write_pairs(root, PairSetConfig,
shard=(k, n))` and `PairDataset(root)`; `write_homography_pairs(root, HomographySetConfig)` and
`ShardDataset(root)` of {image0, image1, H}; `covisible(view0, view1)` for the depth-consistency
test. The experiments' pair sets (a scale's splits, cached) are `lfm3d.experiments.datasets`.
"""
from __future__ import annotations

import dataclasses
import functools
import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from lfm3d import geometry, shapes, textures
from lfm3d.render import (CameraDistribution, Renderer, View, bounding_sphere, elevation_deg, random_background,
                          random_light, sample_camera)
from lfm3d.shapes import ObjectMesh
from lfm3d.shards import ShardDataset, write_shards

PAIR_KEYS = ("rgb", "depth", "mask", "nocs", "K", "cam_from_world")
# What a pair shard item holds (`write_shards` schema): dtype kind, shape (None: varies with the
# view's aspect ratio).
PAIR_SCHEMA = {**{f"{key}{i}": spec for i in (0, 1) for key, spec in (
    ("rgb", ("u", (None, None, 3))), ("depth", ("f", (None, None))), ("mask", ("b", (None, None))),
    ("nocs", ("f", (None, None, 3))), ("K", ("f", (3, 3))), ("cam_from_world", ("f", (4, 4))))},
    "world_from_nocs": ("f", (4, 4)), "category": ("U", ()), "instance": ("i", ()), "angle": ("f", ())}
HOMOGRAPHY_SCHEMA = {"image0": ("u", (None, None, 3)), "image1": ("u", (None, None, 3)), "H": ("f", (3, 3))}


# --------------------------------------------------------------------------- co-visibility
def reproject(view0: View, view1: View) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project view 0's object pixels into view 1 with view 0's depth.

    Returns (uv0 (N,2) int pixels of view 0's mask, uv1 (N,2) float pixels in view 1,
    z1 (N,) float depths of those points in view 1's camera)."""
    v, u = np.nonzero(view0.mask)
    uv0 = np.stack([u, v], axis=1)
    X = geometry.unproject(view0.K, view0.cam_from_world, uv0.astype(np.float64), view0.depth[v, u].astype(np.float64))
    uv1, z1 = geometry.project(view1.K, view1.cam_from_world, X)
    return uv0, uv1, z1


def covisible(view0: View, view1: View, depth_tolerance: float = 0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which of view 0's object pixels are seen in view 1 (see the module docstring).

    Returns (uv0 (N,2), uv1 (N,2), ok (N,) bool) over view 0's object pixels."""
    uv0, uv1, z1 = reproject(view0, view1)
    H, W = view1.depth.shape
    iu, iv = np.rint(uv1[:, 0]), np.rint(uv1[:, 1])
    inside = (iu >= 0) & (iu < W) & (iv >= 0) & (iv < H) & (z1 > 0)
    d1 = np.zeros(len(uv0))
    d1[inside] = view1.depth[iv[inside].astype(int), iu[inside].astype(int)]
    ok = inside & (d1 > 0) & (np.abs(d1 - z1) < depth_tolerance)
    return uv0, uv1, ok


def covisible_fraction(view0: View, view1: View, depth_tolerance: float = 0.01) -> float:
    """Fraction of view 0's object pixels that are co-visible in view 1 (0 when view 0 is empty)."""
    _, _, ok = covisible(view0, view1, depth_tolerance)
    return float(ok.mean()) if len(ok) else 0.0


# --------------------------------------------------------------------------- pair sampling
def rotate_away(rng: np.random.Generator, direction: np.ndarray, angle_deg: float) -> np.ndarray:
    """A unit vector at exactly `angle_deg` from `direction`, about a random perpendicular axis."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    axis = np.cross(d, geometry.random_unit_vectors(rng, 1)[0])
    while np.linalg.norm(axis) < 1e-6:
        axis = np.cross(d, geometry.random_unit_vectors(rng, 1)[0])
    axis /= np.linalg.norm(axis)
    a = np.radians(angle_deg)
    return d * np.cos(a) + np.cross(axis, d) * np.sin(a)  # Rodrigues, axis perpendicular to d


def pair_from_views(obj: ObjectMesh, view0: View, view1: View) -> dict:
    """The pair dict (module docstring) of two views of `obj`."""
    pair = {}
    for i, view in enumerate((view0, view1)):
        for key in PAIR_KEYS:
            pair[f"{key}{i}"] = getattr(view, key)
    pair["world_from_nocs"] = np.asarray(obj.world_from_nocs, dtype=np.float64)
    pair["category"] = obj.category
    pair["instance"] = int(obj.instance)
    pair["angle"] = geometry.optical_axis_angle(view0.cam_from_world, view1.cam_from_world)
    return pair


def sample_pair(obj: ObjectMesh, rng: np.random.Generator, angle_range: tuple[float, float] = (90.0, 120.0),
                renderer: Renderer | None = None, image_size: int = 256,
                cameras: CameraDistribution = CameraDistribution(), min_covisible: float = 0.1,
                depth_tolerance: float = 0.01, photos: list[np.ndarray] | None = None,
                max_tries: int = 100) -> dict:
    """Render a pair of views of `obj` whose optical axes differ by an angle drawn uniformly
    in `angle_range` (degrees), re-drawing until at least `min_covisible` of each view's
    object pixels are co-visible in the other (`covisible_fraction`, both ways). Each view gets
    its own random camera (distance, focal, aspect, crop, roll), light, and background (plain,
    or a crop of one of `photos`, a list of (H,W,3) uint8). A renderer is created (and closed)
    when none is given. Raises RuntimeError after `max_tries` draws."""
    lo, hi = angle_range
    if not 0.0 <= lo <= hi <= 180.0:
        raise ValueError(f"angle_range must satisfy 0 <= lo <= hi <= 180, got {angle_range}")
    own = renderer is None
    renderer = renderer or Renderer()
    centre, radius = bounding_sphere(obj)
    best = 0.0
    try:
        for _ in range(max_tries):
            cam0 = sample_camera(rng, image_size, radius, centre, cameras)
            dir0 = geometry.camera_center(cam0.cam_from_world) - centre
            dir1 = rotate_away(rng, dir0, rng.uniform(lo, hi))
            e_lo, e_hi = cameras.elevation_deg
            if not e_lo <= elevation_deg(dir1) <= e_hi:
                continue
            cam1 = sample_camera(rng, image_size, radius, centre, cameras, direction=dir1)
            views = [renderer.render(obj, cam, background=random_background(rng, cam.width, cam.height, photos),
                                     light=random_light(rng)) for cam in (cam0, cam1)]
            fraction = min(covisible_fraction(views[0], views[1], depth_tolerance),
                           covisible_fraction(views[1], views[0], depth_tolerance))
            best = max(best, fraction)
            if fraction >= min_covisible:
                return pair_from_views(obj, *views)
    finally:
        if own:
            renderer.close()
    raise RuntimeError(f"no pair of {obj.name} in {angle_range} deg with co-visible fraction >= "
                       f"{min_covisible} after {max_tries} draws (best {best:.3f})")


# --------------------------------------------------------------------------- shards


class PairDataset(ShardDataset):
    """Rendered pairs (pair dicts, module docstring) from a folder written by `write_pairs`."""

    def __getitem__(self, index: int) -> dict:
        pair = super().__getitem__(index)
        pair["category"], pair["instance"], pair["angle"] = str(pair["category"]), int(pair["instance"]), float(pair["angle"])
        return pair


# --------------------------------------------------------------------------- pair datasets
@dataclass(frozen=True)
class PairSetConfig:
    """Everything a rendered pair dataset depends on. Pair j shows category
    `categories[j % C]`, instance `instances[(j // C) % I]` of `mesh_source` (procedural: made
    with `object_seed`; a mesh folder: the category's instance-th model), at an
    angle in `angle_range`, or, with `angle_bands`, in band `angle_bands[j % B]` (as many
    pairs in each band, whatever each band's acceptance rate)."""

    categories: tuple[str, ...]
    instances: tuple[int, ...]
    n_pairs: int
    angle_range: tuple[float, float] = (90.0, 120.0)
    image_size: int = 256
    seed: int = 0
    pairs_per_shard: int = 32
    object_seed: int = 0
    min_covisible: float = 0.1
    backgrounds: str = "images"  # "images": half plain colours, half photos/textures; "plain"
    cameras: CameraDistribution = field(default_factory=CameraDistribution)
    angle_bands: tuple[tuple[float, float], ...] = ()
    mesh_source: str = shapes.PROCEDURAL  # or a mesh folder (`shapes.read_mesh_folder`)

    def params(self) -> dict:
        """Every parameter, JSON-able (the shard manifest's `params`; `mesh_params`)."""
        return mesh_params(dataclasses.asdict(self))


def mesh_params(params: dict) -> dict:
    """A config's parameters (with its `mesh_source`), JSON-able: the procedural source is left
    out (the keys of the sets made before mesh sources existed), a mesh folder's path comes with
    its `shapes.mesh_fingerprint`."""
    params = json.loads(json.dumps(params))
    source = params.pop("mesh_source")
    if source != shapes.PROCEDURAL:
        params.update(mesh_source=str(source), meshes=shapes.mesh_fingerprint(source))
    return params


@functools.lru_cache(maxsize=32)
def cached_object(category: str, instance: int, seed: int = 0, source: str = shapes.PROCEDURAL) -> ObjectMesh:
    """`shapes.load_object(source, category, instance, seed)`, memoized (building or loading
    textured meshes is not free)."""
    return shapes.load_object(source, category, instance, seed)


@functools.lru_cache(maxsize=1)
def background_photos() -> tuple[np.ndarray, ...]:
    """The shipped photos (scikit-image's CC0 data), as (H,W,3) uint8 arrays."""
    return tuple(np.asarray(p)[..., :3].astype(np.uint8) for p in textures.photo_images())


@functools.lru_cache(maxsize=1)
def background_images() -> tuple[np.ndarray, ...]:
    """Backgrounds and homography sources: the photos plus two procedural textures of each
    `textures.TEXTURE_STYLES` (320x240, fixed seed), as (H,W,3) uint8 arrays."""
    rng = np.random.default_rng(0)
    procedural = [np.asarray(textures.make_texture(rng, 320, 240, style))[..., :3].astype(np.uint8)
                  for style in textures.TEXTURE_STYLES for _ in range(2)]
    return background_photos() + tuple(procedural)


def pair_angle_range(config: PairSetConfig, j: int) -> tuple[float, float]:
    """The band of angles pair j of `config` is drawn in."""
    if config.angle_bands:
        return tuple(map(float, config.angle_bands[j % len(config.angle_bands)]))
    return tuple(map(float, config.angle_range))


def write_pairs(root: str | Path, config: PairSetConfig, shard: tuple[int, int] | None = None,
                progress: bool = True) -> Path:
    """Render the pair dataset `config` into `root` (shards + manifest; resumable, see module)."""
    if not config.categories or not config.instances:
        raise ValueError("a pair dataset needs at least one category and one instance")
    if config.backgrounds not in ("images", "plain"):
        raise ValueError(f"backgrounds must be 'images' or 'plain', got {config.backgrounds!r}")
    shapes.check_objects(config.mesh_source, config.categories, config.instances)
    photos = list(background_images()) if config.backgrounds == "images" else None

    def make_items(rng: np.random.Generator, indices: range) -> list[dict]:
        C, I = len(config.categories), len(config.instances)
        with Renderer() as renderer:
            return [sample_pair(cached_object(config.categories[j % C], config.instances[(j // C) % I],
                                              config.object_seed, config.mesh_source),
                                rng, pair_angle_range(config, j), renderer, config.image_size, config.cameras,
                                config.min_covisible, photos=photos)
                    for j in indices]

    return write_shards(root, "pairs", config.params(), config.n_pairs, config.pairs_per_shard, make_items,
                        shard, progress, schema=PAIR_SCHEMA)


def gallery_views(categories, instances, image_size: int = 128, object_seed: int = 0,
                  direction=(1.0, 0.7, 0.5)) -> dict[str, list[np.ndarray]]:
    """One upright rgb (S,S,3) uint8 per (category, instance), all seen from the same canonical
    direction (front-left-above in the category frame) on white: for galleries."""
    dist = CameraDistribution(distance=(0.8, 0.8), fill=(0.9, 0.9), aspect=(1.0, 1.0), principal_shift=0.0,
                              roll_deg=0.0)
    rng = np.random.default_rng(0)  # unused by a fully fixed distribution, but required
    out: dict[str, list[np.ndarray]] = {}
    with Renderer() as renderer:
        for category in categories:
            out[category] = []
            for instance in instances:
                obj = cached_object(category, int(instance), object_seed)
                centre, radius = bounding_sphere(obj)
                cam = sample_camera(rng, image_size, radius, centre, dist, direction=np.asarray(direction))
                out[category].append(renderer.render(obj, cam, background=(255, 255, 255)).rgb)
    return out


# --------------------------------------------------------------------------- homographies
def random_homography(rng: np.random.Generator, size: tuple[int, int], max_angle_deg: float = 30.0,
                      scale_range: tuple[float, float] = (0.7, 1.3), max_perspective: float = 0.3,
                      max_shift: float = 0.15, min_overlap: float = 0.5) -> np.ndarray:
    """A plausible random homography H (3,3) for an image of size (width, height): rotation
    about the centre, isotropic scale, a perspective tilt, a translation (fractions of the
    size); re-drawn until the warped image stays convex and covers at least `min_overlap` of
    the target frame."""
    w, h = size
    c = np.array([(w - 1) / 2, (h - 1) / 2])
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=np.float64)
    frame = corners.astype(np.float32)
    for _ in range(1000):
        a = np.radians(rng.uniform(-max_angle_deg, max_angle_deg))
        s = np.exp(rng.uniform(*np.log(scale_range)))
        to_centre = np.array([[1, 0, -c[0]], [0, 1, -c[1]], [0, 0, 1.0]])
        rot_scale = np.array([[s * np.cos(a), -s * np.sin(a), 0], [s * np.sin(a), s * np.cos(a), 0], [0, 0, 1.0]])
        persp = np.eye(3)
        persp[2, :2] = rng.uniform(-max_perspective, max_perspective, size=2) / np.array([w, h])
        shift = rng.uniform(-max_shift, max_shift, size=2) * np.array([w, h])
        back = np.array([[1, 0, c[0] + shift[0]], [0, 1, c[1] + shift[1]], [0, 0, 1.0]])
        H = back @ persp @ rot_scale @ to_centre
        H /= H[2, 2]
        warped = geometry.apply_homography(H, corners)
        wz = (np.c_[corners, np.ones(4)] @ H.T)[:, 2]
        if np.any(wz <= 0) or not cv2.isContourConvex(warped.astype(np.float32)):
            continue
        area, _ = cv2.intersectConvexConvex(warped.astype(np.float32), frame)
        if area >= min_overlap * (w - 1) * (h - 1):
            return H
    raise RuntimeError("could not draw a homography with the requested overlap")


def homography_pair(image: np.ndarray, rng: np.random.Generator, size: tuple[int, int]) -> dict:
    """A 2D training pair from a photo: image0 = a random crop of `image` resized to `size`
    (width, height); image1 = image0 warped by a random homography H, with H (3,3) mapping
    image0 pixels to image1 pixels (pixel centres at integer coordinates, as OpenCV)."""
    w, h = size
    ph, pw = image.shape[:2]
    scale = rng.uniform(0.5, 1.0)
    cw = min(pw, max(8, int(scale * min(pw, ph * w / h))))
    ch = min(ph, max(8, int(round(cw * h / w))))
    x0, y0 = int(rng.integers(0, pw - cw + 1)), int(rng.integers(0, ph - ch + 1))
    image0 = cv2.resize(np.ascontiguousarray(image[y0:y0 + ch, x0:x0 + cw]), (w, h), interpolation=cv2.INTER_AREA)
    H = random_homography(rng, (w, h))
    image1 = cv2.warpPerspective(image0, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return {"image0": image0, "image1": image1, "H": H}


@dataclass(frozen=True)
class HomographySetConfig:
    n_pairs: int
    image_size: int = 256
    seed: int = 0
    pairs_per_shard: int = 64
    sources: str = "photos+textures"  # `background_images()`

    def params(self) -> dict:
        return dataclasses.asdict(self)


def write_homography_pairs(root: str | Path, config: HomographySetConfig, photos: list[np.ndarray] | None = None,
                           shard: tuple[int, int] | None = None, progress: bool = True) -> Path:
    """Homography pairs (square images of `image_size`) from `photos` (default:
    `background_images()`, photos and procedural textures), cycling through them."""
    photos = list(background_images()) if photos is None else list(photos)
    if not photos:
        raise ValueError("homography pairs need at least one photo")
    size = (config.image_size, config.image_size)

    def make_items(rng: np.random.Generator, indices: range) -> list[dict]:
        return [homography_pair(photos[j % len(photos)], rng, size) for j in indices]

    return write_shards(root, "homography", config.params(), config.n_pairs, config.pairs_per_shard, make_items,
                        shard, progress, schema=HOMOGRAPHY_SCHEMA)


