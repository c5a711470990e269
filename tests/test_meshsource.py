"""Mesh folders (Google Scanned Objects layout + a category map) as the source of pair and crop sets."""
import dataclasses
import json

import numpy as np
import pytest
import trimesh
from PIL import Image
from test_shapes import write_gso_model

from lfm3d import data, shapes
from lfm3d.data import PairDataset, PairSetConfig, write_pairs
from lfm3d.experiments import datasets, estimators
from lfm3d.experiments.scales import get_scale
from lfm3d.signaldata import render_crops

BOX = (0.6, 0.2, 0.1)          # the shoe models' size in their own units (longest side -> 30 cm)
OFFSET = (1.0, 2.0, 3.0)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """Two textured boxes mapped to "shoe" (folder names out of order) and a cylinder "mug"."""
    root = tmp_path_factory.mktemp("gso")
    rng = np.random.default_rng(0)
    image = Image.fromarray(rng.integers(0, 256, (48, 72, 3), dtype=np.uint8))
    for name in ("z_shoe", "a_shoe"):
        box = trimesh.creation.box(BOX)
        box.apply_translation(OFFSET)
        write_gso_model(root / name, box, image)
    write_gso_model(root / "m_mug", trimesh.creation.cylinder(0.05, 0.4), image)
    (root / "categories.json").write_text(json.dumps({"z_shoe": "shoe", "a_shoe": "shoe", "m_mug": "mug"}))
    return root


def test_category_map_orders_instances(folder):
    mesh_folder = shapes.read_mesh_folder(folder)
    assert mesh_folder.models == {"shoe": ("a_shoe", "z_shoe"), "mug": ("m_mug",)}
    objs = [data.cached_object("shoe", i, 0, str(folder)) for i in (0, 1)]
    assert [(o.name, o.category, o.instance) for o in objs] == [("a_shoe", "shoe", 0), ("z_shoe", "shoe", 1)]
    assert data.cached_object("mug", 0, 0, str(folder)).name == "m_mug"
    with pytest.raises(ValueError, match="instance 1 of 'mug' does not exist.*1 mug models"):
        shapes.load_object(str(folder), "mug", 1)
    with pytest.raises(ValueError, match=r"categories.json: no model of category 'camera'"):
        shapes.load_object(str(folder), "camera", 0)
    # a CSV map works the same
    csv_root = folder.parent / "csv_map"
    csv_root.mkdir()
    for name in ("a_shoe", "m_mug"):
        (csv_root / name).symlink_to(folder / name)
    (csv_root / "categories.csv").write_text("model,category\nm_mug,shoe\na_shoe,shoe\n")
    assert shapes.read_mesh_folder(csv_root).models == {"shoe": ("a_shoe", "m_mug")}


def test_pairs_render_from_a_mesh_folder(folder):
    config = PairSetConfig(categories=("shoe",), instances=(0, 1), n_pairs=2, angle_range=(20.0, 60.0),
                           image_size=64, pairs_per_shard=2, backgrounds="plain", mesh_source=str(folder))
    pairs = PairDataset(write_pairs(folder.parent / "pairs", config, progress=False))
    assert [(p["category"], p["instance"]) for p in (pairs[0], pairs[1])] == [("shoe", 0), ("shoe", 1)]
    # The box's own size, independent of the loader: longest side 0.6 -> NOCS x in [0, 1], y and
    # z in the centred slabs of 0.2 / 0.6 and 0.1 / 0.6; every object pixel on one of its faces.
    half = np.array(BOX) / 2 / max(BOX)
    for pair in (pairs[0], pairs[1]):
        for i in (0, 1):
            mask, nocs = pair[f"mask{i}"], pair[f"nocs{i}"]
            assert mask.sum() > 50
            q = nocs[mask] - 0.5                        # (N,3) about the box centre
            assert np.all(np.abs(q) <= half + 0.01)
            assert np.all(np.min(half - np.abs(q), axis=1) < 0.01)
            # back to world metres: on the 30 cm box the loader made
            X = (np.c_[nocs[mask], np.ones(mask.sum())] @ pair["world_from_nocs"].T)[:, :3]
            np.testing.assert_allclose(np.abs(X).max(0), shapes.EXTENT * half, atol=0.004)


def test_crops_render_from_a_mesh_folder(folder):
    crops = render_crops([("shoe", 1)], 2, seed=0, size=32, signal="nocs", mesh_source=str(folder))
    assert crops["mask"].sum(axis=(1, 2)).min() > 20
    target = crops["target"][crops["mask"]]
    assert np.all(np.abs(target - 0.5) <= np.array(BOX) / 2 / max(BOX) + 0.02)


def test_params_keep_procedural_keys_and_fingerprint_folders(folder):
    procedural = PairSetConfig(categories=("shoe",), instances=(0,), n_pairs=1)
    assert "mesh_source" not in procedural.params() and "meshes" not in procedural.params()
    params = dataclasses.replace(procedural, mesh_source=str(folder)).params()
    assert params["mesh_source"] == str(folder) and len(params["meshes"]) == 64
    before = params["meshes"]
    texture = folder / "a_shoe" / "materials" / "textures" / "texture.png"
    original = texture.read_bytes()
    texture.write_bytes(original + b"\0")
    try:
        assert dataclasses.replace(procedural, mesh_source=str(folder)).params()["meshes"] != before
    finally:
        texture.write_bytes(original)


def test_scale_field_flows_to_pair_and_crop_sets(folder):
    S = get_scale("smoke")
    S = dataclasses.replace(S, data=dataclasses.replace(S.data, mesh_source=str(folder)))
    assert datasets.pair_config(S, "test", ("shoe",)).mesh_source == str(folder)
    assert estimators.crops_config(S, "nocs", ["shoe"], "train").mesh_source == str(folder)
    # the smoke training split needs instances 0-1 of every seen class: the folder has no camera
    with pytest.raises(ValueError, match="no model of category 'camera'"):
        write_pairs(folder.parent / "seen", datasets.pair_config(S, "train", ("shoe", "camera")), progress=False)


def test_bad_mesh_folders_are_clear_errors(tmp_path, folder):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        shapes.read_mesh_folder(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="no category map"):
        shapes.read_mesh_folder(tmp_path)
    (tmp_path / "categories.json").write_text(json.dumps({"gone": "shoe"}))
    with pytest.raises(FileNotFoundError, match=r"names 'gone'.*gone/meshes/model.obj"):
        shapes.read_mesh_folder(tmp_path)
    (tmp_path / "categories.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="cannot read category map"):
        shapes.read_mesh_folder(tmp_path)
    mesh_file = tmp_path / "bad" / "meshes" / "model.obj"
    mesh_file.parent.mkdir(parents=True)
    mesh_file.write_bytes(b"\x00\xffnot a mesh\x13" * 50)
    (tmp_path / "categories.json").write_text(json.dumps({"bad": "shoe"}))
    with pytest.raises(ValueError, match=f"mesh file {mesh_file}"):
        shapes.load_object(str(tmp_path), "shoe", 0)
