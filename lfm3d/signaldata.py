"""Training data of the signal networks (paper Sec. 4.2): single views rendered for the network,
directly as its input crops, not borrowed from the matcher's pairs.

Each crop shows one object (procedural, or of a mesh folder: `CropSetConfig.mesh_source`) under its own random camera: a random direction (the
elevation band of `CropDistribution`), distance and roll (upright views, roll within
+-`upright_roll_deg`, oversampled; the rest any in-plane rotation), random light and background.
The focal length and principal point are then chosen so that the object's tight square box (the
box `signals.square_box` takes around the mask at inference, from the projected mesh vertices)
enlarged by a random margin and shifted by a random jitter fills the S x S crop: random distances
and focal lengths with the object extent about constant, as the paper describes. The view is
rendered at `supersample` (odd) times the crop resolution; the colour is area-averaged to S x S
(as the inference crop is area-resampled from a larger view), while mask and target are read at
the fine pixel that sits exactly at each crop pixel's centre (no resampling of the truth).

API: `render_crops(objects, count, seed, size, signal, cameras)` -> {rgb (N,S,S,3) uint8,
target (N,S,S,V) float32, mask (N,S,S) bool, instance (N,) int64, category (N,) str,
elevation (N,) float32 degrees}; crop j depends only on (seed, j) and shows
`objects[j * len(objects) // count]`. `write_crops(root, CropSetConfig)` writes the same as
resumable shards (`shards.write_shards`), `load_crops(root)` stacks them back.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from lfm3d import geometry, io, shapes
from lfm3d.data import background_images, cached_object, mesh_params
from lfm3d.render import (Camera, Renderer, bounding_sphere, elevation_deg, random_background, random_direction,
                          random_light)
from lfm3d.shapes import ObjectMesh
from lfm3d.shards import write_shards
from lfm3d.signals import SIGNAL_DIMS, oracle_map

CROP_KEYS = ("rgb", "target", "mask", "instance", "category", "elevation")
UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class CropDistribution:
    """How `crop_camera` draws a crop's camera. margin: the tight square box around the object is
    enlarged by a factor 1 + U(margin) (inference uses 0.05); shift: its centre moves by up to
    this fraction of its side in x and y; upright_fraction: share of views rolled within
    +-upright_roll_deg (the test views' roll), the others rolled uniformly in +-180 deg."""

    distance: tuple[float, float] = (0.5, 1.2)          # metres from the object centre
    elevation_deg: tuple[float, float] = (-90.0, 90.0)
    upright_fraction: float = 0.75
    upright_roll_deg: float = 25.0
    margin: tuple[float, float] = (0.0, 0.15)
    shift: float = 0.05
    photo_prob: float = 0.5                              # photo/texture background, else a plain colour


# The inference crop of a test-like view (roll +-25 deg, margin 0.05, no jitter): validation.
EVAL_CROPS = CropDistribution(upright_fraction=1.0, margin=(0.05, 0.05), shift=0.0)


def object_vertices(obj: ObjectMesh) -> np.ndarray:
    """All vertices (M,3) of the object's parts, world metres."""
    return np.concatenate([np.asarray(p.vertices, np.float64) for p in obj.parts])


def crop_camera(rng: np.random.Generator, vertices: np.ndarray, centre: np.ndarray, radius: float, size: int,
                dist: CropDistribution = CropDistribution()) -> tuple[Camera, float]:
    """A random (size x size) camera whose crop holds the object's jittered tight square box
    (module docstring); vertices (M,3) of the object, centre (3,) and radius of its bounding
    sphere. Returns (camera, elevation in degrees of the camera direction)."""
    direction = random_direction(rng, dist.elevation_deg)
    d = rng.uniform(*dist.distance)
    if d <= radius * 1.05:
        raise ValueError(f"camera distance {d:.3f} m is inside the object's bounding sphere (r={radius:.3f})")
    upright = rng.uniform() < dist.upright_fraction
    roll = rng.uniform(-dist.upright_roll_deg, dist.upright_roll_deg) if upright else rng.uniform(-180.0, 180.0)
    T = geometry.look_at(centre + d * direction, centre, UP, roll_deg=roll)
    xn, _ = geometry.project(np.eye(3), T, vertices)             # normalized image coordinates (M,2)
    lo, hi = xn.min(0), xn.max(0)
    side = float((hi - lo).max()) * (1 + rng.uniform(*dist.margin))
    mid = (lo + hi) / 2 + rng.uniform(-dist.shift, dist.shift, 2) * side
    f = size / side                                              # box [mid - side/2, mid + side/2] ->
    cx, cy = -0.5 - f * (mid - side / 2)                         # pixels [-0.5, size - 0.5]
    return Camera(geometry.intrinsics(f, f, cx, cy), T, size, size), elevation_deg(direction)


def supersampled(camera: Camera, factor: int) -> Camera:
    """The same view at `factor` times the resolution (fine pixel factor*u + (factor-1)/2 sits
    at coarse pixel u's centre)."""
    K = np.array(camera.K, np.float64)
    K[:2, :2] *= factor
    K[:2, 2] = factor * (K[:2, 2] + 0.5) - 0.5
    return Camera(K, camera.cam_from_world, camera.width * factor, camera.height * factor)


def render_crop(renderer: Renderer, obj: ObjectMesh, rng: np.random.Generator, size: int, signal: str,
                dist: CropDistribution = CropDistribution(), supersample: int = 3,
                photos: Sequence[np.ndarray] | None = None) -> dict:
    """One crop of `obj` (module docstring): rgb (S,S,3) uint8, target (S,S,V) float32 (0 off the
    mask), mask (S,S) bool, elevation (degrees), instance, category."""
    if supersample < 1 or supersample % 2 == 0:
        raise ValueError(f"supersample must be an odd positive integer, got {supersample}")
    centre, radius = bounding_sphere(obj)
    camera, elevation = crop_camera(rng, object_vertices(obj), centre, radius, size, dist)
    fine = supersampled(camera, supersample)
    background = random_background(rng, fine.width, fine.height, list(photos) if photos else None, dist.photo_prob)
    view = renderer.render(obj, fine, background=background, light=random_light(rng))
    target, valid = oracle_map(view, signal)
    at = slice((supersample - 1) // 2, None, supersample)
    rgb = cv2.resize(view.rgb, (size, size), interpolation=cv2.INTER_AREA) if supersample > 1 else view.rgb
    return {"rgb": rgb, "target": np.ascontiguousarray(target[at, at]), "mask": np.ascontiguousarray(valid[at, at]),
            "instance": int(obj.instance), "category": obj.category, "elevation": float(elevation)}


def render_crops(objects: Sequence[tuple[str, int]], count: int, seed: int, size: int, signal: str,
                 cameras: CropDistribution = CropDistribution(), supersample: int = 3, object_seed: int = 0,
                 photos: Sequence[np.ndarray] | None = None, start: int = 0, stop: int | None = None,
                 renderer: Renderer | None = None, mesh_source: str = shapes.PROCEDURAL) -> dict[str, np.ndarray]:
    """Crops j in [start, stop) (default: all `count`) of the set: crop j shows
    `objects[j * len(objects) // count]` ((category, instance) pairs of `mesh_source`,
    `data.cached_object`) and
    uses the generator seeded with (seed, j). photos: background images (None: the shipped
    `data.background_images`). Returns the stacked arrays of the module docstring."""
    if signal not in SIGNAL_DIMS:
        raise ValueError(f"unknown signal {signal!r}; choose one of {sorted(SIGNAL_DIMS)}")
    if not objects or count < 1:
        raise ValueError("render_crops needs at least one object and count >= 1")
    stop = count if stop is None else stop
    photos = background_images() if photos is None else photos
    own = renderer is None
    renderer = renderer or Renderer()
    try:
        crops = [render_crop(renderer, cached_object(*objects[j * len(objects) // count], object_seed, mesh_source),
                             np.random.default_rng([seed, j]), size, signal, cameras, supersample, photos)
                 for j in range(start, stop)]
    finally:
        if own:
            renderer.close()
    return stack_crops(crops)


def stack_crops(crops: Sequence[dict]) -> dict[str, np.ndarray]:
    """A list of per-crop dicts -> the stacked arrays (rgb (N,S,S,3), ..., elevation (N,))."""
    out = {k: np.stack([np.asarray(c[k]) for c in crops]) for k in CROP_KEYS}
    out["instance"] = out["instance"].astype(np.int64)
    out["elevation"] = out["elevation"].astype(np.float32)
    return out


# --------------------------------------------------------------------------- shards
@dataclass(frozen=True)
class CropSetConfig:
    """Everything a crop set depends on: `count` crops of `signal` at `size` px over the objects
    (category, instance) for every category and instance (category-major order)."""

    categories: tuple[str, ...]
    instances: tuple[int, ...]
    count: int
    size: int = 64
    signal: str = "nocs"
    seed: int = 0
    crops_per_shard: int = 512
    supersample: int = 3
    object_seed: int = 0
    cameras: CropDistribution = field(default_factory=CropDistribution)
    mesh_source: str = shapes.PROCEDURAL  # or a mesh folder (`shapes.read_mesh_folder`)

    @property
    def objects(self) -> list[tuple[str, int]]:
        return [(c, int(i)) for c in self.categories for i in self.instances]

    def params(self) -> dict:
        """Every parameter, JSON-able (`data.mesh_params`)."""
        return mesh_params(dataclasses.asdict(self))


def crop_schema(size: int, signal: str) -> dict:
    V = SIGNAL_DIMS[signal]
    return {"rgb": ("u", (size, size, 3)), "target": ("f", (size, size, V)), "mask": ("b", (size, size)),
            "instance": ("i", ()), "category": ("U", ()), "elevation": ("f", ())}


def write_crops(root: str | Path, config: CropSetConfig, shard: tuple[int, int] | None = None,
                progress: bool = True) -> Path:
    """Render the crop set `config` into `root` as shards of `crops_per_shard` crops (resumable,
    shardable across processes: `shards.write_shards`). Crop j is `render_crops`' crop j."""
    shapes.check_objects(config.mesh_source, config.categories, config.instances)

    def make_items(rng: np.random.Generator, indices: range) -> list[dict]:
        arrays = render_crops(config.objects, config.count, config.seed, config.size, config.signal,
                              config.cameras, config.supersample, config.object_seed,
                              start=indices.start, stop=indices.stop, mesh_source=config.mesh_source)
        return [{k: arrays[k][i] for k in CROP_KEYS} for i in range(len(indices))]

    return write_shards(root, "crops", config.params(), config.count, config.crops_per_shard, make_items,
                        shard, progress, schema=crop_schema(config.size, config.signal))


def load_crops(root: str | Path, limit: int | None = None) -> dict[str, np.ndarray]:
    """The crops of a folder written by `write_crops` (the first `limit` of them, shards read
    only as far as needed; default all), stacked (module docstring's arrays)."""
    root = Path(root)
    manifest = io.read_json(root / "manifest.json")
    crops: dict[str, list] = {k: [] for k in CROP_KEYS}
    for name in manifest["shards"]:
        if limit is not None and len(crops["rgb"]) >= limit:
            break
        arrays = io.load_npz(root / name)
        for i in range(int(arrays["count"])):
            for k in CROP_KEYS:
                crops[k].append(arrays[f"{i:04d}_{k}"])
    n = len(crops["rgb"]) if limit is None else min(limit, len(crops["rgb"]))
    return stack_crops([{k: crops[k][i] for k in CROP_KEYS} for i in range(n)])
