"""Mesh building blocks of the procedural categories (lfm3d.shapes): lofted rings, solids of
revolution, tubes along a path, boxes, cylinders, rounded boxes, merging, and the height of a
surface below points. Every mesh is a watertight-ish `trimesh.Trimesh` with outward normals,
in metres.
"""
from __future__ import annotations

import numpy as np
import trimesh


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


def cylinder(radius: float, length: float, centre=(0, 0, 0), axis: str = "z", sections: int = 16) -> trimesh.Trimesh:
    """Capped cylinder along the x, y or z axis."""
    m = trimesh.creation.cylinder(radius=radius, height=length, sections=sections)
    rot = {"z": np.eye(4), "x": trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]),
           "y": trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])}[axis]
    m.apply_transform(rot)
    m.apply_translation(centre)
    return m


def rounded_rect(half_x: float, half_y: float, corner: float, per_corner: int = 4) -> np.ndarray:
    """Closed ring (4 * per_corner, 2) of a rectangle with rounded corners, counter-clockwise."""
    corner = float(np.clip(corner, 1e-6, min(half_x, half_y)))
    points = []
    for q, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1))):
        angles = np.linspace(0, np.pi / 2, per_corner) + q * np.pi / 2
        cx, cy = sx * (half_x - corner), sy * (half_y - corner)
        points.append(np.column_stack([cx + corner * np.cos(angles), cy + corner * np.sin(angles)]))
    return np.concatenate(points)


def rounded_box(size, radius: float, centre=(0, 0, 0), bevel_steps: int = 2) -> trimesh.Trimesh:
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


def smoothstep(a: float, b: float, x):
    t = np.clip((np.asarray(x, float) - a) / (b - a), 0, 1)
    return t * t * (3 - 2 * t)


def surface_height(mesh: trimesh.Trimesh, xy: np.ndarray, k: int = 6) -> np.ndarray:
    """Approximate top-surface height of `mesh` above query points xy (M, 2): the highest z
    among the k vertices nearest in xy."""
    d = np.linalg.norm(mesh.vertices[None, :, :2] - xy[:, None], axis=-1)
    nearest = np.argsort(d, axis=1)[:, :k]
    return mesh.vertices[nearest, 2].max(axis=1)
