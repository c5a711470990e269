"""Texture images and UV mapping for the procedural objects.

Photos: the freely licensed colour and grey photos shipped in scikit-image's data folder
(only those its docstrings mark CC0 or public domain). Procedural textures mix those photos
with multi-octave noise, warped stripes, shapes and random text, so that every part carries
rich, non-periodic detail for keypoint detectors (SIFT, ALIKED).

UV mapping: `box_uv` (a per-face dominant-axis projection into a 3x2 atlas, one distinct
tile for each of the six directions, so opposite sides never share texture) and
`cylinder_uv` (side unwrapped around z, caps in the top strip).
"""
from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import cv2
import numpy as np
import trimesh
from PIL import Image, ImageDraw, ImageFont

from lfm3d.io import wheel_file

# file name -> licence, as stated in skimage/data/_fetchers.py (scikit-image 0.2x)
PHOTO_LICENCES = {
    "astronaut.png": "public domain (NASA)",
    "brick.png": "CC0 (cc0textures.com Bricks25)",
    "grass.png": "CC0 (cc0textures.com Grass001)",
    "gravel.png": "CC0 (cc0textures.com Gravel04)",
    "camera.png": "CC0 (photographer Lav Varshney)",
    "chelsea.png": "CC0 (photographer Stefan van der Walt)",
    "coffee.png": "CC0 (photographer Rachel Michetti)",
    "hubble_deep_field.jpg": "public domain (NASA)",
    "retina.jpg": "CC0 1.0",
    "rocket.jpg": "public domain (SpaceX)",
    "text.png": "public domain",
    "clock_motion.png": "public domain (photographer Stefan van der Walt)",
    "cell.png": "CC0",
}
PHOTO_MAX_SIDE = 640  # photos are downscaled so their longest side is at most this


def stable_seed(*keys) -> int:
    """A 64-bit seed from the string forms of `keys`, identical across runs and machines
    (Python's hash() is salted per process, so it is never used)."""
    digest = hashlib.sha256("/".join(str(k) for k in keys).encode()).digest()
    return int.from_bytes(digest[:8], "little")


@functools.lru_cache(maxsize=1)
def _photos() -> tuple[np.ndarray, ...]:
    folder = Path(wheel_file("scikit-image", "skimage/data/README.txt")).parent
    out = []
    for name in PHOTO_LICENCES:
        path = folder / name
        if not path.exists():
            raise FileNotFoundError(f"scikit-image photo missing: {path}")
        img = Image.open(path).convert("RGB")
        scale = PHOTO_MAX_SIDE / max(img.size)
        if scale < 1:
            img = img.resize((round(img.width * scale), round(img.height * scale)), Image.LANCZOS)
        arr = np.asarray(img, dtype=np.uint8).copy()
        arr.flags.writeable = False
        out.append(arr)
    return tuple(out)


def photo_images() -> list[np.ndarray]:
    """The CC0 / public-domain photos of scikit-image's data folder (`PHOTO_LICENCES`), each
    (H, W, 3) uint8 RGB (grey ones replicated), longest side <= PHOTO_MAX_SIDE. Cached and
    read-only; copy before modifying."""
    return list(_photos())


# ---------------------------------------------------------------- procedural textures


def _noise(rng: np.random.Generator, h: int, w: int, channels: int = 1, octaves=(4, 8, 16, 32, 64, 128)) -> np.ndarray:
    """Multi-octave value noise, (h, w, channels) float32 in about [0, 1]."""
    total = np.zeros((h, w, channels), np.float32)
    weight = 0.0
    for i, cells in enumerate(octaves):
        grid = rng.random((cells, cells, channels)).astype(np.float32)
        layer = cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC).reshape(h, w, channels)
        amp = 0.75**i
        total += amp * layer
        weight += amp
    return np.clip(total / weight, 0, 1)


def _random_colour(rng: np.random.Generator, saturation=(0.3, 0.9), value=(0.3, 0.95)) -> np.ndarray:
    """A random RGB colour in [0, 1], (3,)."""
    h = rng.uniform(0, 180)
    hsv = np.uint8([[[h, rng.uniform(*saturation) * 255, rng.uniform(*value) * 255]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32) / 255


def _photo_crop(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A random crop of a random photo, resized to (h, w, 3) float32 in [0, 1]."""
    photos = _photos()
    photo = photos[rng.integers(len(photos))]
    ph, pw = photo.shape[:2]
    frac = rng.uniform(0.35, 1.0)
    ch, cw = max(8, int(ph * frac)), max(8, int(pw * frac))
    y0, x0 = rng.integers(0, ph - ch + 1), rng.integers(0, pw - cw + 1)
    crop = photo[y0 : y0 + ch, x0 : x0 + cw]
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    return cv2.resize(np.ascontiguousarray(crop), (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255


def _stripes(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Noise-warped stripes of random direction and period, (h, w, 1) float32 in [0, 1]."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    angle = rng.uniform(0, np.pi)
    period = rng.uniform(6, 40)
    warp = (_noise(rng, h, w, 1, octaves=(3, 6))[..., 0] - 0.5) * rng.uniform(0, 3) * period
    phase = (x * np.cos(angle) + y * np.sin(angle) + warp) * 2 * np.pi / period
    return (0.5 + 0.5 * np.sin(phase))[..., None]


_LETTERS = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789"


def _draw_marks(rng: np.random.Generator, img: Image.Image, n_shapes: int, n_words: int, text_size=(10, 40)) -> None:
    """Draw random ellipses, rectangles, polygons and random words onto `img` in place."""
    draw = ImageDraw.Draw(img)
    w, h = img.size
    for _ in range(n_shapes):
        colour = tuple(int(c * 255) for c in _random_colour(rng, value=(0.05, 1.0)))
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        r = max(w, h) * 0.15 * rng.random() ** 2 + 3  # mostly small shapes, a few large
        kind = rng.integers(3)
        if kind == 0:
            draw.ellipse([cx - r, cy - r * rng.uniform(0.3, 1), cx + r, cy + r * rng.uniform(0.3, 1)], fill=colour)
        elif kind == 1:
            draw.rectangle([cx - r, cy - r * rng.uniform(0.2, 1), cx + r, cy + r * rng.uniform(0.2, 1)], fill=colour)
        else:
            k = int(rng.integers(3, 7))
            angles = np.sort(rng.uniform(0, 2 * np.pi, k))
            radii = r * rng.uniform(0.4, 1.0, k)
            draw.polygon([(cx + a * np.cos(t), cy + a * np.sin(t)) for a, t in zip(radii, angles)], fill=colour)
    for _ in range(n_words):
        colour = tuple(int(c * 255) for c in _random_colour(rng, value=(0.0, 1.0)))
        font = ImageFont.load_default(size=int(rng.integers(*text_size)))
        word = "".join(rng.choice(list(_LETTERS), int(rng.integers(2, 9))))
        draw.text((rng.uniform(-10, w - 10), rng.uniform(-5, h - 10)), word, fill=colour, font=font)


# style -> (noise amount, photo probability, photo opacity range, stripe probability, shapes, words)
_STYLES = {
    "fabric": (0.6, 0.5, (0.35, 0.9), 0.6, 16, 8),
    "print": (0.4, 1.0, (0.35, 0.9), 0.2, 18, 16),
    "label": (0.3, 0.8, (0.35, 0.9), 0.1, 12, 24),
    "rubber": (0.8, 0.6, (0.1, 0.35), 0.3, 10, 4),
    "metal": (0.6, 0.5, (0.2, 0.6), 0.2, 10, 8),
    "wood": (0.5, 0.3, (0.2, 0.6), 1.0, 6, 3),
    "pages": (0.3, 0.2, (0.1, 0.3), 0.0, 4, 30),
    "screen": (0.1, 1.0, (1.0, 1.0), 0.0, 8, 8),
}
TEXTURE_STYLES = tuple(_STYLES)


def make_texture(rng: np.random.Generator, width: int, height: int, style: str = "fabric", colour=None) -> Image.Image:
    """A procedural RGB texture image (PIL, size width x height) of the given style: a base
    colour modulated by fractal noise, optionally blended with a photo crop and warped
    stripes, then random shapes and words on top. Deterministic in the rng state."""
    if style not in _STYLES:
        raise ValueError(f"unknown texture style {style!r}; choose from {TEXTURE_STYLES}")
    noise_amount, p_photo, photo_alpha, p_stripes, n_shapes, n_words = _STYLES[style]
    h, w = height, width
    base = np.asarray(colour, np.float32) if colour is not None else _random_colour(rng)
    grey = {"rubber": (0.1, 0.4), "metal": (0.2, 0.85), "pages": (0.8, 0.97)}.get(style)
    if grey is not None and colour is None:
        base = np.full(3, rng.uniform(*grey), np.float32) + rng.normal(0, 0.03, 3).astype(np.float32)
    noise = _noise(rng, h, w, 3)
    img = base * (1 - noise_amount + 2 * noise_amount * noise)
    if rng.random() < p_photo:
        alpha = rng.uniform(*photo_alpha)
        tint = 0.6 + 0.4 * _random_colour(rng) if rng.random() < 0.5 else np.ones(3, np.float32)
        img = (1 - alpha) * img + alpha * _photo_crop(rng, h, w) * tint
    if rng.random() < p_stripes:
        stripe_colour = _random_colour(rng) if style != "wood" else base * rng.uniform(0.4, 0.8)
        alpha = rng.uniform(0.3, 0.8) * _stripes(rng, h, w)
        img = (1 - alpha) * img + alpha * stripe_colour
    if style == "pages":  # page edges: fine lines along the width with noise
        lines = 0.85 + 0.15 * np.sin(np.arange(h, dtype=np.float32) * rng.uniform(1.5, 3.0))[:, None, None]
        img = img * lines
    pil = Image.fromarray(np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8), "RGB")
    size = max(w, h)
    _draw_marks(rng, pil, n_shapes, n_words, text_size=(max(8, size // 40), max(12, size // 8)))
    return pil


def keyboard_texture(rng: np.random.Generator, width: int, height: int) -> Image.Image:
    """A laptop keyboard deck: rows of keys of random widths with random letters on a noisy
    base (irregular, so not purely periodic)."""
    pil = make_texture(rng, width, height, "metal")
    draw = ImageDraw.Draw(pil)
    key = tuple(int(c) for c in rng.integers(0, 70, 3))
    ink = tuple(int(c) for c in rng.integers(170, 256, 3))
    rows = int(rng.integers(5, 7))
    y0, y1 = 0.08 * height, 0.62 * height
    row_h = (y1 - y0) / rows
    font = ImageFont.load_default(size=max(6, int(row_h * 0.45)))
    for r in range(rows):
        x = 0.05 * width
        while x < 0.95 * width:
            kw = row_h * rng.choice([0.9, 1.0, 1.0, 1.0, 1.5, 2.0])
            kw = min(kw, 0.95 * width - x)
            if kw < 4:
                break
            top = y0 + r * row_h
            draw.rectangle([x + 1, top + 1, x + kw - 2, top + row_h - 2], fill=key)
            draw.text((x + 3, top + 2), str(rng.choice(list(_LETTERS))), fill=ink, font=font)
            x += kw
    # touchpad
    draw.rectangle([0.35 * width, 0.7 * height, 0.65 * width, 0.95 * height], outline=key, width=2)
    return pil


# ---------------------------------------------------------------- UV mapping


def _unmerged(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """A copy where every face has its own three vertices (so UVs can differ per face)."""
    vertices = mesh.vertices[mesh.faces].reshape(-1, 3)
    faces = np.arange(len(vertices)).reshape(-1, 3)
    return trimesh.Trimesh(vertices, faces, process=False)


def box_uv(mesh: trimesh.Trimesh, margin: float = 0.03) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Dominant-axis projection into a 3x2 atlas. Each face is projected along the axis its
    normal points most along; the six directions +x,-x,+y,-y,+z,-z use six distinct tiles
    (column = axis, row = sign), so texture is never repeated on opposite sides.
    Returns (unmerged mesh, uv (V, 2) in [0, 1]). Use an image of aspect 3:2 (width:height)
    to keep texels square."""
    out = _unmerged(mesh)
    normals = mesh.face_normals
    axis = np.argmax(np.abs(normals), axis=1)
    negative = normals[np.arange(len(normals)), axis] < 0
    lo, hi = mesh.bounds
    size = np.maximum(hi - lo, 1e-9)
    uv = np.zeros((len(out.vertices), 2))
    pts = out.vertices.reshape(-1, 3, 3)
    for a in range(3):
        b, c = [k for k in range(3) if k != a]
        for neg in (False, True):
            sel = (axis == a) & (negative == neg)
            if not sel.any():
                continue
            p = pts[sel]
            s = (p[..., b] - lo[b]) / size[b]
            t = (p[..., c] - lo[c]) / size[c]
            s = margin + (1 - 2 * margin) * s
            t = margin + (1 - 2 * margin) * t
            col, row = a, int(neg)
            tile_uv = np.stack([(col + s) / 3, (row + t) / 2], axis=-1)
            uv.reshape(-1, 3, 2)[sel] = tile_uv
    return out, np.clip(uv, 0, 1)


def cylinder_uv(mesh: trimesh.Trimesh, cap_fraction: float = 0.25, margin: float = 0.02) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Cylindrical unwrapping around the z axis through the mesh's bounding-box centre: side
    faces take u = angle, v = height in the lower (1 - cap_fraction) of the image; faces that
    face up or down (|n_z| > 0.7) get a planar xy projection into the left (top caps) or
    right (bottom caps) half of the upper strip. Faces straddling the angle seam are kept
    continuous by squeezing u into [0, 1]. Returns (unmerged mesh, uv (V, 2) in [0, 1])."""
    out = _unmerged(mesh)
    lo, hi = mesh.bounds
    centre = (lo + hi) / 2
    pts = out.vertices.reshape(-1, 3, 3) - centre
    normals = mesh.face_normals
    cap = np.abs(normals[:, 2]) > 0.7
    uv = np.zeros((len(normals), 3, 2))
    # side
    u = (np.arctan2(pts[..., 1], pts[..., 0]) / (2 * np.pi)) % 1.0
    span = u.max(axis=1) - u.min(axis=1)
    wrap = span > 0.5
    u[wrap] = np.where(u[wrap] < 0.5, u[wrap] + 1, u[wrap])
    u = u / max(1.0, float(u.max()))
    height = max(hi[2] - lo[2], 1e-9)
    v = (pts[..., 2] + height / 2) / height
    side_uv = np.stack([u, margin + (1 - cap_fraction - 2 * margin) * v], axis=-1)
    uv[~cap] = side_uv[~cap]
    # caps
    radius = max(np.max(np.abs(pts[..., :2])), 1e-9)
    s = 0.5 + 0.5 * pts[..., 0] / radius
    t = 0.5 + 0.5 * pts[..., 1] / radius
    upward = normals[:, 2] > 0
    col = np.where(upward, 0.0, 0.5)[:, None]
    cap_uv = np.stack(
        [col + margin + (0.5 - 2 * margin) * s, 1 - cap_fraction + margin + (cap_fraction - 2 * margin) * t], axis=-1
    )
    uv[cap] = cap_uv[cap]
    return out, np.clip(uv.reshape(-1, 2), 0, 1)


def textured(mesh: trimesh.Trimesh, image: Image.Image, mapping: str = "box") -> trimesh.Trimesh:
    """`mesh` with UVs from `mapping` ("box" or "cylinder") and `image` as its texture."""
    if mapping == "box":
        out, uv = box_uv(mesh)
    elif mapping == "cylinder":
        out, uv = cylinder_uv(mesh)
    else:
        raise ValueError(f"unknown UV mapping {mapping!r}")
    material = trimesh.visual.material.SimpleMaterial(image=image, diffuse=[255, 255, 255, 255])
    out.visual = trimesh.visual.TextureVisuals(uv=uv, image=image, material=material)
    return out


def atlas_tile(width: int, height: int, axis: int, negative: bool, margin: float = 0.03) -> tuple[int, int, int, int]:
    """Pixel box (left, top, right, bottom) of the `box_uv` atlas tile of the face direction
    (axis 0/1/2 = x/y/z, negative = facing -axis) in a width x height image. Inside the tile,
    image right runs along the first other axis and image up along the second (for +x: right
    = +y, up = +z, i.e. the face seen from outside, unmirrored)."""
    row = int(negative)
    u0, u1 = (axis + margin) / 3, (axis + 1 - margin) / 3
    v0, v1 = (row + margin) / 2, (row + 1 - margin) / 2
    return round(u0 * width), round((1 - v1) * height), round(u1 * width), round((1 - v0) * height)


def paste_in_tile(image: Image.Image, picture: Image.Image, axis: int, negative: bool, inset: float = 0.0) -> Image.Image:
    """Paste `picture` (resized) into the atlas tile of one face direction, leaving an
    `inset` fraction of the tile free on each side. Modifies and returns `image`."""
    left, top, right, bottom = atlas_tile(image.width, image.height, axis, negative)
    dx, dy = round(inset * (right - left)), round(inset * (bottom - top))
    box = (left + dx, top + dy, right - dx, bottom - dy)
    image.paste(picture.resize((box[2] - box[0], box[3] - box[1]), Image.LANCZOS), box[:2])
    return image
