"""Object meshes in a per-category canonical frame, normalized as in the paper.

Canonical frame (shared by every instance of a category, so NOCS is meaningful): metres,
x = object front, y = object left, z = up, bounding-box centre at the origin, longest side
`EXTENT` (about 30 cm). NOCS = coordinates in the unit cube of that frame:
`nocs = (X - centre) / extent + 0.5`, i.e. X_world = world_from_nocs @ [nocs, 1].
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from lfm3d.textures import keyboard_texture, make_texture, stable_seed, textured

EXTENT = 0.30  # metres, longest bounding-box side of every object


@dataclass
class ObjectMesh:
    """A textured object. parts: triangle meshes in world coordinates (metres) with UV
    texture visuals; world_from_nocs (4,4): similarity from NOCS [0,1]^3 to world."""

    parts: list[trimesh.Trimesh]
    world_from_nocs: np.ndarray
    category: str
    instance: int
    name: str

    @property
    def nocs_from_world(self) -> np.ndarray:
        return np.linalg.inv(self.world_from_nocs)


def normalize_parts(parts: list[trimesh.Trimesh], extent: float = EXTENT) -> tuple[list[trimesh.Trimesh], np.ndarray]:
    """Scale and centre parts (already in the canonical orientation) so the joint bounding box
    is centred at the origin with longest side `extent`. Returns (new parts, world_from_nocs)."""
    lo = np.min([p.bounds[0] for p in parts], axis=0)
    hi = np.max([p.bounds[1] for p in parts], axis=0)
    size = float(np.max(hi - lo))
    if not np.isfinite(size) or size <= 0:
        raise ValueError("cannot normalize a mesh with an empty or degenerate bounding box")
    s = extent / size
    centre = (lo + hi) / 2
    out = []
    for p in parts:
        q = p.copy()
        q.apply_translation(-centre)
        q.apply_scale(s)
        out.append(q)
    world_from_nocs = np.eye(4)
    world_from_nocs[:3, :3] *= extent
    world_from_nocs[:3, 3] = -0.5 * extent
    return out, world_from_nocs


# ---------------------------------------------------------------- mesh building blocks


def _outward(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Flip a closed, consistently wound mesh whose signed volume is negative."""
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def loft(rings: np.ndarray, cap_start: bool = True, cap_end: bool = True) -> trimesh.Trimesh:
    """Skin a sequence of closed rings. rings: (K, N, 3), ring k's point i joins ring k+1's
    point i; the first/last ring is closed by a fan around its centroid. Outward faces."""
    rings = np.asarray(rings, float)
    k, n = rings.shape[:2]
    idx = np.arange(k * n).reshape(k, n)
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d = idx[1:], np.roll(idx[1:], -1, axis=1)
    faces = [np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]
    vertices = [rings.reshape(-1, 3)]
    next_index = k * n
    for ring_index, flip, use in ((0, True, cap_start), (k - 1, False, cap_end)):
        if not use:
            continue
        vertices.append(rings[ring_index].mean(axis=0, keepdims=True))
        ring = idx[ring_index]
        fan = np.stack([np.full(n, next_index), ring, np.roll(ring, -1)], -1)
        faces.append(fan[:, ::-1] if flip else fan)
        next_index += 1
    mesh = trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=False)
    return _outward(mesh) if cap_start and cap_end else mesh


def revolve(profile: np.ndarray, sections: int = 32) -> trimesh.Trimesh:
    """Surface of revolution about z. profile: (K, 2) of (radius, z), bottom to top; the ends
    are capped. Returns a closed mesh."""
    profile = np.asarray(profile, float)
    theta = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    rings = np.stack(
        [profile[:, :1] * np.cos(theta), profile[:, :1] * np.sin(theta), np.repeat(profile[:, 1:], sections, 1)], -1
    )
    return loft(rings)


def tube(path: np.ndarray, radius, sides: int = 12, aspect: float = 1.0) -> trimesh.Trimesh:
    """A capped tube of (elliptic, `aspect` = width/height) cross-section swept along a 3D
    polyline path (K, 3); radius: scalar or (K,). Frames by parallel transport."""
    path = np.asarray(path, float)
    radius = np.broadcast_to(np.asarray(radius, float), (len(path),))
    tangents = np.gradient(path, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    helper = np.array([0.0, 0.0, 1.0]) if abs(tangents[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    normal = np.cross(tangents[0], helper)
    normal /= np.linalg.norm(normal)
    theta = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    rings = []
    for t, p, r in zip(tangents, path, radius):
        normal = normal - t * (normal @ t)
        normal /= np.linalg.norm(normal)
        binormal = np.cross(t, normal)
        rings.append(p + r * (aspect * np.cos(theta)[:, None] * normal + np.sin(theta)[:, None] * binormal))
    return loft(np.array(rings))


def box(size, centre=(0, 0, 0)) -> trimesh.Trimesh:
    """Axis-aligned box of extents size (3,) centred at centre."""
    return trimesh.creation.box(extents=size, transform=trimesh.transformations.translation_matrix(centre))


def cylinder(radius: float, length: float, centre=(0, 0, 0), axis: str = "z", sections: int = 24) -> trimesh.Trimesh:
    """Capped cylinder along the x, y or z axis."""
    m = trimesh.creation.cylinder(radius=radius, height=length, sections=sections)
    rot = {"z": np.eye(4), "x": trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]),
           "y": trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])}[axis]
    m.apply_transform(rot)
    m.apply_translation(centre)
    return m


def rounded_rect(half_x: float, half_y: float, corner: float, per_corner: int = 6) -> np.ndarray:
    """Closed ring (4 * per_corner, 2) of a rectangle with rounded corners, counter-clockwise."""
    corner = float(np.clip(corner, 1e-6, min(half_x, half_y)))
    points = []
    for q, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1))):
        angles = np.linspace(0, np.pi / 2, per_corner) + q * np.pi / 2
        cx, cy = sx * (half_x - corner), sy * (half_y - corner)
        points.append(np.column_stack([cx + corner * np.cos(angles), cy + corner * np.sin(angles)]))
    return np.concatenate(points)


def rounded_box(size, radius: float, centre=(0, 0, 0), bevel_steps: int = 3) -> trimesh.Trimesh:
    """A box (extents size) with vertical edges rounded by `radius` and top/bottom edges
    bevelled by a quarter circle of the same radius."""
    hx, hy, hz = np.asarray(size, float) / 2
    r = min(radius, 0.95 * hx, 0.95 * hy, 0.95 * hz)
    rings = []
    angles = np.linspace(0, np.pi / 2, bevel_steps + 1)
    for z_sign, order in ((-1, angles), (1, angles[::-1])):
        for a in order:
            inset = r * (1 - np.sin(a))
            z = z_sign * (hz - r + r * np.cos(a))
            ring = rounded_rect(hx - inset, hy - inset, max(r - inset, 1e-4))
            rings.append(np.column_stack([ring, np.full(len(ring), z)]))
    m = loft(np.array(rings))
    m.apply_translation(centre)
    return m


def merge(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """Concatenate meshes into one (they then share one texture)."""
    return trimesh.util.concatenate(meshes)


def _smoothstep(a: float, b: float, x):
    t = np.clip((np.asarray(x, float) - a) / (b - a), 0, 1)
    return t * t * (3 - 2 * t)


def _surface_height(mesh: trimesh.Trimesh, xy: np.ndarray, k: int = 6) -> np.ndarray:
    """Approximate top-surface height of `mesh` above query points xy (M, 2): the highest z
    among the k vertices nearest in xy."""
    d = np.linalg.norm(mesh.vertices[None, :, :2] - xy[:, None], axis=-1)
    nearest = np.argsort(d, axis=1)[:, :k]
    return mesh.vertices[nearest, 2].max(axis=1)


# ---------------------------------------------------------------- categories
# Each builder takes an rng and returns [(mesh in the canonical frame, texture image,
# UV mapping)], one entry per textured part; make_object normalizes and textures them.


def _shoe(rng: np.random.Generator):
    """A shoe: toe at +x, sole on z = 0. Varies length/width, sole thickness, heel height,
    toe spring, collar height (low shoe .. boot), laces, collar rim and pull tab."""
    length = rng.uniform(0.24, 0.30)
    width = length * rng.uniform(0.32, 0.42)
    sole_t = rng.uniform(0.012, 0.035)
    heel_h = rng.uniform(0.01, 0.06) if rng.random() < 0.35 else 0.0
    toe_spring = rng.uniform(0.0, 0.02)
    toe_h = rng.uniform(0.045, 0.07)
    collar_h = rng.uniform(0.08, 0.12) if rng.random() < 0.7 else rng.uniform(0.14, 0.2)
    n = 56
    u = np.linspace(0, 2 * np.pi, n, endpoint=False)
    cu, su = np.cos(u), np.sin(u)
    x = 0.5 * length * np.sign(cu) * np.abs(cu) ** rng.uniform(0.7, 0.9)
    xn = x / length + 0.5  # 0 heel .. 1 toe
    half_w = 0.5 * width * (0.72 + 0.28 * _smoothstep(0.1, 0.7, xn) - 0.25 * _smoothstep(0.85, 1.0, xn) ** 2)
    y = half_w * np.sign(su) * np.abs(su) ** 0.85
    y -= (su > 0) * width * rng.uniform(0.0, 0.08) * np.exp(-(((xn - 0.45) / 0.12) ** 2))  # arch, inner side
    z_bottom = toe_spring * _smoothstep(0.75, 1.0, xn) ** 2 + heel_h * 0.15 * (1 - _smoothstep(0.2, 0.3, xn))
    z_sole = z_bottom + sole_t + heel_h * (1 - _smoothstep(0.25, 0.5, xn))
    flare = rng.uniform(1.02, 1.07)
    sole = loft([np.column_stack([x * flare, y * flare, z_bottom]), np.column_stack([x * flare, y * flare, z_sole])])
    height = toe_h + (collar_h - toe_h) * _smoothstep(0.15, 0.8, 1 - xn)
    rings = []
    centre = np.array([-0.15 * length, 0.0])
    for t in np.linspace(0, 1, 9):
        a = t * np.pi / 2
        shrink = 0.92 * (1 - np.cos(a)) ** 1.5
        ring_xy = centre + (np.column_stack([x, y]) - centre) * (1 - shrink)
        rings.append(np.column_stack([ring_xy, z_sole + height * np.sin(a)]))
    upper = loft(rings)
    parts = [(upper, "fabric", "box"), (sole, "rubber", "box")]
    # the foot opening with a rim, near the heel on top of the upper
    open_x = -0.5 * length + rng.uniform(0.17, 0.24) * length
    open_a, open_b = rng.uniform(0.13, 0.17) * length, 0.3 * width
    theta = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    rim_xy = np.column_stack([open_x + open_a * np.cos(theta), open_b * np.sin(theta)])
    rim_z = _surface_height(upper, rim_xy)
    rim_z = np.convolve(np.concatenate([rim_z[-3:], rim_z, rim_z[:3]]), np.ones(7) / 7, "valid") + 0.002
    lid = [np.column_stack([rim_xy, rim_z - 0.006]), np.column_stack([rim_xy, rim_z])]
    for s in (0.7, 0.4):  # follow the dome inside the rim so the dark opening stays visible
        ring_xy = np.column_stack([open_x + s * open_a * np.cos(theta), s * open_b * np.sin(theta)])
        lid.append(np.column_stack([ring_xy, _surface_height(upper, ring_xy).max() + 0.003 + 0 * theta]))
    opening = loft(lid)
    parts.append((opening, "rubber", "box"))
    extras = []
    if rng.random() < 0.7:
        path = np.column_stack([rim_xy, rim_z])
        path = np.vstack([path, path[:1]])
        extras.append(tube(path, rng.uniform(0.005, 0.009), sides=8))
    if rng.random() < 0.75:  # laces across the instep
        for xs in np.linspace(open_x + open_a + 0.01, open_x + open_a + rng.uniform(0.06, 0.1), int(rng.integers(3, 6))):
            ys = np.linspace(-0.2 * width, 0.2 * width, 5)
            zs = _surface_height(upper, np.column_stack([np.full(5, xs), ys])) + 0.003
            extras.append(tube(np.column_stack([np.full(5, xs), ys, zs]), rng.uniform(0.002, 0.004), sides=6))
    if rng.random() < 0.5:  # pull tab at the heel
        zt = float(_surface_height(upper, np.array([[-0.5 * length + 0.01, 0.0]]))[0])
        extras.append(box([0.008, 0.03, 0.035], [-0.5 * length + 0.006, 0, zt - 0.005]))
    if extras:
        parts.append((merge(extras), "print", "box"))
    return parts


_BUILDERS = {"shoe": _shoe}

# texture size (width, height) per part role: main parts larger, small parts smaller
TEXTURE_SIZE = (384, 256)


def object_seed(category: str, instance: int, seed: int = 0) -> int:
    """The rng seed of one object: a stable hash of (category, instance, seed)."""
    return stable_seed("lfm3d-object", category, int(instance), int(seed))


def make_object(category: str, instance: int, seed: int = 0) -> ObjectMesh:
    """The procedural object `instance` of `category`, deterministic in (category, instance,
    seed): textured parts in the canonical frame, normalized with `normalize_parts`."""
    if category not in _BUILDERS:
        raise ValueError(f"unknown category {category!r}; choose from {CATEGORIES}")
    rng = np.random.default_rng(object_seed(category, instance, seed))
    raw = _BUILDERS[category](rng)
    meshes, world_from_nocs = normalize_parts([m for m, _, _ in raw])
    parts = []
    for mesh, (_, style, mapping) in zip(meshes, raw):
        image = make_texture(rng, *TEXTURE_SIZE, style=style)
        parts.append(textured(mesh, image, mapping))
    return ObjectMesh(parts, world_from_nocs, category, int(instance), f"{category}_{instance:04d}_s{seed}")


CATEGORIES = tuple(_BUILDERS)
