import json
import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from lfm3d import data, io, metrics, shapes
from lfm3d.experiments import datasets, estimators, matchers
from lfm3d.experiments.scales import get_scale
from lfm3d.featurepairs import (collate_pairs, feature_pair_from_homography, feature_pair_from_rendered,
                                keypoint_signal, load_feature_pairs, pair_views, save_feature_pairs, synthetic_pairs)
from lfm3d.features import extract
from lfm3d.geometry import apply_homography
from lfm3d.groundtruth import homography_labels
from lfm3d.matcher import Matcher, MatcherConfig
from lfm3d.signals import Oracle
from lfm3d import train
from lfm3d.train import (CHECKPOINT, HISTORY, TrainConfig, assignment_nll, load_trained, lr_factor, main, pair_matcher,
                         plateaued, train_matcher, validate)

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parent.parent
TINY = dict(descriptor_dim=32, dim=32, layers=2, heads=2, keypoint_encoder=(16, 32), sinkhorn_iterations=20)


def tiny(seed=0, **kw) -> Matcher:
    torch.manual_seed(seed)
    return Matcher(MatcherConfig(**{**TINY, **kw}))


def test_nll_is_the_hand_computed_balanced_sum():
    # 2 x 3 keypoints plus dustbins: view-0 point 0 <-> view-1 point 2, view-0 point 1 unmatched,
    # view-1 point 0 unmatched, view-1 point 1 ignored
    logp = torch.log(torch.tensor([[[0.1, 0.2, 0.3, 0.4],
                                    [0.5, 0.6, 0.7, 0.8],
                                    [0.9, 0.15, 0.25, 0.35]]]))
    gt0, gt1 = torch.tensor([[2, -1]]), torch.tensor([[-1, -2, 0]])
    matched = -math.log(0.3)
    unmatched = -(math.log(0.8) + math.log(0.9)) / 2
    assert torch.allclose(assignment_nll(logp, gt0, gt1), torch.tensor([0.5 * matched + 0.5 * unmatched]))
    # padded entries (-inf in the assignment, -2 labels) change nothing
    padded = torch.full((1, 4, 5), -math.inf)
    padded[:, :2, :3], padded[:, :2, 4], padded[:, 3, :3] = logp[:, :2, :3], logp[:, :2, 3], logp[:, 2, :3]
    loss = assignment_nll(padded, torch.tensor([[2, -1, -2]]), torch.tensor([[-1, -2, 0, -2]]))
    assert torch.allclose(loss, assignment_nll(logp, gt0, gt1)) and torch.isfinite(loss).all()


def test_lr_schedule_is_constant_then_exponential_to_the_paper_factor():
    cfg = TrainConfig(steps=750)
    assert lr_factor(0, cfg) == 1.0 and lr_factor(64, cfg) == 1.0      # 65 / 750 of the steps
    assert math.isclose(lr_factor(750, cfg), 0.999995 ** 685_000, rel_tol=1e-9)
    ratios = [lr_factor(s + 1, cfg) / lr_factor(s, cfg) for s in (100, 300, 700)]
    assert np.allclose(ratios, ratios[0]) and ratios[0] < 1


def test_collate_pads_with_masks_and_ignored_labels():
    pairs = synthetic_pairs(3, 40, 32, seed=1)
    b = collate_pairs(pairs)
    for i, p in enumerate(pairs):
        n = len(p["keypoints1"])
        assert b["keypoint_mask1"][i].sum() == n and b["keypoint_mask1"][i, :n].all()
        assert torch.equal(b["gt_matches1"][i, :n], torch.as_tensor(p["gt_matches1"]))
        assert (b["gt_matches1"][i, n:] == -2).all()
        assert torch.equal(b["descriptors1"][i, :n], torch.as_tensor(p["descriptors1"]))


def test_synthetic_pairs_plant_a_consistent_answer():
    for p in synthetic_pairs(3, 50, 16, seed=2, noise=0.0):
        gt0, gt1 = p["gt_matches0"], p["gt_matches1"]
        i = np.nonzero(gt0 >= 0)[0]
        assert len(i) > 10 and np.array_equal(gt1[gt0[i]], i) and (gt1 >= -1).all()
        assert np.allclose(p["descriptors0"][i], p["descriptors1"][gt0[i]], atol=1e-6)
        assert np.array_equal(p["signal0"][i], p["signal1"][gt0[i]])


def test_feature_pairs_round_trip(tmp_path):
    pairs = synthetic_pairs(2, 20, 8)
    back = load_feature_pairs(save_feature_pairs(tmp_path / "p.npz", pairs))
    assert len(back) == 2 and all(np.array_equal(back[i][k], pairs[i][k]) for i in range(2) for k in pairs[i])


def test_validation_counts_follow_the_metrics_convention():
    m = np.array([1, -1, 0, 2, 3])
    gt = np.array([1, 2, 1, -2, -1])
    counts = metrics.match_counts(m, gt)   # predictions on labelled points: 1 (right), 0 (wrong), 3 (wrong)
    assert counts == {"predicted": 3, "correct": 1, "gt": 3}
    assert metrics.pooled_precision_recall(counts) == (1 / 3, 1 / 3)
    ignored = {**synthetic_pairs(1, 8, 32, count_jitter=0)[0], "gt_matches0": np.full(8, -2),
               "gt_matches1": np.full(8, -2)}
    nothing = validate(tiny(), [ignored])          # every keypoint ignored: nothing counted as predicted
    assert nothing["predicted"] == 0 and math.isnan(nothing["precision"]) and math.isnan(nothing["recall"])


def test_tiny_model_overfits_a_handful_of_pairs(tmp_path):
    # descriptor noise 1.2: mutual nearest neighbours of the descriptors alone reach ~80% precision
    pairs = synthetic_pairs(4, 32, 32, seed=0, noise=1.2)
    model = tiny()
    assert validate(model, pairs)["recall"] < 0.5
    history = train_matcher(model, pairs, tmp_path, TrainConfig(steps=80, batch_size=4, lr=3e-3, val_every=80,
                                                                 checkpoint_every=80), val_pairs=pairs,
                            device="cpu", progress=False)
    final = validate(model, pairs)
    assert final["precision"] >= 0.95 and final["recall"] >= 0.95, final
    assert history["train"][-1]["loss"] < 0.2 * history["train"][0]["loss"]
    saved = json.loads((tmp_path / HISTORY).read_text())
    assert len(saved["train"]) == 80 and saved["val"][-1]["recall"] == final["recall"]


def test_bf16_training_overfits_like_float32_and_records_its_flag(tmp_path):
    """The same overfitting run with the forward in bfloat16 autocast reaches the same
    validation; the flag is part of the checkpoint's config (a float32 resume is refused)."""
    pairs = synthetic_pairs(4, 32, 32, seed=0, noise=1.2)
    cfg = TrainConfig(steps=80, batch_size=4, lr=3e-3, val_every=80, checkpoint_every=80, bf16=True)
    model = tiny()
    history = train_matcher(model, pairs, tmp_path, cfg, val_pairs=pairs, device="cpu", progress=False)
    final = validate(model, pairs, bf16=True)
    assert final["precision"] >= 0.95 and final["recall"] >= 0.95, final
    assert history["val"][-1]["recall"] == final["recall"]
    assert io.load_checkpoint(tmp_path / CHECKPOINT)["train_config"]["bf16"] is True
    with pytest.raises(ValueError, match="bf16"):
        train_matcher(tiny(), pairs, tmp_path, replace(cfg, bf16=False), device="cpu", progress=False)


def test_interrupted_run_resumes_to_the_same_weights(tmp_path):
    pairs, val = synthetic_pairs(6, 24, 32, seed=3), synthetic_pairs(2, 24, 32, seed=4)
    cfg = TrainConfig(steps=6, batch_size=2, lr=1e-3, val_every=2, checkpoint_every=2)
    whole = tiny(signal_encoding="raw")
    h_whole = train_matcher(whole, pairs, tmp_path / "a", cfg, val, device="cpu", progress=False)
    first = tiny(signal_encoding="raw")
    train_matcher(first, pairs, tmp_path / "b", cfg, val, device="cpu", progress=False, stop_at=3)
    assert io.load_checkpoint(tmp_path / "b" / CHECKPOINT)["step"] == 3
    torch.manual_seed(123)   # a fresh process: other RNG state, other initial weights
    resumed = tiny(seed=99, signal_encoding="raw")
    h_resumed = train_matcher(resumed, pairs, tmp_path / "b", cfg, val, device="cpu", progress=False)
    for (name, a), b in zip(whole.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), name
    assert json.dumps(h_whole, sort_keys=True) == json.dumps(h_resumed, sort_keys=True)   # NaN-aware
    loaded = load_trained(tmp_path / "b" / CHECKPOINT)
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), whole.state_dict().values()))


def test_plateau_is_patience_validations_without_a_new_lowest_loss():
    val = [{"loss": x} for x in (5.0, 4.0, 3.0, 3.0, 3.5, 3.1)]
    assert not plateaued(val, 0) and not plateaued([], 2)
    assert plateaued(val, 3) and not plateaued(val, 4)      # the first 3.0 is the lowest; a tie is no gain
    assert not plateaued(val[:4], 3)


def test_training_stops_at_the_validation_plateau_with_the_lowest_loss_weights(tmp_path, monkeypatch):
    """A planted validation curve (lowest at step 2, patience 3): the run stops at step 5 with the
    weights it had at step 2 (a run interrupted there), and a rerun trains no further."""
    losses = [5.0, 4.0, 3.0, 3.2, 3.1, 3.3]

    def planted(model, pairs, *args, **kwargs):       # the n-th validation's loss
        seen.append(len(seen))
        return {"loss": losses[seen[-1]], "precision": 0.5, "recall": 0.5}

    monkeypatch.setattr(train, "validate", planted)
    pairs, val = synthetic_pairs(6, 24, 32, seed=3), synthetic_pairs(2, 24, 32, seed=4)
    cfg = TrainConfig(steps=20, batch_size=2, lr=1e-3, val_every=1, checkpoint_every=1, patience=3)
    seen = []
    model = tiny()
    history = train_matcher(model, pairs, tmp_path / "a", cfg, val, device="cpu", progress=False)
    assert len(history["train"]) == 5 and [v["step"] for v in history["val"]] == [0, 1, 2, 3, 4, 5]
    seen = []
    at_2 = tiny()
    train_matcher(at_2, pairs, tmp_path / "b", cfg, val, device="cpu", progress=False, stop_at=2)
    for (name, a), b in zip(model.state_dict().items(), at_2.state_dict().values()):
        assert torch.equal(a, b), name
    seen = []                 # interrupted after the lowest (step 4), resumed: the step-2 weights come back from the checkpoint
    train_matcher(tiny(), pairs, tmp_path / "c", cfg, val, device="cpu", progress=False, stop_at=4)
    again_c = tiny(seed=7)
    assert train_matcher(again_c, pairs, tmp_path / "c", cfg, val, device="cpu", progress=False) == history
    assert all(torch.equal(a, b) for a, b in zip(again_c.state_dict().values(), at_2.state_dict().values()))
    last = load_trained(tmp_path / "c" / CHECKPOINT)        # the checkpoint's own weights: the last step's
    assert not all(torch.equal(a, b) for a, b in zip(last.state_dict().values(), at_2.state_dict().values()))
    seen = list(range(6))     # a rerun of the stopped run: no step, no validation (would fail), the same weights
    again = tiny(seed=9)
    assert train_matcher(again, pairs, tmp_path / "a", cfg, val, device="cpu", progress=False) == history
    assert all(torch.equal(a, b) for a, b in zip(again.state_dict().values(), model.state_dict().values()))
    with pytest.raises(ValueError, match="validation pairs"):
        train_matcher(tiny(), pairs, tmp_path / "c", cfg, None, device="cpu", progress=False)


def test_3d_top_trains_only_the_3d_branch_and_top_layers(tmp_path):
    model = tiny(signal_encoding="pe")
    before = {k: v.clone() for k, v in model.state_dict().items()}
    cfg = TrainConfig(steps=3, batch_size=2, lr=1e-2, trainable="3d_top", top_layers=1, checkpoint_every=3)
    train_matcher(model, synthetic_pairs(4, 24, 32), tmp_path, cfg, device="cpu", progress=False)
    after = model.state_dict()
    changed = {k for k in after if not torch.equal(before[k], after[k])}
    trainable_prefixes = ("signal_encoder.", "gnn.layers.2.", "gnn.layers.3.", "final_proj.", "bin_score")
    assert changed and all(k.startswith(trainable_prefixes) for k in changed), changed
    assert any(k.startswith("signal_encoder.mlp.12") for k in changed)    # the zero-initialized last layer
    assert not any(k.startswith(("kenc.", "gnn.layers.0.", "gnn.layers.1.")) for k in changed)


def test_torchrun_ddp_world_size_one_matches_a_plain_run(tmp_path):
    pairs = synthetic_pairs(4, 24, 32, seed=6)
    save_feature_pairs(tmp_path / "pairs.npz", pairs)
    matcher = {**TINY, "signal_encoding": "pe", "keypoint_encoder": [16, 32]}
    train = {"steps": 2, "batch_size": 2, "lr": 1e-3, "checkpoint_every": 2, "seed": 5}
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=1", "-m", "lfm3d.train",
           "--pairs", str(tmp_path / "pairs.npz"), "--out", str(tmp_path / "ddp"), "--matcher", json.dumps(matcher),
           "--train", json.dumps(train), "--device", "cpu", "--threads", "1"]
    result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    ddp = io.load_checkpoint(tmp_path / "ddp" / CHECKPOINT)
    assert ddp["step"] == 2
    torch.manual_seed(5)
    plain = Matcher(MatcherConfig(**{**TINY, "signal_encoding": "pe"}))
    train_matcher(plain, pairs, tmp_path / "plain", TrainConfig(**train), device="cpu", progress=False)
    for name, value in plain.state_dict().items():
        assert torch.allclose(value.float(), ddp["model"][name].float(), atol=1e-6), name
    written = load_trained(tmp_path / "ddp" / "model.pt")      # the model as trained, for load_trained
    assert all(torch.equal(a, b) for a, b in zip(written.state_dict().values(), ddp["model"].values()))


# --- cached feature pairs ------------------------------------------------------------------

def test_keypoint_signal_is_bilinear_inside_and_nearest_at_the_border():
    nocs = np.zeros((4, 5, 3), np.float32)
    nocs[..., 0] = np.arange(5)[None] / 10.0          # x / 10
    nocs[..., 1] = np.arange(4)[:, None] / 10.0       # y / 10
    valid = np.zeros((4, 5), bool)
    valid[:, :3] = True
    kp = np.array([[1.5, 2.25], [2.5, 1.0], [4.0, 0.0]], np.float32)
    values = keypoint_signal(nocs, valid, kp)
    assert np.allclose(values[0], [0.15, 0.225, 0.0])   # bilinear inside the valid region
    assert np.allclose(values[1], [0.2, 0.1, 0.0])      # straddles the border: nearest valid pixel (2, 1)
    assert np.allclose(values[2], 0.0)                  # outside: 0, as the sources write
    inverse_depth = np.array([[2.0, 4.0], [6.0, 0.0]], np.float32)
    out = keypoint_signal(inverse_depth, inverse_depth > 0, np.array([[0, 0], [1, 0], [0, 1]], np.float32))
    assert np.allclose(out[:, 0], [0.0, 0.5, 1.0])      # min-max normalized over the valid pixels


def test_feature_pairs_from_a_rendered_and_a_homography_pair():
    obj = data.cached_object(shapes.SEEN_CATEGORIES[0], 0)
    for seed in range(5):   # SIFT finds few points on the procedural textures: take a pair with matches
        pair = data.sample_pair(obj, np.random.default_rng(seed), (10, 30), image_size=256)
        fp = feature_pair_from_rendered(pair, "sift", 256)
        gt0 = fp["gt_matches0"]
        i = np.flatnonzero(gt0 >= 0)
        if len(i) >= 3:
            break
    assert len(i) >= 3 and len(fp["keypoints0"]) <= 256
    views = pair_views(pair)
    nocs = [keypoint_signal(*Oracle("nocs")(v), fp[f"keypoints{s}"]) for s, v in zip("01", views)]
    depth = keypoint_signal(*Oracle("inverse_depth")(views[0]), fp["keypoints0"])
    # a true match is the same surface point: its oracle NOCS agrees across the views
    assert np.abs(nocs[0][i] - nocs[1][gt0[i]]).max() < 0.05
    assert depth.shape == (len(fp["keypoints0"]), 1) and np.isfinite(depth).all() and np.isfinite(nocs[0]).all()
    item = data.homography_pair(data.background_photos()[0], np.random.default_rng(0), (128, 128))
    hp = feature_pair_from_homography(item, "sift", 128)
    j = np.flatnonzero(hp["gt_matches0"] >= 0)
    assert len(j) > 10
    warped = apply_homography(item["H"], hp["keypoints0"][j])
    assert np.linalg.norm(warped - hp["keypoints1"][hp["gt_matches0"][j]], axis=1).max() < 3.0
    expected = homography_labels(hp["keypoints0"], hp["keypoints1"], item["H"], (128, 128), (128, 128))
    assert np.array_equal(expected[0], hp["gt_matches0"]) and np.array_equal(expected[1], hp["gt_matches1"])


@pytest.mark.parametrize("backbone", ["lightglue", "superglue"])
def test_smoke_variant_finetunes_from_stage1_and_plugs_into_the_pipeline(backbone):
    smoke = get_scale("smoke")
    scale = replace(smoke, matcher=replace(smoke.matcher, backbone=backbone))
    variant = matchers.paper_variants()[4]                       # LFM-3D, NOCS, shoe
    assert variant.signal_encoding == "pe" and variant.source_spec == "nocs_net"
    path = matchers.ensure_variant(scale, variant, progress=False)
    stage1 = matchers.ensure_stage1(scale, progress=False)      # None: lightglue's pretrained weights
    assert (stage1 is None) == (backbone == "lightglue")
    start = (io.load_checkpoint(stage1)["model"] if stage1
             else Matcher(matchers.matcher_config_from_scale(scale)).state_dict())
    stage2 = io.load_checkpoint(path)
    steps, lr = stage2["history"]["train"][-1]["step"] + 1, stage2["history"]["train"][0]["lr"]
    for name, value in start.items():                           # started from stage 1: Adam moves
        if value.is_floating_point() and "running" not in name:  # a weight by at most ~lr a step
            assert (stage2["model"][name] - value).abs().max() <= 1.5 * steps * lr, name
    model = load_trained(path)
    assert model.config.backbone == backbone and model.config.signal_encoding == "pe"
    pair = datasets.ensure_pairs("smoke", "test", ["shoe"], progress=False)[0]
    feats = [extract(pair[f"rgb{i}"], pair[f"mask{i}"], "sift", 64) for i in (0, 1)]
    matches0, scores0 = pair_matcher(model, estimators.make_source("oracle_nocs"))(pair, *feats)
    assert matches0.shape == scores0.shape == (len(feats[0]["keypoints"]),)
    assert ((matches0 >= -1) & (matches0 < len(feats[1]["keypoints"]))).all()


def test_checkpoint_without_its_config_is_a_clear_error(tmp_path):
    model = tiny()
    bare = tmp_path / "bare.pt"
    io.save_checkpoint(bare, {"model": model.state_dict()})            # no matcher_config
    with pytest.raises(io.CorruptFileError, match=r"bare\.pt.*'matcher_config'"):
        load_trained(bare)
    save_feature_pairs(tmp_path / "pairs.npz", synthetic_pairs(2, 16, 32))
    with pytest.raises(io.CorruptFileError, match=r"bare\.pt.*'matcher_config'"):
        main(["--pairs", str(tmp_path / "pairs.npz"), "--out", str(tmp_path / "out"), "--init", str(bare),
              "--matcher", json.dumps({**TINY, "keypoint_encoder": [16, 32]}), "--device", "cpu"])
    assert not (tmp_path / "out").exists()
    io.save_checkpoint(tmp_path / "out" / CHECKPOINT, {"model": model.state_dict(), "step": 1})
    with pytest.raises(io.CorruptFileError, match=r"checkpoint\.pt.*'matcher_config'"):
        train_matcher(tiny(), synthetic_pairs(2, 16, 32), tmp_path / "out", TrainConfig(steps=2, batch_size=2),
                      device="cpu", progress=False)


def test_resuming_with_another_config_is_refused(tmp_path):
    pairs = synthetic_pairs(4, 24, 32, seed=3)
    cfg = TrainConfig(steps=6, batch_size=2, lr=1e-3, checkpoint_every=2)
    train_matcher(tiny(), pairs, tmp_path, cfg, device="cpu", progress=False, stop_at=2)
    differ = r"checkpoint\.pt.*lr: 0\.001 \(checkpoint\) vs 0\.002 \(now\); steps: 6 \(checkpoint\) vs 8"
    with pytest.raises(ValueError, match=differ):
        train_matcher(tiny(), pairs, tmp_path, TrainConfig(steps=8, batch_size=2, lr=2e-3, checkpoint_every=2),
                      device="cpu", progress=False)
    with pytest.raises(ValueError, match=r"sinkhorn_iterations: 20 \(checkpoint\) vs 5 \(now\)"):
        train_matcher(tiny(sinkhorn_iterations=5), pairs, tmp_path, cfg, device="cpu", progress=False)
    assert io.load_checkpoint(tmp_path / CHECKPOINT)["step"] == 2      # untouched
    save_feature_pairs(tmp_path / "pairs.npz", pairs)
    with pytest.raises(ValueError, match=r"steps: 6 \(checkpoint\) vs 7 \(now\)"):
        main(["--pairs", str(tmp_path / "pairs.npz"), "--out", str(tmp_path), "--device", "cpu",
              "--matcher", json.dumps({**TINY, "keypoint_encoder": [16, 32]}),
              "--train", json.dumps({"steps": 7, "batch_size": 2, "lr": 1e-3, "checkpoint_every": 2})])
    history = train_matcher(tiny(), pairs, tmp_path, cfg, device="cpu", progress=False)   # the same: resumes
    assert len(history["train"]) == 6
