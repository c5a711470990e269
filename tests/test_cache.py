"""The one cache rule (lfm3d.experiments.cache): an artefact's key follows its parameters, the
artefacts it was made from and the code that makes it, so a changed input retrains and an
unchanged recipe reuses."""
from dataclasses import replace

import numpy as np
import pytest

from lfm3d import io, train
from lfm3d.experiments import cache, datasets, matchers
from lfm3d.experiments.scales import get_scale

SMOKE = get_scale("smoke")
LFM3D_NOCS = matchers.variant_by_name("LFM-3D NOCS (shoe)")


def key(scale, variant=LFM3D_NOCS) -> str:
    return matchers.variant_artefact(scale, variant).key


def test_key_follows_params_inputs_and_code(monkeypatch):
    a = cache.Artefact("smoke", "things", "a", {"x": 1}, code=("metrics",))
    assert a.key == cache.Artefact("smoke", "things", "a", {"x": 1}, code=("metrics",)).key
    assert a.key != cache.Artefact("smoke", "things", "a", {"x": 2}, code=("metrics",)).key
    parent = cache.Artefact("smoke", "inputs", "p", {"y": 1})
    child = cache.Artefact("smoke", "things", "a", {"x": 1}, (parent,), ("metrics",))
    other_parent = cache.Artefact("smoke", "inputs", "p", {"y": 2})
    assert child.key != cache.Artefact("smoke", "things", "a", {"x": 1}, (other_parent,), ("metrics",)).key
    real = io.source_fingerprint
    monkeypatch.setattr(io, "source_fingerprint", lambda *m: "edited" if m == ("metrics",) else real(*m))
    assert cache.Artefact("smoke", "things", "a", {"x": 1}, code=("metrics",)).key != a.key
    with pytest.raises(ValueError, match="no module"):
        real("no_such_module")


@pytest.mark.parametrize("change", [
    lambda S: replace(S, data=replace(S.data, train_pairs=S.data.train_pairs + 2)),       # the training pairs
    lambda S: replace(S, data=replace(S.data, image_size=S.data.image_size + 32)),        # the renders
    lambda S: replace(S, features=replace(S.features, extractor="aliked")),               # the extractor
    lambda S: replace(S, train=replace(S.train, max_keypoints=S.train.max_keypoints // 2)),  # the keypoint count
    lambda S: replace(S, signals=replace(S.signals, steps=S.signals.steps + 1)),          # the NOCS network
    lambda S: replace(S, train=replace(S.train, stage2_steps=S.train.stage2_steps + 1)),  # the schedule
], ids=["pairs", "renders", "extractor", "keypoints", "nocs-network", "schedule"])
def test_every_input_of_a_matcher_changes_its_key(change):
    assert key(change(SMOKE)) != key(SMOKE)
    assert key(replace(SMOKE)) == key(SMOKE)            # an equal recipe: the same model


def test_the_labelling_code_changes_the_features_key(monkeypatch):
    pairs = datasets.pairs_artefact(SMOKE, "train", ["shoe"])
    before = datasets.features_artefact(pairs, "sift", 64).key
    real = io.source_fingerprint
    monkeypatch.setattr(io, "source_fingerprint", lambda *m: "new rule" if m == ("groundtruth",) else real(*m))
    assert datasets.features_artefact(pairs, "sift", 64).key != before
    monkeypatch.undo()
    assert datasets.features_artefact(pairs, "sift", 64).key == before


def test_an_unchanged_recipe_reuses_the_model_and_a_changed_one_retrains(monkeypatch, tmp_path):
    """Real smoke training in a fresh runs/ folder: the same recipe is not trained twice; fewer
    training keypoints (new features, new signals at them) train a new model in a new folder."""
    monkeypatch.setenv("LFM3D_RUNS", str(tmp_path))
    first = matchers.ensure_variant(SMOKE, LFM3D_NOCS, progress=False)
    calls = []
    real = train.train_matcher

    def counting(*args, **kwargs):
        calls.append(args[2])
        return real(*args, **kwargs)

    monkeypatch.setattr(train, "train_matcher", counting)
    assert matchers.ensure_variant(SMOKE, LFM3D_NOCS, progress=False) == first and calls == []
    fewer = replace(SMOKE, train=replace(SMOKE.train, max_keypoints=SMOKE.train.max_keypoints // 2))
    second = matchers.ensure_variant(fewer, LFM3D_NOCS, progress=False)
    assert len(calls) == 1 and second != first and second.parent == calls[0]
    assert all(len(p["keypoints0"]) <= fewer.train.max_keypoints
               for p in matchers.variant_pairs(fewer, LFM3D_NOCS, progress=False))


def test_stored_test_features_give_the_records_of_extraction():
    """The stored features of a test split are the features `evaluate_pairs` extracts itself:
    the same records; a pair out of order is refused."""
    from lfm3d import evaluation
    from lfm3d.experiments import rows, tables

    methods = [rows.SIFT_MNN, rows.SIFT_RATIO]
    stored = tables.evaluate_split(SMOKE, "shoe", methods)
    pairs = datasets.eval_pairs(SMOKE, "shoe")
    fresh = evaluation.evaluate_pairs(pairs, methods, SMOKE.features.max_keypoints)
    keys = ("method", "pair", "rot_err", "n_matches", "predicted", "correct", "gt")
    assert [tuple(r[k] for k in keys) for r in stored] == [tuple(r[k] for k in keys) for r in fresh]
    features_of = datasets.eval_features(SMOKE, "shoe")
    with pytest.raises(ValueError, match="not in the same order"):
        features_of(0, pairs[1], "sift")


def test_an_interrupted_feature_extraction_resumes_at_the_missing_shard(monkeypatch, tmp_path):
    """Features are stored in shards: a lost shard is extracted again, and only its pairs."""
    monkeypatch.setenv("LFM3D_RUNS", str(tmp_path))
    monkeypatch.setattr(datasets, "FEATURES_PER_SHARD", 3)
    pairs = datasets.pairs_artefact(SMOKE, "train", ["shoe"])
    dataset = datasets.ensure_pairs(SMOKE, "train", ["shoe"], progress=False)
    first = datasets.ensure_features(pairs, dataset, "sift", 64, progress=False)
    assert len(first) == len(dataset) == 8
    calls = []
    real = datasets.featurepairs.feature_pair_from_rendered

    def counting(pair, *args):
        calls.append(pair["instance"])
        return real(pair, *args)

    monkeypatch.setattr(datasets.featurepairs, "feature_pair_from_rendered", counting)
    folder = datasets.features_artefact(pairs, "sift", 64).folder / "shards"
    (folder / sorted(p.name for p in folder.glob("*.npz"))[1]).unlink()
    again = datasets.ensure_features(pairs, dataset, "sift", 64, progress=False)
    assert len(calls) == 3
    for a, b in zip(first, again):
        assert a.keys() == b.keys() and all(np.array_equal(np.asarray(a[k]), np.asarray(b[k])) for k in a)


def test_stored_forward_is_keyed_by_weights_and_inputs(tmp_path, monkeypatch):
    """A matcher's forward is stored by content (experiments.methods.StoredForward): the same
    weights on the same inputs read the file instead of running, in another wrapper and another
    model object; changed weights (also changed in place), config, 3D signal or autocast find none; a
    corrupt file is recomputed. Truth: the model's own forward."""
    import torch
    from lfm3d.experiments.methods import StoredForward
    from lfm3d.featurepairs import collate_pairs, synthetic_pairs
    from lfm3d.matcher import Matcher, MatcherConfig

    def build(**kw):
        return Matcher(MatcherConfig(descriptor_dim=32, dim=32, layers=2, heads=2, keypoint_encoder=(16, 32),
                                     sinkhorn_iterations=20, signal_encoding="pe", **kw)).eval()

    def same(a, b):
        return all(a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]) for k in ("matches0", "matching_scores0"))

    torch.manual_seed(0)
    model = build()
    with torch.no_grad():
        model.signal_encoder.mlp[-1].weight.normal_(0, 0.5)       # a finetuned 3D branch
    batch = collate_pairs(synthetic_pairs(1, 48, 32, seed=1), torch.device("cpu"))
    with torch.no_grad():
        truth = model(batch)
    stored = StoredForward(model, tmp_path)
    assert same(stored(batch), truth)
    files = list(stored.folder.glob("*.npz"))
    assert len(files) == 1

    twin = build()                                                # same weights, another object
    twin.load_state_dict(model.state_dict())

    def not_again(batch):
        raise AssertionError("recomputed a stored forward")

    monkeypatch.setattr(twin, "forward", not_again)
    reader = StoredForward(twin, tmp_path)
    assert reader.folder == stored.folder
    assert same(reader(batch), truth)                             # read from disk, not run
    with pytest.raises(AssertionError, match="recomputed"):      # another signal: no file for it
        reader({**batch, "signal0": batch["signal0"] + 0.25})
    with pytest.raises(AssertionError, match="recomputed"), torch.autocast("cpu", torch.bfloat16):
        reader(batch)                                             # a bf16 forward is not the stored fp32 one
    with torch.no_grad():
        twin.signal_encoder.mlp[-1].weight.add_(1e-3)             # changed in place after wrapping
    with pytest.raises(AssertionError, match="recomputed"):
        reader(batch)
    assert reader.folder != stored.folder
    other = build(match_threshold=0.5)
    other.load_state_dict(model.state_dict())
    assert StoredForward(other, tmp_path).folder != stored.folder   # the config is in the key
    monkeypatch.undo()

    files[0].write_bytes(b"not an npz")                           # corrupt: recomputed and rewritten
    assert same(stored(batch), truth)
    rewritten = io.load_npz(files[0])
    assert np.array_equal(rewritten["matches0"], truth["matches0"].numpy())
    assert np.array_equal(rewritten["matching_scores0"], truth["matching_scores0"].numpy())


def test_the_scales_match_threshold_sets_which_matches_a_model_returns(tmp_path):
    """`methods.at_match_threshold`: a scale's evaluation threshold replaces the model's; its
    matches are the assignment's mutual matches above that probability (truth: mutual_matches
    on the model's own log-assignment), a superset of those at a higher threshold; a stored forward
    of the old threshold is not reused."""
    import dataclasses
    import torch
    from lfm3d.experiments.methods import StoredForward, at_match_threshold
    from lfm3d.experiments.scales import get_scale
    from lfm3d.featurepairs import collate_pairs, synthetic_pairs
    from lfm3d.matcher import Matcher, MatcherConfig, mutual_matches

    torch.manual_seed(0)
    config = MatcherConfig(descriptor_dim=32, dim=32, layers=2, heads=2, keypoint_encoder=(16, 32),
                           sinkhorn_iterations=20, match_threshold=0.5)
    model = Matcher(config).eval()
    batch = collate_pairs(synthetic_pairs(1, 48, 32, seed=1), torch.device("cpu"))
    with torch.no_grad():
        strict = model(batch)
    unchanged = at_match_threshold(get_scale("smoke"), model)         # smoke has no threshold of its own
    assert unchanged.config.match_threshold == 0.5
    stored = StoredForward(model, tmp_path)
    strict_folder = stored.folder
    loose = at_match_threshold(dataclasses.replace(get_scale("smoke"), match_threshold=1e-4), model)
    stored._rekey()                                                   # a stored strict forward is not reused
    assert stored.folder != strict_folder and stored.config.match_threshold == 1e-4
    with torch.no_grad():
        out = loose(batch)
    valid0, valid1 = (torch.ones(batch[f"keypoints{i}"].shape[:2], dtype=torch.bool) for i in "01")
    truth = mutual_matches(out["log_assignment"], 1e-4, valid0, valid1)[0]
    assert torch.equal(out["matches0"], truth)
    kept = strict["matches0"] >= 0
    assert torch.equal(out["matches0"][kept], strict["matches0"][kept])
    assert (out["matches0"] >= 0).sum() > kept.sum()
