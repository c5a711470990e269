"""`python -m lfm3d.experiments.release` with --scale, --device and --set, and its --export for the
torchrun route (`python -m lfm3d.train` on the exported npz), at scale smoke on the CPU."""
import json
import os
import shlex
import subprocess
import sys

import numpy as np
import pytest
import torch

from lfm3d.experiments import models, release
from lfm3d.experiments.cache import REPO_ROOT
from lfm3d.experiments.scales import get_scale
from lfm3d.featurepairs import load_feature_pairs

CHEAP = "matcher-sg-finetuned-camera-seed0"      # a 2D matcher: no signal network to train first


def _code(argv: list[str]) -> int:
    """release.main's exit code (its argument errors exit through argparse)."""
    try:
        return release.main(argv)
    except SystemExit as e:
        return e.code


def test_set_parses_each_value_to_its_fields_type():
    S = release.with_overrides(get_scale("smoke"), ["train.bf16=true", "matcher_release.steps=200_000",
                                                    "match_threshold=none", "signals.mults=1,2,4", "train.lr=8e-5",
                                                    "features.extractor=aliked"])
    assert S.train.bf16 is True and S.matcher_release.steps == 200_000 and S.match_threshold is None
    assert S.signals.mults == (1, 2, 4) and S.train.lr == 8e-5 and S.features.extractor == "aliked"
    assert S.train.stage2_steps == get_scale("smoke").train.stage2_steps          # the rest as the preset's
    assert release.with_overrides(get_scale("release"), ["match_threshold=0.01"]).match_threshold == 0.01


@pytest.mark.parametrize("assignment, message", [
    ("train.steps=3", "TrainScale has no field 'steps' (its fields: homography_steps"),
    ("trian.bf16=true", "Scale has no field 'trian'"),
    ("train=3", "train is a group of fields: set one of homography_steps"),
    ("train.bf16.x=1", "bf16 is a value, not a group"),
    ("train.bf16=maybe", "expected true or false, got 'maybe'"),
    ("matcher_release.steps=many", "expected an integer, got 'many'"),
    ("signals.mults=1,x", "expected an integer, got 'x'"),
    ("train.val_instances=1", "expected 2 comma-separated values"),
    ("train.bf16", "expected PATH=VALUE"),
])
def test_a_bad_set_is_one_line_and_exit_code_2(assignment, message, capsys):
    assert _code(["--scale", "smoke", "--set", assignment, "--list"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and err.startswith("python -m lfm3d.experiments.release: --set")


def test_an_unknown_model_and_a_missing_cuda_are_one_line(capsys):
    assert _code(["--scale", "paper", "--only", CHEAP]) == 2
    err = capsys.readouterr().err
    assert f"--only {CHEAP}: not a release model of scale 'paper' (its matchers: none)" in err and err.count("\n") == 1
    if not torch.cuda.is_available():
        assert _code(["--device", "cuda", "--list"]) == 2
        assert "--device cuda: torch sees no CUDA device" in capsys.readouterr().err


def test_the_release_command_at_smoke_on_the_cpu_then_the_torchrun_route(tmp_path, monkeypatch, capsys):
    """The release recipe of one matcher at smoke with two recipe values overridden writes its
    model and card to models/smoke/ (never over the release models), the card saying what was
    set; --export writes its pairs and a torchrun command that trains it from them."""
    monkeypatch.setenv("LFM3D_RUNS", str(tmp_path / "runs"))
    monkeypatch.setenv("LFM3D_MODELS", str(tmp_path / "models"))
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", os.environ.get("CUDA_VISIBLE_DEVICES", ""))   # --device cpu sets it
    sets = ["--set", "matcher_release.steps=2", "--set", "train.bf16=true"]
    assert release.main(["--scale", "smoke", "--device", "cpu", "--only", CHEAP, *sets]) == 0
    assert f"{CHEAP}: trained, 2 steps" in capsys.readouterr().out
    card = models.read_card(CHEAP, folder=tmp_path / "models" / "smoke")
    assert card["steps"] == 2 and card["recipe"]["scale"] == "smoke" and card["recipe"]["train"]["bf16"] is True
    assert not (tmp_path / "models" / f"{CHEAP}.json").exists()
    assert release.main(["--scale", "smoke", *sets, "--list"]) == 0 and f"{CHEAP}: {card['sha256'][:12]}" in \
        capsys.readouterr().out

    assert release.main(["--scale", "smoke", "--only", CHEAP, *sets, "--export", str(tmp_path / "export")]) == 0
    command = capsys.readouterr().out.strip().splitlines()[-1].strip()
    argv = shlex.split(command)
    assert argv[:3] == ["torchrun", "--nproc_per_node=K", "-m"]
    train_pairs = load_feature_pairs(tmp_path / "export" / f"{CHEAP}-train.npz")
    assert len(train_pairs) == get_scale("smoke").matcher_release.pairs      # the camera class's release pairs
    assert json.loads(argv[argv.index("--train") + 1])["steps"] == 2
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "OMP_NUM_THREADS": "1"}
    run = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=1", *argv[2:]],
                         capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    history = json.loads((tmp_path / "export" / CHEAP / "history.json").read_text())
    assert len(history["train"]) == 2 and history["val"]


def test_the_training_summary_reads_the_step_whose_weights_the_model_kept():
    val = [{"step": s, "loss": loss, "precision": p, "recall": r}
           for s, loss, p, r in ((100, 2.0, 0.30, 0.10), (200, 1.0, 0.50, 0.25), (300, 1.5, 0.40, 0.20))]
    train = [{"step": s, "loss": 1.0} for s in range(300)]
    table = release.training_summary({"stopped": {"train": train, "val": val, "selected_step": 200},
                                      "to the end": {"train": train, "val": val}, "untrained": {}})
    rows = {line.split(" | ")[0].lstrip("| "): line.split(" | ")[1:] for line in table.splitlines()[2:]}
    assert rows["stopped"][:5] == ["300", "200", "1.000", "50.0", "25.0 |"]
    assert rows["to the end"][:5] == ["300", "300", "1.500", "40.0", "20.0 |"]
    assert rows["untrained"][:2] == ["0", "–"]
    # a model.pt of a run with a patience holds the lowest validation loss's weights; without, the last
    kept = release._kept_history({"history": {"train": train, "val": val}, "params": {"train": {"patience": 2}}})
    assert kept["selected_step"] == 200
    assert "selected_step" not in release._kept_history({"history": {"train": train, "val": val}})
    with pytest.raises(ValueError, match="no validation at the selected step 250"):
        release.training_summary({"wrong": {"train": train, "val": val, "selected_step": 250}})


def test_a_homography_share_adds_photo_pairs_to_the_release_training_pairs(tmp_path, monkeypatch):
    """`matcher_release.homography_share` s adds round(n s / (1 - s)) homography pairs to the n
    rendered ones, re-keys the matcher, and gives a 3D variant its estimator's signal on each
    photo; a rendered-geometry source cannot have them."""
    from lfm3d.experiments import matchers
    monkeypatch.setenv("LFM3D_RUNS", str(tmp_path / "runs"))
    S = get_scale("smoke")
    shared = release.with_overrides(S, ["matcher_release.homography_share=0.5"])
    variant = matchers.variant_by_name("SG-Finetuned (camera)")
    n = S.matcher_release.pairs
    assert matchers.release_homography_config(S, variant) is None
    assert matchers.release_homography_config(shared, variant).n_pairs == n
    generic = matchers.variant_by_name("SG-Finetuned (generic)")
    quarter = release.with_overrides(S, ["matcher_release.homography_share=0.25"])
    assert matchers.release_homography_config(quarter, generic).n_pairs == round(n * len(generic.categories) / 3)
    assert matchers.release_artefact(shared, variant, 0).key != matchers.release_artefact(S, variant, 0).key
    with pytest.raises(ValueError, match="homography_share must be in"):
        release.with_overrides(S, ["matcher_release.homography_share=1"])
    oracle = matchers.variant_by_name("LFM-3D NOCS (shoe, rendered NOCS)")
    with pytest.raises(ValueError, match="no rendered geometry for the signal source 'oracle_nocs'"):
        matchers.release_artefact(shared, oracle, 0)

    pairs = matchers.release_training_pairs(shared, variant, progress=False)
    rendered = matchers.variant_pairs(S, variant, False, "release-train")
    assert len(pairs) == 2 * n and all(a["keypoints0"].shape == b["keypoints0"].shape and
                                       (a["keypoints0"] == b["keypoints0"]).all() for a, b in zip(pairs, rendered))
    homography = pairs[n:]
    assert all(tuple(p["image_size0"]) == (S.matcher_release.image_size,) * 2 for p in homography)
    assert sum(int((p["gt_matches0"] >= 0).sum()) for p in homography) > 0

    class Planted:     # a depth estimator that sees the photo: its mean brightness at every pixel
        def __call__(self, view):
            rgb = view["rgb"].astype(np.float32)
            return np.broadcast_to(rgb.mean(-1, keepdims=True), rgb.shape[:2] + (1,)).copy(), np.ones(rgb.shape[:2], bool)

    monkeypatch.setattr(matchers, "make_source", lambda spec, scale, category: Planted())
    camera_3d = matchers.variant_by_name("LFM-3D MDE (camera)")
    with_signal = matchers.release_homography_pairs(shared.for_release_matcher(camera_3d.name), camera_3d, False)
    assert len(with_signal) == n
    for p in with_signal:     # min-max normalised inverse depth at the keypoints (featurepairs.keypoint_signal)
        assert p["signal0"].shape == (len(p["keypoints0"]), 1) and np.isfinite(p["signal0"]).all()
        assert p["signal0"].min() >= 0 and p["signal0"].max() <= 1
