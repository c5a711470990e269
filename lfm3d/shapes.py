"""Object meshes in a per-category canonical frame, normalized as in the paper.

Canonical frame (shared by every instance of a category, so NOCS is meaningful): metres,
x = object front, y = object left, z = up, bounding-box centre at the origin, longest side
`EXTENT` (about 30 cm). NOCS = coordinates in the unit cube of that frame:
`nocs = (X - centre) / extent + 0.5`, i.e. X_world = world_from_nocs @ [nocs, 1].

Procedural categories (`make_object(category, instance, seed)`, deterministic): the training
classes `SEEN_CATEGORIES` (shoe, camera, mug, bottle; shoe and camera are the paper's two
evaluated known classes) and `UNSEEN_CATEGORIES` (chair, book, cereal_box, laptop: stand-ins
for Objectron's unseen classes). Each is a family of closed triangle meshes built from
lofts, surfaces of revolution, tubes and (rounded) boxes, with proportions and optional
parts drawn per instance. Every part has UVs (`textures.box_uv` / `cylinder_uv`) and its own
RGB texture (480x320 main parts, 240x160 small ones) mixing photos, noise, shapes and words.
Objects have 2-4 parts and at most about 1.3k faces, all facing outwards (no double-sided
material needed). Per category, front/up:
  shoe: toe +x, sole down; camera: lens +x, grip at -y; mug: handle +y; bottle: neck up;
  chair: seat faces +x, back at -x; book: lying flat, cover up, spine at -y;
  cereal_box: standing, wide printed front +x; laptop: user side +x, hinge and screen at -x.
All stand on their bottom (z = min). `load_gso_model` / `load_mesh_folder` read real textured
meshes in Google Scanned Objects' layout with the same normalization; `load_object(source, ...)`
picks the procedural objects or a mesh folder with a category map (`read_mesh_folder`), the mesh
source of the pair and crop sets.
"""
from __future__ import annotations

import csv
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from lfm3d.meshes import (box, cylinder, loft, merge, revolve, rounded_box, rounded_rect, smoothstep, surface_height,
                          tube)
from lfm3d.textures import keyboard_texture, make_texture, paste_in_tile, photo_images, stable_seed, textured

__all__ = [
    "CATEGORIES", "EXTENT", "PROCEDURAL", "SEEN_CATEGORIES", "UNSEEN_CATEGORIES", "MeshFolder", "ObjectMesh",
    "load_gso_model", "load_mesh_folder", "load_object", "make_object", "mesh_fingerprint", "normalize_parts",
    "photo_images", "read_mesh_folder",
]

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




# ---------------------------------------------------------------- categories
# Each builder takes an rng and returns [(mesh in the canonical frame, texture image, UV
# mapping "box" or "cylinder")], one entry per textured part (parts sharing a texture are
# merged); make_object normalizes the meshes and attaches UVs and textures.

LARGE_TEXTURE = (480, 320)  # (width, height) of a main part's texture (3:2 for box_uv)
SMALL_TEXTURE = (240, 160)  # small parts


def _tex(rng: np.random.Generator, style: str, small: bool = False, colour=None):
    return make_texture(rng, *(SMALL_TEXTURE if small else LARGE_TEXTURE), style=style, colour=colour)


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
    n = 40
    u = np.linspace(0, 2 * np.pi, n, endpoint=False)
    cu, su = np.cos(u), np.sin(u)
    x = 0.5 * length * np.sign(cu) * np.abs(cu) ** rng.uniform(0.7, 0.9)
    xn = x / length + 0.5  # 0 heel .. 1 toe
    half_w = 0.5 * width * (0.72 + 0.28 * smoothstep(0.1, 0.7, xn) - 0.25 * smoothstep(0.85, 1.0, xn) ** 2)
    y = half_w * np.sign(su) * np.abs(su) ** 0.85
    y -= (su > 0) * width * rng.uniform(0.0, 0.08) * np.exp(-(((xn - 0.45) / 0.12) ** 2))  # arch, inner side
    z_bottom = toe_spring * smoothstep(0.75, 1.0, xn) ** 2
    z_sole = z_bottom + sole_t + heel_h * (1 - smoothstep(0.25, 0.5, xn))
    flare = rng.uniform(1.02, 1.07)
    sole = loft([np.column_stack([x * flare, y * flare, z_bottom]), np.column_stack([x * flare, y * flare, z_sole])])
    height = toe_h + (collar_h - toe_h) * smoothstep(0.15, 0.8, 1 - xn)
    rings = []
    centre = np.array([-0.15 * length, 0.0])
    for t in np.linspace(0, 1, 7):
        a = t * np.pi / 2
        shrink = 0.92 * (1 - np.cos(a)) ** 1.5
        ring_xy = centre + (np.column_stack([x, y]) - centre) * (1 - shrink)
        rings.append(np.column_stack([ring_xy, z_sole + height * np.sin(a)]))
    upper = loft(rings)
    parts = [(upper, _tex(rng, "fabric"), "box"), (sole, _tex(rng, "rubber"), "box")]
    # the foot opening with a rim, near the heel on top of the upper
    open_x = -0.5 * length + rng.uniform(0.17, 0.24) * length
    open_a, open_b = rng.uniform(0.13, 0.17) * length, 0.3 * width
    theta = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    rim_xy = np.column_stack([open_x + open_a * np.cos(theta), open_b * np.sin(theta)])
    rim_z = surface_height(upper, rim_xy)
    rim_z = np.convolve(np.concatenate([rim_z[-3:], rim_z, rim_z[:3]]), np.ones(7) / 7, "valid") + 0.002
    lid = [np.column_stack([rim_xy, rim_z - 0.006]), np.column_stack([rim_xy, rim_z])]
    for s in (0.7, 0.4):  # follow the dome inside the rim so the dark opening stays visible
        ring_xy = np.column_stack([open_x + s * open_a * np.cos(theta), s * open_b * np.sin(theta)])
        lid.append(np.column_stack([ring_xy, np.full(len(theta), surface_height(upper, ring_xy).max() + 0.003)]))
    opening = loft(lid)
    parts.append((opening, _tex(rng, "rubber", small=True), "box"))
    extras = []
    if rng.random() < 0.7:
        path = np.column_stack([rim_xy, rim_z])
        path = np.vstack([path, path[:1]])
        extras.append(tube(path, rng.uniform(0.005, 0.009), sides=6))
    if rng.random() < 0.75:  # laces across the instep
        for xs in np.linspace(open_x + open_a + 0.01, open_x + open_a + rng.uniform(0.06, 0.1), int(rng.integers(3, 6))):
            ys = np.linspace(-0.2 * width, 0.2 * width, 3)
            zs = surface_height(upper, np.column_stack([np.full(3, xs), ys])) + 0.003
            extras.append(tube(np.column_stack([np.full(3, xs), ys, zs]), rng.uniform(0.002, 0.004), sides=5))
    if rng.random() < 0.5:  # pull tab at the heel
        zt = float(surface_height(upper, np.array([[-0.5 * length + 0.01, 0.0]]))[0])
        extras.append(box([0.008, 0.03, 0.035], [-0.5 * length + 0.006, 0, zt - 0.005]))
    if extras:
        parts.append((merge(extras), _tex(rng, "print", small=True), "box"))
    return parts


def _camera(rng: np.random.Generator):
    """A camera: lens along +x, standing on z = 0, grip at -y (the photographer's right hand).
    Kinds compact / mirrorless / DSLR vary body size, lens radius and length (1-3 barrel
    segments), grip, viewfinder hump, flash window, buttons and rear screen."""
    kind = rng.choice(["compact", "mirrorless", "dslr"])
    d, w, h, lens_r, lens_len = {
        "compact": (rng.uniform(0.025, 0.04), rng.uniform(0.095, 0.12), rng.uniform(0.055, 0.07), rng.uniform(0.33, 0.42), rng.uniform(0.015, 0.04)),
        "mirrorless": (rng.uniform(0.035, 0.05), rng.uniform(0.11, 0.13), rng.uniform(0.065, 0.08), rng.uniform(0.38, 0.46), rng.uniform(0.03, 0.08)),
        "dslr": (rng.uniform(0.06, 0.08), rng.uniform(0.13, 0.15), rng.uniform(0.09, 0.11), rng.uniform(0.32, 0.4), rng.uniform(0.05, 0.12)),
    }[kind]
    lens_z = h / 2 + rng.uniform(-0.05, 0.05) * h
    max_lens_r = min(lens_z, h - lens_z) - 0.03 * h  # the lens never reaches below the body
    lens_r = min(lens_r * h, max_lens_r)
    has_grip = kind == "dslr" or (kind == "mirrorless" and rng.random() < 0.85)
    lens_len = min(lens_len, (1.2 if has_grip else 0.8) * d)  # longer lenses would tip the camera over
    body = [rounded_box([d, w, h], min(0.008, rng.uniform(0.1, 0.2) * min(d, h)), centre=(0, 0, h / 2))]
    lens_y = rng.uniform(-0.05, 0.2) * w if kind == "compact" else rng.uniform(0.0, 0.08) * w
    x0 = d / 2 - 0.002
    barrel = []
    segments = int(rng.integers(1, 4))
    lengths = rng.dirichlet(np.ones(segments)) * lens_len
    radius = lens_r
    for seg_len in lengths:
        barrel.append(cylinder(radius, seg_len + 0.002, centre=(x0 + seg_len / 2, lens_y, lens_z), axis="x", sections=20))
        x0 += seg_len
        radius = min(radius * rng.uniform(0.85, 1.08), max_lens_r)
    glass = [cylinder(0.8 * min(radius, lens_r), 0.003, centre=(x0, lens_y, lens_z), axis="x", sections=20)]
    glass.append(box([0.003, 0.55 * w, 0.6 * h], (-d / 2 - 0.001, 0.1 * w, 0.5 * h)))  # rear screen
    if has_grip:  # on the front at -y, shorter than the lens, its bottom flush with the body
        grip_d = min(0.6 * lens_len, rng.uniform(0.012, 0.03))
        grip_w = rng.uniform(0.18, 0.26) * w
        barrel.append(rounded_box([grip_d + 0.004, grip_w, 0.92 * h], 0.008, centre=(d / 2 + grip_d / 2 - 0.002, -w / 2 + grip_w / 2 + 0.003, 0.46 * h)))
    if kind == "dslr" or (kind == "mirrorless" and rng.random() < 0.6):  # viewfinder hump
        hump_h = rng.uniform(0.15, 0.3) * h
        hw, hd = rng.uniform(0.25, 0.4) * w, 0.8 * d
        rings = []
        for z, s in ((h - 0.004, 1.0), (h + hump_h, rng.uniform(0.5, 0.8))):
            ring = rounded_rect(s * hd / 2, s * hw / 2, 0.004)
            rings.append(np.column_stack([ring + [0, lens_y], np.full(len(ring), z)]))
        body.append(loft(rings))
    if kind == "compact" or rng.random() < 0.3:  # flash window on the front
        body.append(box([0.004, rng.uniform(0.12, 0.2) * w, rng.uniform(0.1, 0.16) * h], (d / 2 + 0.001, rng.choice([-0.3, 0.32]) * w, 0.82 * h)))
    body.append(cylinder(rng.uniform(0.004, 0.007), 0.008, centre=(0.15 * d, -0.33 * w, h + 0.003)))  # shutter
    if rng.random() < 0.7:  # mode dial
        body.append(cylinder(rng.uniform(0.008, 0.013), 0.008, centre=(-0.1 * d, 0.33 * w, h + 0.003)))
    body_style = rng.choice(["metal", "fabric"] if kind == "compact" else ["rubber", "metal", "fabric"])
    return [
        (merge(body), _tex(rng, body_style), "box"),
        (merge(barrel), _tex(rng, "rubber"), "box"),
        (merge(glass), _tex(rng, "screen", small=True), "box"),
    ]


def _mug(rng: np.random.Generator):
    """A mug: axis z, standing on z = 0, handle at +y. Varies radius, height, taper, bulge,
    wall thickness, handle shape (round / squarish / ear) and cross-section."""
    radius, height = rng.uniform(0.035, 0.05), rng.uniform(0.08, 0.12)
    bottom_r = radius * rng.uniform(0.75, 1.0)
    bulge = rng.uniform(-0.1, 0.15) * radius
    wall, floor = rng.uniform(0.004, 0.007), rng.uniform(0.006, 0.012)
    z_out = np.linspace(0, height, 6)
    r_out = bottom_r + (radius - bottom_r) * z_out / height + bulge * np.sin(np.pi * z_out / height)
    z_in = np.linspace(height, floor, 6)
    r_in = np.interp(z_in, z_out, r_out) - wall
    profile = np.vstack([np.column_stack([r_out, z_out]), np.column_stack([r_in, z_in])])
    body = revolve(profile, sections=28)
    z_top, z_bot = height * rng.uniform(0.72, 0.88), height * rng.uniform(0.15, 0.35)
    z_mid, half = (z_top + z_bot) / 2, (z_top - z_bot) / 2
    reach = rng.uniform(0.022, 0.042)
    squareness = rng.choice([1.0, rng.uniform(0.3, 0.6)])
    asym = rng.uniform(0.0, 0.35)
    phi = np.linspace(np.pi / 2, -np.pi / 2, 14)
    c, s = np.cos(phi), np.sin(phi)
    attach = np.interp(z_mid, z_out, r_out) - wall / 2
    y = attach + reach * np.abs(c) ** squareness * (1 + asym * s)
    z = z_mid + half * np.sign(s) * np.abs(s) ** squareness
    handle = tube(np.column_stack([np.zeros_like(y), y, z]), rng.uniform(0.005, 0.009), sides=8, aspect=rng.uniform(0.5, 1.5))
    return [(body, _tex(rng, "print"), "cylinder"), (handle, _tex(rng, "fabric", small=True), "box")]


def _bottle(rng: np.random.Generator):
    """A bottle: axis z, standing on z = 0, label facing all around. Varies body radius and
    height, shoulder, neck, cap, label band and an oval cross-section."""
    radius, height = rng.uniform(0.03, 0.045), rng.uniform(0.18, 0.32)
    cap_h = rng.uniform(0.012, 0.03)
    body_h = height * rng.uniform(0.45, 0.7)
    shoulder_h = height * rng.uniform(0.06, 0.2)
    neck_r = radius * rng.uniform(0.25, 0.45)
    neck_top = height - cap_h
    t = np.linspace(0, 1, 6)
    profile = np.vstack([
        [[0.9 * radius, 0.0], [radius, 0.008]],
        np.column_stack([np.full(3, radius), np.linspace(0.02, body_h, 3)]),
        np.column_stack([neck_r + (radius - neck_r) * np.cos(t * np.pi / 2) ** rng.uniform(0.6, 1.5), body_h + t * shoulder_h])[1:],
        [[neck_r, neck_top - 0.004], [neck_r * 1.15, neck_top - 0.002], [neck_r, neck_top]],
    ])
    profile[:, 1] = np.maximum.accumulate(profile[:, 1])
    body = revolve(profile, sections=28)
    cap = revolve([[neck_r * 1.2, neck_top - 0.006], [neck_r * 1.2, height - 0.002], [neck_r * 1.1, height]], sections=16)
    parts = [(body, _tex(rng, rng.choice(["metal", "fabric"])), "cylinder"), (cap, _tex(rng, "metal", small=True), "cylinder")]
    if rng.random() < 0.85:
        z0 = body_h * rng.uniform(0.1, 0.35)
        z1 = body_h * rng.uniform(0.7, 0.98)
        band = revolve([[radius * 1.002, z0], [radius * 1.01, z0], [radius * 1.01, z1], [radius * 1.002, z1]], sections=28)
        parts.append((band, _tex(rng, "label"), "cylinder"))
    if rng.random() < 0.3:  # oval bottle (shampoo, sauce)
        squash = np.diag([1.0, rng.uniform(0.55, 0.85), 1.0, 1.0])
        for mesh, _, _ in parts:
            mesh.apply_transform(squash)
    return parts


def _chair(rng: np.random.Generator):
    """A chair: seat facing +x, back at -x, legs on z = 0. Varies seat size and height, leg
    shape, back style (panel / vertical slats / horizontal rails) and tilt, arms,
    stretchers and a cushion."""
    w, d = rng.uniform(0.4, 0.5), rng.uniform(0.38, 0.48)
    seat_h, seat_t = rng.uniform(0.42, 0.48), rng.uniform(0.02, 0.05)
    back_h = rng.uniform(0.3, 0.5)
    inset = rng.uniform(0.01, 0.03)
    round_legs = rng.random() < 0.5
    leg_r = rng.uniform(0.012, 0.022)
    frame = []
    corners = [(sx * (d / 2 - inset - leg_r), sy * (w / 2 - inset - leg_r)) for sx in (1, -1) for sy in (1, -1)]
    leg_top = seat_h - seat_t
    for x, y in corners:
        if round_legs:
            frame.append(tube([[x, y, 0.0], [x, y, leg_top / 2], [x, y, leg_top + 0.002]], [leg_r * rng.uniform(0.6, 1), leg_r, leg_r], sides=8))
        else:
            frame.append(box([2 * leg_r, 2 * leg_r, leg_top + 0.002], (x, y, leg_top / 2)))
    if rng.random() < 0.4:  # stretchers between front and back legs
        z = rng.uniform(0.1, 0.2)
        for sy in (1, -1):
            y = sy * (w / 2 - inset - leg_r)
            frame.append(cylinder(0.4 * leg_r, d - 2 * inset - 2 * leg_r, centre=(0, y, z), axis="x", sections=8))
    back = []
    post = 0.8 * leg_r
    for sy in (1, -1):
        back.append(box([2 * post, 2 * post, back_h], (-d / 2 + inset + leg_r, sy * (w / 2 - inset - leg_r), seat_h + back_h / 2)))
    style = rng.choice(["panel", "slats", "rails"])
    x_back = -d / 2 + inset + leg_r
    inner_w = w - 2 * (inset + leg_r + post)
    if style == "panel":
        ph = back_h * rng.uniform(0.35, 0.9)
        back.append(box([rng.uniform(0.015, 0.03), inner_w + 0.004, ph], (x_back, 0, seat_h + back_h - ph / 2)))
    else:
        rail = rng.uniform(0.04, 0.08)
        back.append(box([0.02, inner_w + 0.004, rail], (x_back, 0, seat_h + back_h - rail / 2)))
        n = int(rng.integers(2, 6))
        if style == "slats":
            for y in np.linspace(-inner_w / 2, inner_w / 2, n + 2)[1:-1]:
                back.append(box([0.012, rng.uniform(0.02, 0.05), back_h - rail + 0.002], (x_back, y, seat_h + (back_h - rail) / 2)))
        else:
            for z in np.linspace(seat_h, seat_h + back_h - rail, n + 1)[1:-1]:
                back.append(box([0.015, inner_w + 0.004, 0.025], (x_back, 0, z)))
    tilt = np.radians(rng.uniform(0, 14))
    pivot = np.array([x_back, 0, seat_h])
    rotation = trimesh.transformations.rotation_matrix(-tilt, [0, 1, 0], pivot)
    for m in back:
        m.apply_transform(rotation)
    frame += back
    if rng.random() < 0.3:  # arms
        arm_z = seat_h + rng.uniform(0.15, 0.22)  # below the back's top
        for sy in (1, -1):
            y = sy * (w / 2 - inset - leg_r)
            frame.append(box([d - inset, 0.05, 0.025], (0.0, y, arm_z)))
            frame.append(box([2 * post, 2 * post, arm_z - seat_h], (d / 2 - inset - leg_r - 0.02, y, (arm_z + seat_h) / 2)))
    seat = rounded_box([d, w, seat_t], rng.uniform(0.003, 0.03), centre=(0, 0, seat_h - seat_t / 2))
    frame_style = rng.choice(["wood", "metal"])
    parts = [(merge(frame), _tex(rng, frame_style), "box"), (seat, _tex(rng, rng.choice(["wood", "fabric"])), "box")]
    if rng.random() < 0.4:
        cushion_t = rng.uniform(0.02, 0.05)
        cushion = rounded_box([d * 0.92, w * 0.92, cushion_t], cushion_t / 2, centre=(0.01, 0, seat_h + cushion_t / 2 - 0.002))
        parts.append((cushion, _tex(rng, "fabric", small=True), "box"))
    return parts


def _book(rng: np.random.Generator):
    """A book lying flat: front cover up (+z), spine at -y, lower edge of the cover at +x.
    Varies size, thickness, hardcover (overhang, thick boards) or paperback."""
    length, width = rng.uniform(0.15, 0.26), rng.uniform(0.10, 0.19)
    thick = rng.uniform(0.01, 0.06)
    hard = rng.random() < 0.6
    board = rng.uniform(0.002, 0.004) if hard else rng.uniform(0.0008, 0.0015)
    over = rng.uniform(0.003, 0.006) if hard else 0.0
    covers = [
        box([length, width, board], (0, 0, thick - board / 2)),
        box([length, width, board], (0, 0, board / 2)),
        box([length, board, thick], (0, -width / 2 + board / 2, thick / 2)),
    ]
    pages = box([length - 2 * over, width - over - board, thick - 2 * board + 0.0004], (0, (board - over) / 2, thick / 2))
    cover_image = _tex(rng, "print")
    paste_in_tile(cover_image, make_texture(rng, 200, 260, "label"), axis=2, negative=False, inset=0.05)
    return [(merge(covers), cover_image, "box"), (pages, _tex(rng, "pages", small=True), "box")]


def _cereal_box(rng: np.random.Generator):
    """A cereal box standing on z = 0, wide printed front facing +x. Varies the three sides
    and optional open top flaps."""
    depth, width, height = rng.uniform(0.05, 0.09), rng.uniform(0.18, 0.28), rng.uniform(0.25, 0.34)
    shell = [box([depth, width, height], (0, 0, height / 2))]
    if rng.random() < 0.3:  # open top flaps, tilted outwards about the long top edges
        flap_h = rng.uniform(0.4, 0.5) * depth * 2
        for sx in (1, -1):
            flap = box([0.0015, width, flap_h], (sx * depth / 2, 0, height + flap_h / 2))
            pivot = [sx * depth / 2, 0, height]
            flap.apply_transform(trimesh.transformations.rotation_matrix(sx * np.radians(rng.uniform(15, 60)), [0, 1, 0], pivot))
            shell.append(flap)
    image = _tex(rng, "print")
    paste_in_tile(image, make_texture(rng, 240, 320, "print"), axis=0, negative=False)
    paste_in_tile(image, make_texture(rng, 240, 320, "label"), axis=0, negative=True, inset=0.05)
    return [(merge(shell), image, "box")]


def _laptop(rng: np.random.Generator):
    """An open laptop: user side +x, hinge at -x, base on z = 0. Varies width, depth, base and
    lid thickness, opening angle, a keyboard deck and a photo on the screen."""
    width, depth = rng.uniform(0.28, 0.36), rng.uniform(0.19, 0.25)
    base_t, lid_t = rng.uniform(0.012, 0.022), rng.uniform(0.005, 0.01)
    base = rounded_box([depth, width, base_t], rng.uniform(0.004, 0.012), centre=(0, 0, base_t / 2))
    lid_h = 0.98 * depth
    lid = rounded_box([lid_t, width, lid_h], 0.004, centre=(-depth / 2 + lid_t / 2, 0, base_t + lid_h / 2))
    screen = box([0.001, 0.92 * width, 0.86 * lid_h], (-depth / 2 + lid_t + 0.0004, 0, base_t + 0.5 * lid_h))
    pivot = [-depth / 2, 0, base_t]
    tilt = trimesh.transformations.rotation_matrix(-np.radians(rng.uniform(5, 28)), [0, 1, 0], pivot)
    lid.apply_transform(tilt)
    screen.apply_transform(tilt)
    base_image = _tex(rng, "metal")
    deck = keyboard_texture(rng, 320, 240).rotate(90, expand=True)  # key rows along y
    paste_in_tile(base_image, deck, axis=2, negative=False)
    screen_image = _tex(rng, "screen", small=True)
    paste_in_tile(screen_image, make_texture(rng, 200, 140, "screen"), axis=0, negative=False)
    return [(base, base_image, "box"), (lid, _tex(rng, "metal"), "box"), (screen, screen_image, "box")]


SEEN_CATEGORIES = ("shoe", "camera", "mug", "bottle")  # training classes; shoe, camera evaluated
UNSEEN_CATEGORIES = ("chair", "book", "cereal_box", "laptop")  # stand-ins for Objectron's unseen
_BUILDERS = {
    "shoe": _shoe, "camera": _camera, "mug": _mug, "bottle": _bottle,
    "chair": _chair, "book": _book, "cereal_box": _cereal_box, "laptop": _laptop,
}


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
    parts = [textured(mesh, image, mapping) for mesh, (_, image, mapping) in zip(meshes, raw)]
    return ObjectMesh(parts, world_from_nocs, category, int(instance), f"{category}_{instance:04d}_s{seed}")


CATEGORIES = SEEN_CATEGORIES + UNSEEN_CATEGORIES


# ---------------------------------------------------------------- real meshes (GSO layout)


def _as_textured(part: trimesh.Trimesh) -> trimesh.Trimesh:
    """Give a part without an image texture (plain material or colours) a 2x2 image of its
    mean colour and zero UVs, so every part carries TextureVisuals with an image."""
    visual = part.visual
    if isinstance(visual, trimesh.visual.TextureVisuals) and getattr(visual.material, "image", None) is not None \
            and visual.uv is not None and len(visual.uv) == len(part.vertices):
        return part
    if isinstance(visual, trimesh.visual.TextureVisuals):
        colour = np.asarray(visual.material.main_color)[:3]
    else:
        colour = np.asarray(visual.main_color)[:3]
    image = Image.fromarray(np.full((2, 2, 3), colour, np.uint8), "RGB")
    out = part.copy()
    material = trimesh.visual.material.SimpleMaterial(image=image, diffuse=[255, 255, 255, 255])
    out.visual = trimesh.visual.TextureVisuals(uv=np.zeros((len(out.vertices), 2)), image=image, material=material)
    return out


def load_gso_model(model_dir: str | Path, category: str = "unknown", instance: int = 0,
                   canonical_from_model: np.ndarray | None = None) -> ObjectMesh:
    """A Google Scanned Objects model folder (`<model>/meshes/model.obj` with its .mtl and
    texture, GSO keeps it in `<model>/materials/textures/texture.png`), loaded with its
    texture and normalized like the procedural objects. canonical_from_model (3,3): optional
    rotation into the category's canonical frame (x front, y left, z up); GSO models are
    z-up already. Raises FileNotFoundError / ValueError naming the file when it is missing,
    unreadable or has no triangles."""
    model_dir = Path(model_dir)
    path = model_dir / "meshes" / "model.obj"
    if not path.is_file():
        raise FileNotFoundError(f"no mesh file {path} (expected the GSO layout <model>/meshes/model.obj)")
    if path.stat().st_size == 0:
        raise ValueError(f"mesh file {path} is empty")
    try:
        # the model folder is the user's own: let the .mtl point outside meshes/ (../materials)
        resolver = trimesh.resolvers.FilePathResolver(path, allow_anywhere=True)
        scene = trimesh.load(path, force="scene", process=False, resolver=resolver)
        parts = [g for g in scene.dump() if isinstance(g, trimesh.Trimesh) and len(g.faces) > 0]
    except Exception as e:  # trimesh raises many kinds of errors on bad files
        raise ValueError(f"cannot read mesh file {path}: {e}") from e
    if not parts:
        raise ValueError(f"mesh file {path} has no triangles")
    gso_texture = model_dir / "materials" / "textures" / "texture.png"
    for p in parts:  # GSO's .mtl names texture.png, which lives in materials/textures/
        visual = p.visual
        if isinstance(visual, trimesh.visual.TextureVisuals) and visual.uv is not None \
                and getattr(visual.material, "image", None) is None and gso_texture.is_file():
            visual.material.image = Image.open(gso_texture).convert("RGB")
    if canonical_from_model is not None:
        transform = np.eye(4)
        transform[:3, :3] = canonical_from_model
        for p in parts:
            p.apply_transform(transform)
    parts = [_as_textured(p) for p in parts]
    parts, world_from_nocs = normalize_parts(parts)
    return ObjectMesh(parts, world_from_nocs, category, int(instance), model_dir.name)


def load_mesh_folder(root: str | Path, category: str = "unknown") -> list[ObjectMesh]:
    """Every GSO-layout model under `root` (sub-folders with meshes/model.obj), in sorted
    order, instance = index. Raises FileNotFoundError when there is none."""
    root = Path(root)
    models = sorted(p.parent.parent for p in root.glob("*/meshes/model.obj"))
    if not models:
        raise FileNotFoundError(f"no models (<name>/meshes/model.obj) under {root}")
    return [load_gso_model(m, category, i) for i, m in enumerate(models)]


# ---------------------------------------------------------------- mesh sources
PROCEDURAL = "procedural"   # the mesh source of `make_object`
CATEGORY_MAP_FILES = ("categories.json", "categories.csv")


@dataclass(frozen=True)
class MeshFolder:
    """A folder of GSO-layout models with a category map: `categories.json` (an object
    {model folder name: category}) or `categories.csv` (header `model,category`, a row a model).
    models: category -> its model folders' names, sorted (instance i = the i-th)."""

    root: Path
    map_file: Path
    models: dict[str, tuple[str, ...]]

    def model_dir(self, category: str, instance: int) -> Path:
        """The folder of instance `instance` of `category`, or ValueError naming the map file."""
        names = self.models.get(category, ())
        if not names:
            raise ValueError(f"{self.map_file}: no model of category {category!r} (it maps models to "
                             f"{sorted(self.models)})")
        if not 0 <= int(instance) < len(names):
            raise ValueError(f"{self.map_file}: instance {instance} of {category!r} does not exist: the folder has "
                             f"{len(names)} {category} models (instances 0 to {len(names) - 1})")
        return self.root / names[int(instance)]


def read_mesh_folder(root: str | Path) -> MeshFolder:
    """The `MeshFolder` at `root`, every mapped model checked to have meshes/model.obj; errors
    (FileNotFoundError / ValueError) name the folder or map file and what is wrong."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"mesh folder {root} does not exist (a mesh source is 'procedural' or a folder)")
    found = [root / name for name in CATEGORY_MAP_FILES if (root / name).is_file()]
    if not found:
        raise FileNotFoundError(f"mesh folder {root} has no category map ({' or '.join(CATEGORY_MAP_FILES)})")
    map_file = found[0]
    try:
        text = map_file.read_text(encoding="utf-8")
        if map_file.suffix == ".json":
            mapping = json.loads(text)
            if not isinstance(mapping, dict):
                raise ValueError(f"expected an object {{model: category}}, got a {type(mapping).__name__}")
        else:
            rows = list(csv.DictReader(text.splitlines()))
            if rows and not {"model", "category"} <= set(rows[0]):
                raise ValueError("the header must be model,category")
            mapping = {row["model"]: row["category"] for row in rows}
    except (UnicodeDecodeError, ValueError) as e:
        raise ValueError(f"cannot read category map {map_file}: {e}") from e
    bad = [k for k, v in mapping.items() if not isinstance(k, str) or not isinstance(v, str) or not k or not v]
    if bad or not mapping:
        raise ValueError(f"category map {map_file}: " + (f"entry {bad[0]!r} is not a model name -> category name"
                                                         if bad else "maps no model"))
    missing = [m for m in mapping if not (root / m / "meshes" / "model.obj").is_file()]
    if missing:
        raise FileNotFoundError(f"category map {map_file} names {missing[0]!r}, which has no "
                                f"{root / missing[0] / 'meshes' / 'model.obj'}")
    models: dict[str, list[str]] = {}
    for model, category in mapping.items():
        models.setdefault(category, []).append(model)
    return MeshFolder(root, map_file, {c: tuple(sorted(m)) for c, m in models.items()})


def mesh_fingerprint(source: str | Path) -> str:
    """sha256 of a mesh folder's category map and of the names and sizes of its models' files
    (what pair and crop sets key on: editing a model re-renders them)."""
    folder = read_mesh_folder(source)
    digest = hashlib.sha256(folder.map_file.read_bytes())
    for names in folder.models.values():
        for name in names:
            for path in sorted(p for p in (folder.root / name).rglob("*") if p.is_file()):
                digest.update(f"{path.relative_to(folder.root)}:{path.stat().st_size}\n".encode())
    return digest.hexdigest()


def load_object(source: str, category: str, instance: int, seed: int = 0) -> ObjectMesh:
    """Object `instance` of `category` from a mesh source: "procedural" (`make_object`, with
    `seed`) or a `MeshFolder`'s path (the category's instance-th model, `load_gso_model`)."""
    if source == PROCEDURAL:
        return make_object(category, instance, seed)
    return load_gso_model(read_mesh_folder(source).model_dir(category, instance), category, instance)


def check_objects(source: str, categories, instances) -> None:
    """ValueError / FileNotFoundError, before any rendering, when a (category, instance) of a
    mesh folder `source` does not exist (procedural: nothing to check before `make_object`)."""
    if source == PROCEDURAL:
        return
    folder = read_mesh_folder(source)
    for category in categories:
        folder.model_dir(category, max(instances))
        folder.model_dir(category, min(instances))
