"""The library entry point `import lfm3d; lfm3d.load_matcher(name); lfm3d.match_images(...)`, where
it finds the models (LFM3D_MODELS, the checkout, an installed copy), and the pose-trust rule."""
import json
import re
import os
import shutil
import subprocess
import sys
import tomllib

import numpy as np
import pytest

import lfm3d
from lfm3d import api, geometry, realdata
from lfm3d.experiments import models
from lfm3d.experiments.cache import REPO_ROOT

SCRIPT = """
import json, sys
import lfm3d
light = not any(m.startswith("lfm3d.experiments") or m == "torch" for m in sys.modules)
m = lfm3d.load_matcher("pretrained")
T = sys.argv[1]
out = lfm3d.match_images(T + "/templeSR0001.png", T + "/templeSR0002.png", m, box0=(150, 50, 450, 430),
                         box1=(150, 50, 450, 430), K0=[1520.4, 0, 302.32, 0, 1525.9, 246.87, 0, 0, 1], K1=1520.4)
print(json.dumps({"light": light, "R": out["R"].tolist(), "inliers": out["num_inliers"],
                  "warnings": out["pose_warnings"], "kp0": out["keypoints0"].tolist()}))
"""


def test_import_lfm3d_alone_loads_a_matcher_and_recovers_the_temple_pose(tmp_path):
    """In a fresh interpreter, from `import lfm3d` only: temple views 1 and 2 (23 deg apart) with
    the pretrained matcher give the calibrated rotation within 3 deg, a trusted pose, and
    keypoints inside the boxes; `import lfm3d` itself pulls in neither torch nor the experiments."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}
    run = subprocess.run([sys.executable, "-c", SCRIPT, str(realdata.TEMPLE_DIR)], capture_output=True, text=True,
                         cwd=tmp_path, env=env, timeout=300)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout.strip().splitlines()[-1])
    views = realdata.load_temple_views()
    truth = geometry.relative_pose(views[0].cam_from_world, views[1].cam_from_world)
    assert out["light"]
    assert geometry.rotation_error_deg(truth[:3, :3], np.array(out["R"])) < 3.0
    assert out["inliers"] >= 50 and out["warnings"] == []
    kp0 = np.array(out["kp0"])
    assert (kp0[:, 0] >= 150).all() and (kp0[:, 0] <= 450).all()


def test_an_unknown_model_name_is_one_clear_error():
    with pytest.raises(ValueError, match="unknown model 'superglue'; choose one of pretrained, finetuned"):
        lfm3d.load_matcher("superglue")


def test_lfm3d_models_points_the_lookup_at_another_folder(tmp_path, monkeypatch):
    """An empty LFM3D_MODELS folder has no model (the error names the folder); with the finetuned
    matcher's two files copied there it loads from there."""
    monkeypatch.setenv("LFM3D_MODELS", str(tmp_path))
    assert models.models_dir() == tmp_path
    with pytest.raises(FileNotFoundError, match=str(tmp_path)):
        lfm3d.load_matcher("finetuned")
    name = "matcher-sg-finetuned-generic-seed0"
    for suffix in (".json", ".safetensors"):
        shutil.copy(REPO_ROOT / "models" / f"{name}{suffix}", tmp_path)
    assert callable(lfm3d.load_matcher("finetuned"))


def test_an_installed_package_reads_the_models_pip_installed(tmp_path, monkeypatch):
    """Without LFM3D_MODELS and without a checkout's models/, the folder pyproject's data-files
    install to (under the install prefix) is used; pyproject ships every model file there."""
    monkeypatch.delenv("LFM3D_MODELS", raising=False)
    assert models.models_dir() == REPO_ROOT / "models"              # a checkout: its own folder
    mapping = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["data-files"]
    (target, patterns), = mapping.items()
    shipped = {p for pattern in patterns for p in REPO_ROOT.glob(pattern)}
    assert {p for p in (REPO_ROOT / "models").iterdir() if p.is_file()} <= shipped
    (tmp_path / "prefix" / target).mkdir(parents=True)
    monkeypatch.setattr(models, "REPO_ROOT", tmp_path / "site-packages")      # no checkout beside the package
    monkeypatch.setattr(models.sysconfig, "get_path", lambda name: str(tmp_path / "prefix"))
    monkeypatch.setattr(models.site, "getuserbase", lambda: str(tmp_path / "user"))
    assert models.models_dir() == tmp_path / "prefix" / target


def _rotation(deg: float) -> np.ndarray:
    """A rotation of `deg` degrees about the y axis."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _result(deg: float, inliers: int, matches: int, spread: float = 1.0) -> dict:
    """A `match_images` result of rotation `deg` and `matches` matches, the first `inliers` of
    them inliers inside a central square of `spread` of the area of the 200 px square all
    keypoints fill (its corners among the outliers)."""
    rng = np.random.default_rng(0)
    inner = 100 + rng.uniform(-100, 100, (inliers, 2)) * np.sqrt(spread)
    corners = np.array([[0, 0], [200, 0], [0, 200], [200, 200]])
    kp = np.concatenate([inner, corners, rng.uniform(0, 200, (matches - inliers - 4, 2))]).astype(np.float32)
    return {"R": _rotation(deg), "num_inliers": inliers, "matches": np.stack([np.arange(matches)] * 2, 1),
            "inliers": np.arange(matches) < inliers, "keypoints0": kp, "keypoints1": kp}


def test_pose_trust_flags_a_near_identity_pose_with_few_inliers_and_passes_a_good_one():
    assert api.pose_warnings(_result(100, 120, 200)) == []
    assert api.pose_warnings(_result(8, 180, 200)) == []          # a small rotation most matches agree on
    near_low = api.pose_warnings(_result(8, 60, 200))
    assert len(near_low) == 1 and "near-identity rotation (8.0 deg) from 30 % inliers" in near_low[0]
    few = api.pose_warnings(_result(100, 20, 40))
    assert len(few) == 1 and "only 20 inliers" in few[0]
    clustered = api.pose_warnings(_result(100, 120, 200, spread=0.05))
    assert len(clustered) == 1 and "the inliers cover" in clustered[0]
    assert api.pose_warnings({"R": None}) == []


def _no_match(pair, f0, f1):
    return np.full(len(f0["keypoints"]), -1), np.zeros(len(f0["keypoints"]), np.float32)


def test_match_images_takes_arrays_resizes_large_ones_and_answers_in_their_pixels():
    """A 1920x1440 array is matched at 1024 px (the default) and its keypoints come back in its
    own pixels; a 3x3 K and a focal length are both intrinsics."""
    import cv2
    small = realdata.read_rgb(realdata.TEMPLE_DIR / "templeSR0001.png")
    big = cv2.resize(small, (1920, 1440), interpolation=cv2.INTER_LINEAR)
    K = np.array([[4500.0, 0, 960], [0, 4500, 720], [0, 0, 1]])
    out = lfm3d.match_images(big, big, _no_match, box0=(450, 150, 1350, 1290), K0=K, K1=4500, extractor="sift",
                             max_keypoints=256)
    assert tuple(out["image_size0"]) == (1920, 1440) and out["matches"].shape == (0, 2)
    kp = out["keypoints0"]
    assert kp[:, 0].max() > 1024 and kp[:, 0].min() >= 440 and kp[:, 0].max() <= 1360    # inside the box, full size
    assert out["pose_warnings"] == [] and "fewer than" in out["message"]


@pytest.mark.parametrize("kwargs, message", [
    ({"mask0": np.ones((5, 5), bool)}, "mask0 is (5, 5) (width, height), its image (640, 480)"),
    ({"mask0": np.ones((480, 640), bool), "box0": (0, 0, 10, 10)}, "give mask0 or box0, not both"),
    ({"K0": [1, 2, 3], "K1": 900}, "K0 needs 9 numbers"),
    ({"box1": (50, 50, 10, 100)}, "box1 (50, 50, 10, 100) does not fit the image"),
    ({"resize": 4}, "resize must be at least 16 pixels"),
])
def test_bad_inputs_to_match_images_are_one_error_naming_them(kwargs, message):
    rgb = realdata.read_rgb(realdata.TEMPLE_DIR / "templeSR0001.png")
    with pytest.raises(ValueError, match=re.escape(message)):
        lfm3d.match_images(rgb, rgb, _no_match, **kwargs)
    with pytest.raises(ValueError, match=re.escape("image must be (H,W,3) uint8, got float64")):
        lfm3d.match_images(rgb.astype(float), rgb, _no_match)
