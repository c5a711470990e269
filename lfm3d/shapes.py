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
