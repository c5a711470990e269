"""Procedural object categories, textures and the GSO-layout mesh loader."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy.spatial import ConvexHull, Delaunay

from lfm3d.shapes import (CATEGORIES, EXTENT, SEEN_CATEGORIES, UNSEEN_CATEGORIES, load_gso_model, load_mesh_folder,
                          make_object)
from lfm3d.textures import PHOTO_LICENCES, PHOTO_MAX_SIDE, box_uv, photo_images, stable_seed, textured


def vertices(obj):
    return np.concatenate([p.vertices for p in obj.parts])


@pytest.fixture(scope="module")
def objects():
    """Three instances of every category, built once for the module."""
    return {c: [make_object(c, i) for i in range(3)] for c in CATEGORIES}


def test_category_lists():
    assert SEEN_CATEGORIES == ("shoe", "camera", "mug", "bottle")
    assert UNSEEN_CATEGORIES == ("chair", "book", "cereal_box", "laptop")
    assert set(CATEGORIES) == set(SEEN_CATEGORIES) | set(UNSEEN_CATEGORIES)
    with pytest.raises(ValueError, match="unknown category"):
        make_object("spaceship", 0)


def test_photos_are_the_licensed_colour_images():
    photos = photo_images()
    assert len(photos) == len(PHOTO_LICENCES) >= 8
    assert {"brick.png", "grass.png", "gravel.png"} <= set(PHOTO_LICENCES)
    for p in photos:
        assert p.dtype == np.uint8 and p.ndim == 3 and p.shape[2] == 3
        assert max(p.shape[:2]) <= PHOTO_MAX_SIDE and p.std() > 10
    assert photo_images()[0] is photos[0]  # cached


def test_stable_seed_does_not_depend_on_the_process():
    code = "from lfm3d.textures import stable_seed; print(stable_seed('shoe', 3, 0))"
    root = Path(__file__).resolve().parents[1]
    runs = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=root,
                           env={**os.environ, "PYTHONHASHSEED": str(s), "PYTHONPATH": str(root)}).stdout.strip()
            for s in (1, 2)}
    assert runs == {str(stable_seed("shoe", 3, 0))}
    assert stable_seed("shoe", 3, 0) != stable_seed("shoe", 4, 0) != stable_seed("shoe", 3, 1)


@pytest.mark.parametrize("category", CATEGORIES)
def test_deterministic_and_instances_differ(category, objects):
    a, b = objects[category][1], make_object(category, 1)
    assert len(a.parts) == len(b.parts)
    for p, q in zip(a.parts, b.parts):
        np.testing.assert_array_equal(p.vertices, q.vertices)
        np.testing.assert_array_equal(p.faces, q.faces)
        np.testing.assert_array_equal(p.visual.uv, q.visual.uv)
        assert p.visual.material.image.tobytes() == q.visual.material.image.tobytes()
    for other in (objects[category][2], make_object(category, 1, seed=1)):
        same_shape = len(other.parts) == len(a.parts) and all(
            p.vertices.shape == q.vertices.shape and np.allclose(p.vertices, q.vertices) for p, q in zip(a.parts, other.parts))
        same_texture = a.parts[0].visual.material.image.tobytes() == other.parts[0].visual.material.image.tobytes()
        assert not same_shape and not same_texture


@pytest.mark.parametrize("category", CATEGORIES)
def test_normalized_and_nocs_in_unit_cube(category, objects):
    for obj in objects[category]:
        v = vertices(obj)
        lo, hi = v.min(0), v.max(0)
        np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-9)
        assert np.isclose((hi - lo).max(), EXTENT)
        nocs = (obj.nocs_from_world @ np.column_stack([v, np.ones(len(v))]).T).T[:, :3]
        assert nocs.min() >= -1e-9 and nocs.max() <= 1 + 1e-9
        longest = np.argmax(hi - lo)
        assert np.isclose(nocs[:, longest].min(), 0, atol=1e-9) and np.isclose(nocs[:, longest].max(), 1, atol=1e-9)
        # NOCS is the unit cube of the canonical frame: the world bounding box maps to a box
        # of the same proportions, centred at 0.5
        np.testing.assert_allclose(nocs.max(0) - nocs.min(0), (hi - lo) / EXTENT, atol=1e-9)


@pytest.mark.parametrize("category", CATEGORIES)
def test_parts_are_uv_textured_and_small(category, objects):
    for obj in objects[category]:
        assert sum(len(p.faces) for p in obj.parts) < 20000
        for p in obj.parts:
            assert isinstance(p.visual, trimesh.visual.TextureVisuals)
            uv = p.visual.uv
            assert uv.shape == (len(p.vertices), 2) and uv.min() >= 0 and uv.max() <= 1
            image = np.asarray(p.visual.material.image)
            assert image.dtype == np.uint8 and image.shape[2] == 3 and max(image.shape[:2]) <= 512
            assert image.std() > 5
            assert np.all(np.isfinite(p.vertices)) and np.all(p.area_faces > 0)


def test_box_uv_gives_each_face_direction_its_own_tile():
    cube, uv = box_uv(trimesh.creation.box((1, 2, 3)))
    tiles = np.floor(uv.reshape(-1, 3, 2).mean(1) * [3, 2]).astype(int)
    normals = cube.face_normals
    axis = np.argmax(np.abs(normals), 1)
    negative = normals[np.arange(len(normals)), axis] < 0
    np.testing.assert_array_equal(tiles, np.column_stack([axis, negative]))
    # within a tile, texture coordinates follow the surface linearly: for +z, u ~ x, v ~ y
    top = (axis == 2) & ~negative
    p, t = cube.vertices.reshape(-1, 3, 3)[top].reshape(-1, 3), uv.reshape(-1, 3, 2)[top].reshape(-1, 2)
    assert np.corrcoef(p[:, 0], t[:, 0])[0, 1] > 0.999 and np.corrcoef(p[:, 1], t[:, 1])[0, 1] > 0.999


def _lowest(v, tol=0.01 * EXTENT):
    return v[v[:, 2] < v[:, 2].min() + tol]


@pytest.mark.parametrize("category", CATEGORIES)
def test_stands_on_its_bottom(category, objects):
    """Upright in z: the surface centroid projects inside the support polygon of the lowest
    points (the object would stand still on a table)."""
    for obj in objects[category]:
        mesh = trimesh.util.concatenate(obj.parts)
        centroid = (mesh.triangles_center * mesh.area_faces[:, None]).sum(0) / mesh.area
        support = _lowest(mesh.vertices)[:, :2]
        hull = support[ConvexHull(support).vertices]
        assert Delaunay(hull).find_simplex(centroid[:2]) >= 0, obj.name


def test_canonical_orientations(objects):
    for obj in objects["camera"]:  # lens along +x: the front-most slab is the narrow lens
        v = vertices(obj)
        front = v[v[:, 0] > v[:, 0].max() - 0.02 * EXTENT]
        area = lambda s: np.prod(s[:, 1:].max(0) - s[:, 1:].min(0))
        assert area(front) < 0.7 * area(v), obj.name
    for obj in objects["mug"]:  # handle at +y, body axis through the bottom disc
        v = vertices(obj)
        axis = _lowest(v)[:, :2].mean(0)
        assert v[:, 1].max() - axis[1] > axis[1] - v[:, 1].min() + 0.02 * EXTENT
        assert abs((v[:, 0].max() - axis[0]) - (axis[0] - v[:, 0].min())) < 0.01 * EXTENT
    for obj in objects["bottle"]:  # neck on top: the top is much narrower than the body
        v = vertices(obj)
        z = v[:, 2]
        top, middle = v[z > z.max() - 0.1 * EXTENT], v[np.abs(z - np.median(z)) < 0.05 * EXTENT]
        assert np.ptp(top[:, 0]) < 0.6 * np.ptp(middle[:, 0])
    for obj in objects["shoe"]:  # toe at +x: the front is lower than the collar at the back
        v = vertices(obj)
        assert v[v[:, 0] > 0.25 * EXTENT, 2].max() < v[v[:, 0] < -0.25 * EXTENT, 2].max()
    for category in ("chair", "laptop"):  # back / screen at -x, above the seat / keyboard
        for obj in objects[category]:
            v = vertices(obj)
            assert v[v[:, 2] > v[:, 2].max() - 0.05 * EXTENT, 0].max() < -0.1 * EXTENT
    for obj in objects["book"]:  # lying flat
        extent = np.ptp(vertices(obj), axis=0)
        assert extent[2] < min(extent[:2])
    for obj in objects["cereal_box"]:  # standing, wide face towards +x
        extent = np.ptp(vertices(obj), axis=0)
        assert extent[2] == extent.max() and extent[0] < extent[1]


def write_gso_model(folder, mesh, image, mtl_texture="../materials/textures/texture.png"):
    """A textured mesh in Google Scanned Objects' layout: meshes/model.obj + model.mtl, the
    texture in materials/textures/texture.png (GSO's own .mtl names just "texture.png")."""
    obj_text, files = trimesh.exchange.obj.export_obj(textured(mesh, image), include_texture=True,
                                                      return_texture=True, mtl_name="model.mtl")
    (folder / "meshes").mkdir(parents=True)
    (folder / "materials" / "textures").mkdir(parents=True)
    (folder / "meshes" / "model.obj").write_text(obj_text)
    png_name = next(k for k in files if k.endswith(".png"))
    mtl = files["model.mtl"].decode().replace(f"map_Kd {png_name}", f"map_Kd {mtl_texture}")
    (folder / "meshes" / "model.mtl").write_text(mtl)
    image.save(folder / "materials" / "textures" / "texture.png")


def test_loader_reads_a_gso_folder(tmp_path):
    rng = np.random.default_rng(0)
    image = Image.fromarray(rng.integers(0, 256, (48, 72, 3), dtype=np.uint8))
    box = trimesh.creation.box((0.6, 0.2, 0.1))
    box.apply_translation([1.0, 2.0, 3.0])
    write_gso_model(tmp_path / "b_box", box, image)
    write_gso_model(tmp_path / "a_cyl", trimesh.creation.cylinder(0.05, 0.4), image, mtl_texture="texture.png")
    obj = load_gso_model(tmp_path / "b_box", category="toy", instance=7)
    assert (obj.category, obj.instance, obj.name) == ("toy", 7, "b_box")
    v = vertices(obj)
    # same normalization as the procedural objects: box 0.6 x 0.2 x 0.1 -> 0.3 x 0.1 x 0.05
    np.testing.assert_allclose(v.max(0), [0.15, 0.05, 0.025], atol=1e-6)
    np.testing.assert_allclose(v.min(0), [-0.15, -0.05, -0.025], atol=1e-6)
    np.testing.assert_allclose(obj.world_from_nocs @ [1, 1, 1, 1], [0.15, 0.15, 0.15, 1])
    part = obj.parts[0]
    np.testing.assert_array_equal(np.asarray(part.visual.material.image.convert("RGB")), np.asarray(image))
    # every vertex keeps its texture coordinate: (position, uv) pairs match the original
    original = textured(box, image)
    key = lambda pos, uv: {tuple(np.round(np.r_[p, t], 5)) for p, t in zip(pos, uv)}
    assert key(v, part.visual.uv) == key((original.vertices - [1.0, 2.0, 3.0]) * 0.5, original.visual.uv)
    quarter_turn = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # about z: x -> y
    turned = load_gso_model(tmp_path / "b_box", canonical_from_model=quarter_turn)
    np.testing.assert_allclose(np.ptp(vertices(turned), axis=0), [0.1, 0.3, 0.05], atol=1e-6)
    models = load_mesh_folder(tmp_path)
    assert [m.name for m in models] == ["a_cyl", "b_box"] and [m.instance for m in models] == [0, 1]
    cylinder_image = models[0].parts[0].visual.material.image
    np.testing.assert_array_equal(np.asarray(cylinder_image.convert("RGB")), np.asarray(image))


def test_loader_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="model.obj"):
        load_gso_model(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match=str(tmp_path)):
        load_mesh_folder(tmp_path)
    mesh_file = tmp_path / "bad" / "meshes" / "model.obj"
    mesh_file.parent.mkdir(parents=True)
    for content in (b"", b"\x00\xffnot a mesh\x13" * 50, b"v 0 0 0\nv 1 0 0\n"):
        mesh_file.write_bytes(content)
        with pytest.raises(ValueError, match=str(mesh_file)):
            load_gso_model(tmp_path / "bad")
