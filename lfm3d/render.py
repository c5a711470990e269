"""Offscreen rendering of an `ObjectMesh`: colour, metric depth, exact mask and float NOCS.

Cameras are OpenCV (see `lfm3d.geometry`): x right, y down, z forward, `cam_from_world` (4,4),
`K` (3,3) with the top-left pixel's centre at (0,0). pyrender's camera is OpenGL, two changes:

- pose: an OpenGL camera looks down -z with y up, and pyrender wants its node pose
  `world_from_glcam = inv(cam_from_world) @ GL_FROM_CV` (GL_FROM_CV = diag(1,-1,-1,1) flips y, z);
- intrinsics: pyrender's `IntrinsicsCamera` maps pixel (u, v) to NDC (2u/W - 1, 1 - 2v/H), i.e.
  it measures pixels from the image's top-left *corner*; OpenCV measures from the top-left
  pixel's *centre*, so pyrender gets cx + 0.5 and cy + 0.5.

Rendering is single-sample (`Renderer._single_sample_framebuffer`), so colour, depth, mask and
NOCS all describe the pixel centre. Depth is pyrender's float32 depth buffer (linear z in
metres, 0 where no object); the mask is `depth > 0`; NOCS is computed per pixel in float64 from
that depth (unproject, then `obj.nocs_from_world`), exact up to the depth buffer's precision
(far below a pixel) and cheaper than a second render pass. Colour is rendered over a
transparent background and composited with the requested background (plain colour or an
image) through its alpha, which equals the mask.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

import lfm3d  # noqa: F401  (selects EGL before OpenGL is imported)
from lfm3d import geometry
from lfm3d.shapes import ObjectMesh


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera. K (3,3) float64, cam_from_world (4,4) float64 OpenCV, image size in px."""

    K: np.ndarray
    cam_from_world: np.ndarray
    width: int
    height: int


@dataclass(eq=False)
class View:
    """One rendered view. rgb (H,W,3) uint8; depth (H,W) float32 metres, 0 off the object;
    mask (H,W) bool; nocs (H,W,3) float32 in [0,1], NaN outside the mask; K (3,3);
    cam_from_world (4,4) OpenCV."""

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    nocs: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray

    @property
    def camera(self) -> Camera:
        return Camera(self.K, self.cam_from_world, self.depth.shape[1], self.depth.shape[0])


@dataclass(frozen=True)
class Light:
    """A directional light plus ambient light. direction (3,): where the light travels, in the
    OpenCV *camera* frame ((0,0,1) = a headlight); intensity in pyrender units; ambient: grey
    level of the ambient light; color (3,) in [0,1]."""

    direction: tuple[float, float, float] = (0.0, 0.3, 1.0)
    intensity: float = 3.0
    ambient: float = 0.3
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class CameraDistribution:
    """How `sample_camera` draws cameras (the paper: random pose, distance, focal length, image
    size and aspect ratio, crop; object extent kept about constant)."""

    distance: tuple[float, float] = (0.5, 1.2)      # metres from the object centre
    # bounding-sphere diameter / shorter side. Above 1 an elongated object may lose its tips at
    # the border; at (0.6, 0.9) a shoe covered 8% of the image and 90-120 deg pairs had a median
    # of 7 ground-truth ALIKED matches, too few for a relative pose (14 at (1.0, 1.4)).
    fill: tuple[float, float] = (1.0, 1.4)
    aspect: tuple[float, float] = (0.75, 4 / 3)     # width / height (log-uniform)
    principal_shift: float = 0.08                   # max principal-point offset / image side
    roll_deg: float = 25.0                          # in-plane roll, uniform in +-roll_deg
    elevation_deg: tuple[float, float] = (-90.0, 90.0)  # camera elevation band (up = +z)


def image_size_for_aspect(image_size: int, aspect: float) -> tuple[int, int]:
    """(width, height) with the longer side `image_size` and width/height ~ `aspect`."""
    if aspect >= 1:
        return image_size, max(1, int(round(image_size / aspect)))
    return max(1, int(round(image_size * aspect))), image_size


def random_direction(rng: np.random.Generator, elevation_deg: tuple[float, float] = (-90.0, 90.0)) -> np.ndarray:
    """A unit vector (3,) uniform on the part of the sphere whose elevation (angle above the
    xy-plane, degrees) lies in `elevation_deg`; the full band gives the uniform sphere."""
    lo, hi = np.sin(np.radians(elevation_deg))
    z = rng.uniform(lo, hi)
    phi = rng.uniform(0.0, 2 * np.pi)
    r = np.sqrt(max(0.0, 1.0 - z * z))
    return np.array([r * np.cos(phi), r * np.sin(phi), z])


def elevation_deg(direction: np.ndarray) -> float:
    d = np.asarray(direction, dtype=np.float64)
    return float(np.degrees(np.arcsin(np.clip(d[2] / np.linalg.norm(d), -1.0, 1.0))))


def sample_camera(rng: np.random.Generator, image_size: int, radius: float,
                  centre: np.ndarray = np.zeros(3), dist: CameraDistribution = CameraDistribution(),
                  direction: np.ndarray | None = None, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> Camera:
    """A random camera looking at `centre` of an object with bounding-sphere `radius` (metres).

    direction (3,): unit vector from the centre to the camera (random in `dist.elevation_deg`
    when None). The focal length is chosen so the bounding sphere spans `fill` of the shorter
    image side at the drawn distance (the object stays about centred and of similar size); the principal point is
    moved off centre (a crop) and the camera rolled about its optical axis. The optical axis
    passes through `centre`, so the angle between two cameras' optical axes is the angle
    between their directions."""
    if direction is None:
        direction = random_direction(rng, dist.elevation_deg)
    direction = np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    d = rng.uniform(*dist.distance)
    if d <= radius * 1.05:
        raise ValueError(f"camera distance {d:.3f} m is inside the object's bounding sphere (r={radius:.3f})")
    aspect = float(np.exp(rng.uniform(*np.log(dist.aspect))))
    width, height = image_size_for_aspect(image_size, aspect)
    fill = rng.uniform(*dist.fill)
    # half-size of the projected sphere is f * r / sqrt(d^2 - r^2); make it fill/2 of the short side
    f = 0.5 * fill * min(width, height) * np.sqrt(d * d - radius * radius) / radius
    shift = rng.uniform(-dist.principal_shift, dist.principal_shift, size=2) * np.array([width, height])
    cx, cy = (width - 1) / 2 + shift[0], (height - 1) / 2 + shift[1]
    roll = rng.uniform(-dist.roll_deg, dist.roll_deg)
    centre = np.asarray(centre, dtype=np.float64)
    T = geometry.look_at(centre + d * direction, centre, up, roll_deg=roll)
    return Camera(geometry.intrinsics(f, f, cx, cy), T, width, height)


def bounding_sphere(obj: ObjectMesh) -> tuple[np.ndarray, float]:
    """Centre (3,) and radius of the sphere around the object's bounding box."""
    lo = np.min([p.bounds[0] for p in obj.parts], axis=0)
    hi = np.max([p.bounds[1] for p in obj.parts], axis=0)
    return (lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2)


def random_light(rng: np.random.Generator) -> Light:
    """Random key-light direction (within about 60 deg of the viewing direction, from above
    more often than not), intensity, ambient level and a slight colour tint."""
    tilt = np.radians(rng.uniform(0.0, 60.0))
    phi = rng.uniform(0.0, 2 * np.pi)
    direction = (np.sin(tilt) * np.cos(phi), np.sin(tilt) * np.sin(phi) + 0.2, np.cos(tilt))
    tint = tuple(float(c) for c in rng.uniform(0.85, 1.0, size=3))
    return Light(direction=tuple(float(c) for c in direction), intensity=float(rng.uniform(1.5, 5.0)),
                 ambient=float(rng.uniform(0.1, 0.6)), color=tint)


def random_background(rng: np.random.Generator, width: int, height: int,
                      photos: list[np.ndarray] | None = None, photo_prob: float = 0.5) -> np.ndarray:
    """A background (height, width, 3) uint8: a random crop of a random photo/texture (with
    probability `photo_prob` when photos are given) or a plain random colour."""
    if photos and rng.uniform() < photo_prob:
        photo = photos[int(rng.integers(len(photos)))]
        ph, pw = photo.shape[:2]
        scale = rng.uniform(0.4, 1.0)  # crop a fraction of the photo with the view's aspect
        cw = min(pw, max(8, int(scale * min(pw, ph * width / height))))
        ch = min(ph, max(8, int(round(cw * height / width))))
        x0 = int(rng.integers(0, pw - cw + 1))
        y0 = int(rng.integers(0, ph - ch + 1))
        crop = photo[y0:y0 + ch, x0:x0 + cw]
        if crop.ndim == 2:
            crop = np.repeat(crop[..., None], 3, axis=2)
        return cv2.resize(np.ascontiguousarray(crop[..., :3]), (width, height), interpolation=cv2.INTER_AREA)
    colour = rng.integers(0, 256, size=3, dtype=np.uint8)
    return np.broadcast_to(colour, (height, width, 3)).copy()


_OPEN = 0  # open Renderers in this process (their EGL contexts share one display)


def _gl_pose_from_cv(cam_from_world: np.ndarray) -> np.ndarray:
    """world_from_glcam (4,4) for pyrender from an OpenCV cam_from_world."""
    return geometry.invert(cam_from_world) @ geometry.GL_FROM_CV


def _pyrender_mesh(pyrender, parts):
    """One pyrender mesh of trimesh parts, a primitive each in the parts' order. One mesh, not
    a node per part: pyrender draws its mesh nodes in the order of a set (memory addresses),
    and parts with coplanar faces (a paperback's pages and covers) would then show whichever
    came first, a different image in each process; primitives are drawn in list order.
    pyrender's PBR materials default to fully metallic, which renders dark without an
    environment map: parts whose material does not say otherwise (plain / textured trimesh
    materials) are made dielectric."""
    mesh = pyrender.Mesh.from_trimesh(list(parts), smooth=False)
    for part, primitive in zip(parts, mesh.primitives, strict=True):
        material = getattr(part.visual, "material", None)
        if not (isinstance(material, trimesh.visual.material.PBRMaterial) and material.metallicFactor is not None):
            primitive.material.metallicFactor = 0.0
    return mesh


class Renderer:
    """A reusable offscreen renderer (pyrender on EGL). Keeps one OpenGL context and scene; the
    object's meshes are uploaded once and reused while the same object is rendered; the
    framebuffer is reallocated only when a view does not fit in it (see `_set_size`). Use it
    as a context manager or call `close()`.

        with Renderer() as r:
            view = r.render(obj, camera, background=(255, 255, 255), light=Light())
    """

    def __init__(self):
        import pyrender  # local: it opens the OpenGL platform (EGL) on import; only a renderer needs it

        self._pyrender = pyrender
        self._offscreen = None
        self._scene = pyrender.Scene(bg_color=np.zeros(4), ambient_light=np.zeros(3))
        self._camera = pyrender.IntrinsicsCamera(fx=1.0, fy=1.0, cx=0.0, cy=0.0, znear=0.01, zfar=10.0)
        self._camera_node = self._scene.add(self._camera, pose=np.eye(4))
        self._light = pyrender.DirectionalLight(color=np.ones(3), intensity=3.0)
        self._light_node = self._scene.add(self._light, pose=np.eye(4))
        self._object: ObjectMesh | None = None
        self._mesh_nodes: list = []
        self._framebuffer_key = None
        global _OPEN
        _OPEN += 1
        self._sphere = (np.zeros(3), 1.0)

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # a renderer dropped without close() must not take the others' display down
        try:
            self.close()
        except Exception:
            pass

    def close(self) -> None:
        """Free the OpenGL context. pyrender's `delete` also terminates the EGL display, which
        every context of the process shares, so while other Renderers are open only this
        renderer's resources and context are freed."""
        global _OPEN
        if self._scene is None:
            return
        _OPEN -= 1
        self._scene = None
        if self._offscreen is None:
            return
        platform = self._offscreen._platform
        if _OPEN > 0 and hasattr(platform, "_egl_context"):
            from OpenGL.EGL import eglDestroyContext

            platform.make_current()
            self._offscreen._renderer.delete()
            platform.make_uncurrent()
            eglDestroyContext(platform._egl_display, platform._egl_context)
            platform._egl_context = platform._egl_display = None  # so its __del__ terminates nothing
        else:
            self._offscreen.delete()
        self._offscreen = None

    def _single_sample_framebuffer(self) -> bool:
        """pyrender renders into a framebuffer with 4x multisampling (hard-coded) and resolves
        it for reading; a multisampled depth buffer resolves to one off-centre sample, so depth
        (and NOCS, mask) would be taken up to 0.4 px away from the pixel centres. Re-allocate
        its multisampled buffers with a single sample: every value is then the pixel centre's
        (colour is not anti-aliased, and exactly covers the mask) and the resolve is a copy.
        Returns True when it did (a new framebuffer appeared)."""
        from OpenGL import GL  # local, like pyrender

        r = self._offscreen._renderer
        key = (r._main_cb_ms, r._main_db_ms, r._main_fb_dims)
        if key == self._framebuffer_key:
            return False
        width, height = r._main_fb_dims
        self._offscreen._platform.make_current()
        for buffer, fmt in ((r._main_cb_ms, GL.GL_RGBA), (r._main_db_ms, GL.GL_DEPTH_COMPONENT24)):
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, buffer)
            GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, 0, fmt, width, height)
        self._offscreen._platform.make_uncurrent()
        self._framebuffer_key = key
        return True

    def _set_object(self, obj: ObjectMesh) -> None:
        if obj is self._object:
            return
        for node in self._mesh_nodes:
            self._scene.remove_node(node)
        self._mesh_nodes = [self._scene.add(_pyrender_mesh(self._pyrender, obj.parts))]
        self._object = obj
        self._sphere = bounding_sphere(obj)

    def _set_size(self, width: int, height: int) -> None:
        """Make the framebuffer at least width x height. Views are rendered into its top-left
        corner (the projection is set up for the whole framebuffer, so a view's pixels keep
        their coordinates), hence a stream of random aspect ratios with the same longer side
        reuses one framebuffer; it shrinks when it is more than 4x the needed area."""
        if self._offscreen is None:
            self._offscreen = self._pyrender.OffscreenRenderer(width, height)
            return
        fb_w, fb_h = self._offscreen.viewport_width, self._offscreen.viewport_height
        if fb_w * fb_h > 4 * width * height:
            fb_w, fb_h = width, height
        fb_w, fb_h = max(fb_w, width), max(fb_h, height)
        if (fb_w, fb_h) != (self._offscreen.viewport_width, self._offscreen.viewport_height):
            self._offscreen.viewport_width, self._offscreen.viewport_height = fb_w, fb_h

    def render(self, obj: ObjectMesh, camera: Camera, background=None, light: Light | None = None) -> View:
        """Render `obj` seen by `camera`.

        background: None (black), an RGB colour (3,) in 0..255, or an image (H',W',3) uint8
        (resized to the view when its size differs). light: None for the default `Light()`."""
        light = light or Light()
        W, H = int(camera.width), int(camera.height)
        self._set_object(obj)
        self._set_size(W, H)

        K, T = np.asarray(camera.K, dtype=np.float64), np.asarray(camera.cam_from_world, dtype=np.float64)
        centre, radius = self._sphere
        z_centre = geometry.transform(T, centre[None])[0, 2]
        self._camera.fx, self._camera.fy = K[0, 0], K[1, 1]
        self._camera.cx, self._camera.cy = K[0, 2] + 0.5, K[1, 2] + 0.5  # pixel centres -> corners
        self._camera.znear = max(1e-3, z_centre - 1.05 * radius)
        self._camera.zfar = max(self._camera.znear + 1e-3, z_centre + 1.05 * radius)
        self._scene.set_pose(self._camera_node, _gl_pose_from_cv(T))

        # Directional light: travels along -z of its node; build a frame whose -z is `direction`.
        d_world = T[:3, :3].T @ np.asarray(light.direction, dtype=np.float64)
        light_cv = geometry.look_at(np.zeros(3), d_world, np.array([0.0, 0.0, 1.0]))
        self._scene.set_pose(self._light_node, _gl_pose_from_cv(light_cv))
        self._light.intensity = light.intensity
        self._light.color = np.asarray(light.color, dtype=np.float64)
        self._scene.ambient_light = np.full(3, light.ambient)

        flags = self._pyrender.RenderFlags.RGBA | self._pyrender.RenderFlags.SKIP_CULL_FACES
        rgba, depth = self._offscreen.render(self._scene, flags=flags)
        if self._single_sample_framebuffer():  # a new framebuffer: render again into it
            rgba, depth = self._offscreen.render(self._scene, flags=flags)
        rgba = rgba[:H, :W]
        depth = np.ascontiguousarray(depth[:H, :W], dtype=np.float32)
        mask = depth > 0
        rgb = _composite(rgba, background, W, H)
        return View(rgb=rgb, depth=depth, mask=mask, nocs=nocs_from_depth(obj, K, T, depth),
                    K=K.copy(), cam_from_world=T.copy())


def nocs_from_depth(obj: ObjectMesh, K: np.ndarray, cam_from_world: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """NOCS (H,W,3) float32 in [0,1] of each pixel's surface point, NaN where depth is 0."""
    nocs = np.full(depth.shape + (3,), np.nan, dtype=np.float32)
    v, u = np.nonzero(depth > 0)
    if len(u):
        X = geometry.unproject(K, cam_from_world, np.stack([u, v], axis=1).astype(np.float64),
                               depth[v, u].astype(np.float64))
        nocs[v, u] = np.clip(geometry.transform(obj.nocs_from_world, X), 0.0, 1.0)
    return nocs


def _composite(rgba: np.ndarray, background, width: int, height: int) -> np.ndarray:
    """rgb (H,W,3) uint8: the rendered colour where it covers the pixel (alpha > 0; rendering
    is single-sample, so coverage is the mask), the background elsewhere."""
    if background is None:
        return np.array(rgba[..., :3])
    bg = np.asarray(background, dtype=np.uint8)
    if bg.ndim == 1:
        bg = bg[:3]
    elif bg.shape[:2] != (height, width):
        bg = cv2.resize(np.ascontiguousarray(bg[..., :3]), (width, height), interpolation=cv2.INTER_AREA)
    else:
        bg = bg[..., :3]
    return np.where(rgba[..., 3:4] == 0, bg, rgba[..., :3])
