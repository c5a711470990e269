"""Rendering against closed-form geometry: a textured box (through shapes.normalize_parts), its
depth seen frontally, its silhouette to the pixel, and NOCS from an analytic ray-box hit."""
import numpy as np
import PIL.Image
import pytest
import trimesh

from lfm3d import geometry as g
from lfm3d import render as R
from lfm3d import shapes

BOX = (0.3, 0.2, 0.1)  # longest side 0.3 m: normalize_parts keeps it, centred at the origin


def textured_box(extents=BOX, seed: int = 0, category: str = "box", instance: int = 0) -> shapes.ObjectMesh:
    """A box with a random checker texture, every face UV-mapped, normalized as the paper."""
    m = trimesh.creation.box(extents=extents)
    vertices = m.vertices[m.faces.reshape(-1)]
    normals = np.repeat(m.face_normals, 3, axis=0)
    axis = np.abs(normals).argmax(1)
    uv = np.empty((len(vertices), 2))
    for a in range(3):
        others = [i for i in range(3) if i != a]
        uv[axis == a] = vertices[axis == a][:, others] / max(extents) + 0.5
    mesh = trimesh.Trimesh(vertices, np.arange(len(vertices)).reshape(-1, 3), process=False)
    rng = np.random.default_rng(seed)
    cells = rng.integers(0, 256, size=(16, 16, 3), dtype=np.uint8)
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, image=PIL.Image.fromarray(np.kron(cells, np.ones((8, 8, 1), np.uint8))))
    parts, world_from_nocs = shapes.normalize_parts([mesh])
    return shapes.ObjectMesh(parts, world_from_nocs, category, instance, f"{category}-{instance}")


def ray_box_hits(K, cam_from_world, uv, half=np.array(BOX) / 2):
    """First intersection (N,3) of pixel rays with the axis-aligned box [-half, half] (slab
    method), NaN where a ray misses: independent of the renderer."""
    origin = g.camera_center(cam_from_world)
    dirs = g.unproject(K, cam_from_world, uv, np.ones(len(uv))) - origin
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - origin) / dirs, (half - origin) / dirs
    t_near = np.minimum(t1, t2).max(1)
    t_far = np.maximum(t1, t2).min(1)
    hit = (t_near <= t_far) & (t_near > 0)
    X = origin + t_near[:, None] * dirs
    X[~hit] = np.nan
    return X


@pytest.fixture(scope="module")
def renderer():
    with R.Renderer() as r:
        yield r


@pytest.fixture(scope="module")
def box():
    return textured_box()


def frontal_camera(f=199.0, cx=60.5, cy=40.5, distance=0.65, width=128, height=96):
    # looks along -x at the +x face (x = 0.15): face at depth distance - 0.15; image right = +y
    return R.Camera(g.intrinsics(f, f, cx, cy), g.look_at([distance, 0, 0], [0, 0, 0], [0, 0, 1]), width, height)


def test_frontal_box_face_depth_silhouette_and_nocs_are_analytic(renderer, box):
    cam = frontal_camera()
    view = renderer.render(box, cam)
    z = 0.5
    # face |y| <= 0.1, |z| <= 0.05 projects to u in cx +- 199*0.1/0.5 = [20.7, 100.3] and
    # v in cy +- 199*0.05/0.5 = [20.6, 60.4]: pixel centres 21..100 x 21..60. The fractional
    # edges (.7 and .3) would move by one pixel if the half-pixel convention were wrong.
    expected = np.zeros((96, 128), bool)
    expected[21:61, 21:101] = True
    assert view.rgb.shape == (96, 128, 3) and view.rgb.dtype == np.uint8
    assert np.array_equal(view.mask, expected)
    assert np.array_equal(view.mask, view.depth > 0)
    assert np.allclose(view.depth[expected], z, atol=1e-5) and np.all(view.depth[~expected] == 0)
    v, u = np.nonzero(expected)
    Y, Z = (u - 60.5) * z / 199.0, -(v - 40.5) * z / 199.0
    nocs = np.stack([np.ones_like(Y), Y / 0.3 + 0.5, Z / 0.3 + 0.5], axis=1)
    assert np.allclose(view.nocs[v, u], nocs, atol=1e-5)
    assert view.nocs.dtype == np.float32 and np.isnan(view.nocs[~expected]).all()


def test_nocs_and_depth_match_independent_ray_box_intersection(renderer, box):
    rng = np.random.default_rng(3)
    centre, radius = R.bounding_sphere(box)
    for _ in range(5):
        cam = R.sample_camera(rng, 160, radius, centre)
        view = renderer.render(box, cam, light=R.random_light(rng))
        uv = g.pixel_grid(cam.height, cam.width).reshape(-1, 2)
        X = ray_box_hits(cam.K, cam.cam_from_world, uv).reshape(cam.height, cam.width, 3)
        hit = np.isfinite(X[..., 0])
        # the silhouette agrees except on pixels whose centre ray grazes an edge
        assert (hit != view.mask).mean() < 0.01
        # interior pixels: both agree and all 8 neighbours too (away from edges)
        both = hit & view.mask
        interior = both.copy()
        for dv in (-1, 0, 1):
            for du in (-1, 0, 1):
                interior[1:-1, 1:-1] &= both[1 + dv:cam.height - 1 + dv, 1 + du:cam.width - 1 + du]
        interior[[0, -1]] = interior[:, [0, -1]] = False
        z_true = g.transform(cam.cam_from_world, X[interior])[:, 2]
        rel = np.abs(view.depth[interior] - z_true) / z_true
        assert interior.sum() > 100 and np.percentile(rel, 99) < 1e-3
        nocs_true = g.transform(box.nocs_from_world, X[interior])
        err = np.abs(view.nocs[interior] - nocs_true)
        assert np.median(err) < 1e-4 and np.percentile(err, 99) < 3e-3


def test_renderer_reuse_across_sizes_and_objects_is_exact(box):
    small = frontal_camera(width=64, height=200, cx=30.2, cy=99.6)
    wide = frontal_camera()
    other = textured_box(extents=(0.2, 0.3, 0.15), seed=1)
    with R.Renderer() as r:
        first = r.render(box, wide)
        r.render(box, small)
        r.render(other, small)
        r.render(other, R.Camera(wide.K, wide.cam_from_world, 640, 480))
        again = r.render(box, wide)
    with R.Renderer() as fresh:
        ref_small = fresh.render(box, small)
    with R.Renderer() as r:  # the small view inside a larger framebuffer equals its own render
        r.render(box, wide)
        in_larger = r.render(box, small)
    for a, b in [(first, again), (ref_small, in_larger)]:
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth) and np.array_equal(a.mask, b.mask)


def test_background_is_composited_outside_the_mask_and_mask_unchanged(renderer, box):
    cam = frontal_camera()
    rng = np.random.default_rng(0)
    photo = rng.integers(0, 256, size=(300, 400, 3), dtype=np.uint8)
    bg = R.random_background(rng, cam.width, cam.height, [photo], photo_prob=1.0)
    plain = renderer.render(box, cam)
    lit = renderer.render(box, cam, background=bg, light=R.Light(direction=(0.3, 0.3, 1.0), intensity=1.0, ambient=0.1))
    coloured = renderer.render(box, cam, background=(10, 200, 30))
    assert np.array_equal(plain.mask, lit.mask) and np.array_equal(plain.depth, lit.depth)
    off = ~plain.mask  # single-sample rendering: the background shows exactly off the mask
    assert np.array_equal(lit.rgb[off], bg[off]) and np.all(coloured.rgb[off] == [10, 200, 30])
    assert np.array_equal(coloured.rgb[plain.mask], plain.rgb[plain.mask])
    assert not np.array_equal(plain.rgb[plain.mask], lit.rgb[lit.mask])  # light changes shading


def test_sample_camera_ranges_and_object_in_view():
    rng = np.random.default_rng(1)
    dist = R.CameraDistribution(elevation_deg=(0.0, 60.0))
    centre, radius = np.array([0.01, -0.02, 0.03]), 0.2
    for _ in range(200):
        cam = R.sample_camera(rng, 256, radius, centre, dist)
        assert max(cam.width, cam.height) == 256
        assert dist.aspect[0] - 0.01 <= cam.width / cam.height <= dist.aspect[1] + 0.01
        eye = g.camera_center(cam.cam_from_world)
        d = np.linalg.norm(eye - centre)
        assert dist.distance[0] <= d <= dist.distance[1]
        assert 0.0 - 1e-9 <= R.elevation_deg(eye - centre) <= 60.0 + 1e-9
        uv, z = g.project(cam.K, cam.cam_from_world, centre[None])
        assert np.allclose(uv[0], cam.K[:2, 2])  # the optical axis passes through the centre
        shift = np.abs(cam.K[:2, 2] - [(cam.width - 1) / 2, (cam.height - 1) / 2]) / [cam.width, cam.height]
        assert np.all(shift <= dist.principal_shift + 1e-9)
        # the bounding sphere's image radius is fill/2 of the shorter side
        r_img = cam.K[0, 0] * radius / np.sqrt(d * d - radius * radius)
        fill = 2 * r_img / min(cam.width, cam.height)
        assert dist.fill[0] - 1e-9 <= fill <= dist.fill[1] + 1e-9
        up_img = g.project(cam.K, cam.cam_from_world, (centre + [0, 0, 0.01])[None])[0][0] - uv[0]
        roll = np.degrees(np.arctan2(up_img[0], -up_img[1]))  # 0 when world up is image up
        if R.elevation_deg(eye - centre) < 50:
            assert abs(roll) <= dist.roll_deg + 1.0


def test_random_direction_is_uniform_on_the_sphere():
    rng = np.random.default_rng(0)
    d = np.array([R.random_direction(rng) for _ in range(4000)])
    assert np.allclose(np.linalg.norm(d, axis=1), 1)
    # uniform on the sphere: z uniform in [-1, 1] (Archimedes), mean direction ~ 0
    assert abs(d[:, 2].mean()) < 0.05 and abs((d[:, 2] > 0.5).mean() - 0.25) < 0.03
    assert np.linalg.norm(d.mean(0)) < 0.05


def test_closing_or_dropping_one_renderer_keeps_the_others_working(box):
    import gc

    cam = frontal_camera()
    keep = R.Renderer()
    reference = keep.render(box, cam)
    with R.Renderer() as other:
        other.render(box, cam)
    dropped = R.Renderer()
    dropped.render(box, cam)
    del dropped
    gc.collect()
    assert np.array_equal(keep.render(box, cam).rgb, reference.rgb)
    keep.close()
    keep.close()  # idempotent
    with R.Renderer() as fresh:  # and a new one starts after all were closed
        assert np.array_equal(fresh.render(box, cam).depth, reference.depth)


def test_coplanar_parts_are_drawn_in_part_order(renderer):
    """Two parts with the same geometry (coplanar faces everywhere) in different plain colours:
    the first part listed wins every pixel, whichever order the parts come in (pyrender's own
    node order is a set's, which changed between processes)."""
    def plain_box(colour):
        m = trimesh.creation.box(extents=BOX)
        image = PIL.Image.fromarray(np.full((2, 2, 3), colour, np.uint8))
        m.visual = trimesh.visual.TextureVisuals(uv=np.full((len(m.vertices), 2), 0.5), image=image)
        return m

    red, blue = plain_box((255, 0, 0)), plain_box((0, 0, 255))
    for first, parts in (("red", [red, blue]), ("blue", [blue, red])):
        normalized, world_from_nocs = shapes.normalize_parts(parts)
        view = renderer.render(shapes.ObjectMesh(normalized, world_from_nocs, "box", 0, first), frontal_camera())
        colours = view.rgb[view.mask]
        assert view.mask.sum() > 1000
        red_wins = colours[:, 0].astype(int) > colours[:, 2].astype(int) + 100
        assert (red_wins if first == "red" else ~red_wins).all(), first


RENDER_BOOKS = """
import hashlib, numpy as np
from lfm3d import data
obj = [data.cached_object("book", i) for i in range(3)]
pairs = [data.sample_pair(o, np.random.default_rng(i), image_size=96) for i, o in enumerate(obj)]
views = data.gallery_views(["book"], [0, 1, 2], image_size=96)["book"]
arrays = [p[k] for p in pairs for k in ("rgb0", "rgb1", "depth0", "depth1")] + views
print(hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes() for a in arrays)).hexdigest())
"""


def test_book_renders_are_byte_identical_in_two_processes():
    """The book category (paperbacks have coplanar cover and page faces) renders the same bytes
    in two separate processes: `data.sample_pair` and `data.gallery_views` of three instances."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, PYOPENGL_PLATFORM="egl")
    digests = [subprocess.run([sys.executable, "-c", RENDER_BOOKS], capture_output=True, text=True, check=True,
                              env=env).stdout.split()[-1] for _ in range(2)]
    assert digests[0] == digests[1]
