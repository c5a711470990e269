"""Release models: the committed cards and weights, and the write / load / check path on a
network trained here at smoke scale."""
import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import save

from lfm3d import io
from lfm3d.experiments import datasets, estimators, matchers, methods, models, release, results, tables
from lfm3d.experiments.rows import seed_row
from lfm3d.experiments.scales import MatcherReleaseScale, get_scale
from lfm3d.io import CorruptFileError
from lfm3d.matcher import Matcher
from lfm3d.signalnet import UNet
from lfm3d.signals import Oracle
from lfm3d.train import plateaued


def released_smoke():
    """The smoke preset with released signal networks."""
    S = get_scale("smoke")
    return dataclasses.replace(S, signals=dataclasses.replace(S.signals, released=True))


@pytest.mark.parametrize("name", sorted(release.NETWORKS))
def test_every_committed_card_matches_its_weights_and_architecture(name):
    assert get_scale("release").signals.released
    assert models.released(name), f"scale release loads {name} from models/, which has no card: run make train"
    card = models.read_card(name)                      # every field present, sha256 of the file
    assert card["sha256"] == models.sha256_file(models.weights_path(name))
    signal, cats = release.NETWORKS[name]
    assert card["architecture"] == json.loads(json.dumps(estimators.architecture("release", signal)))
    net = UNet(estimators.net_config("release", signal))
    models.load_model(name, net, estimators.architecture("release", signal))
    assert card["steps"] == card["curve"][-1]["step"] == card["recipe"]["train"]["steps"]
    assert card["commit"] and card["machine"] and card["wall_s"] > 0
    assert models.weights_path(name).stat().st_size == card["bytes"]


def check_matcher_card(name: str, variant, seed: int, scale, folder=None) -> dict:
    """The card of release matcher `name` in `folder` (default models/): weights (sha256, load),
    architecture, seed and steps as release recipe `scale` trains `variant`."""
    card = models.read_card(name, folder=folder)
    config = matchers.variant_config("release", variant)
    assert card["architecture"] == json.loads(json.dumps(dataclasses.asdict(config)))
    assert card["recipe"]["scale"] == "release"
    trained_as = scale.for_release_matcher(variant.name).matcher_release
    recipe = json.loads(json.dumps(dataclasses.asdict(trained_as)))
    assert recipe.pop("variant_recipes") == []       # always, as trained
    carded = dict(card["recipe"]["release"])
    assert carded.pop("variant_recipes", []) == carded.pop("variant_steps", []) == []   # (its name before)
    defaults = json.loads(json.dumps(dataclasses.asdict(MatcherReleaseScale())))
    assert {**{k: defaults[k] for k in recipe}, **carded} == recipe   # a field a card lacks came later: its default
    assert card["recipe"]["seed"] == seed and card["recipe"]["train"]["seed"] == seed
    assert card["recipe"]["train"]["steps"] == card["recipe"]["release"]["steps"] == trained_as.steps
    assert card["recipe"]["train"].get("patience", 0) == trained_as.patience
    assert card["recipe"]["train"].get("bf16", False) == trained_as.bf16
    assert card["steps"] == card["curve"][-1]["step"] <= trained_as.steps    # fewer: stopped at the plateau
    assert card["steps"] == trained_as.steps or plateaued(card["curve"], trained_as.patience)
    assert card["commit"] and card["machine"] and card["wall_s"] > 0 and card["train_loss"]
    # written in the smallest encoding within the tolerance it was chosen at (0.5 points: uncarded)
    assert card["dtype"] == release._smallest_encoding(card["precision"], tolerance=card.get("encoding_tolerance", 0.005))
    models.load_model(name, Matcher(config, pretrained=False), dataclasses.asdict(config),
                      methods.lightglue_base(config), folder=folder)
    return card


@pytest.mark.parametrize("name", sorted(release.MATCHERS))
def test_every_committed_matcher_card_matches_its_weights_and_recipe(name):
    variant, seed = release.MATCHERS[name]
    assert models.released(name), f"scale release loads {name} from models/, which has no card: run make train"
    check_matcher_card(name, variant, seed, get_scale("release"))
    methods.load_variant("release", variant.name, seed)   # as make figures loads it


@pytest.mark.parametrize("name", sorted(p.stem for p in models.next_dir().glob("*.json")))
def test_every_staged_matcher_card_matches_its_weights_and_the_next_recipe(name):
    """models/next/ (`release --next`): each card one of the next release's matchers, checked as
    the committed ones are, against the next recipe."""
    assert name in release.NEXT_MATCHERS, f"models/next/{name}.json is not a matcher of the next release"
    check_matcher_card(name, *release.NEXT_MATCHERS[name], release.NEXT_SCALE, models.next_dir())


def test_release_next_trains_into_models_next_and_refuses_what_it_does_not_stage(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("LFM3D_MODELS", str(tmp_path))
    now = get_scale("release").matcher_release          # a next release: the shoe 2D matcher longer
    planted = dataclasses.replace(now, variant_recipes=tuple(
        (n, r) for n, r in now.variant_recipes if n != "SG-Finetuned (shoe)") + (("SG-Finetuned (shoe)", (("steps", 3000),)),))
    assert release.next_matchers(now) == {}                 # the release itself: nothing to stage
    monkeypatch.setattr(release, "NEXT_MATCHERS", {})
    assert release.main(["--next", "--list"]) == 0 and "no next release is pending" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        release.main(["--next", "--only", "matcher-sg-finetuned-shoe-seed0"])
    monkeypatch.setattr(release, "NEXT_MATCHERS", release.next_matchers(planted))
    monkeypatch.setattr(release, "NEXT_SCALE", dataclasses.replace(get_scale("release"), matcher_release=planted))
    assert sorted(release.NEXT_MATCHERS) == ["matcher-sg-finetuned-shoe-seed0", "matcher-sg-finetuned-shoe-seed1"]
    calls = []
    monkeypatch.setattr(release, "release_matcher", lambda *a, **k: calls.append((a, k)) or {
        "curve": [{"step": 3000, "precision": 0.5, "recall": 0.2}], "steps": 3000, "dtype": "int4-delta", "bytes": 1})
    name = "matcher-sg-finetuned-shoe-seed0"
    assert release.main(["--next", "--only", name]) == 0
    (args, kwargs), = calls
    assert args == (release.NEXT_SCALE, *release.NEXT_MATCHERS[name])
    assert kwargs == {"folder": tmp_path / "next", "keep_current": True}
    assert "matcher-sg-finetuned-camera-seed0" not in release.NEXT_MATCHERS   # its recipe does not change
    for argv in (["--next", "--only", "matcher-sg-finetuned-camera-seed0"], ["--retrain-stale"],
                 ["--next", "--repack", "--only", "matcher-sg-finetuned-shoe-seed1"]):   # the last: not staged
        with pytest.raises(SystemExit):
            release.main(argv)
    (tmp_path / "next").mkdir()
    (tmp_path / "next" / f"{name}.json").write_text("{}")          # damaged: stale, kept until asked
    assert release.main(["--next", "--list", "--only", name]) == 0 and f"{name}: stale" in capsys.readouterr().out
    for argv in (["--next", "--only", name], ["--next", "--repack"], ["--next", "--repack", "--retrain-stale"]):
        with pytest.raises(SystemExit):                    # a stale one is neither trained on nor repacked
            release.main(argv)
    assert len(calls) == 1
    assert release.main(["--next", "--only", name, "--retrain-stale"]) == 0 and len(calls) == 2
    # --next --repack: the staged and current ones, in models/next/, against the next recipe
    repacked = []
    monkeypatch.setattr(release, "current_card", lambda *a, **k: {"current": True})
    monkeypatch.setattr(release, "repack_matcher", lambda *a, **k: repacked.append((a, k)) or {
        "dtype": "int4-delta", "bytes": 1, "precision": {}})
    assert release.main(["--next", "--repack"]) == 0
    assert repacked == [((release.NEXT_SCALE, *release.NEXT_MATCHERS[name]), {"folder": tmp_path / "next"})]


def test_a_release_matcher_is_written_with_its_card_and_loaded_by_seed(monkeypatch, tmp_path):
    """The release path at smoke size: trained on its own pair set, validated on held-out
    training-range instances, written with a card, loaded per training seed, and refused for a
    seed it was not trained with or into another architecture."""
    monkeypatch.setenv("LFM3D_MODELS", str(tmp_path / "models"))
    S = dataclasses.replace(get_scale("smoke"), matcher_release=MatcherReleaseScale(
        variants=("LFM-3D NOCS (shoe)",), seeds=(0, 1), instances=(100, 102), pairs=4, image_size=128, steps=3,
        from_models=True))
    variant = matchers.variant_by_name("LFM-3D NOCS (shoe)")
    fit, val = (datasets.ensure_pairs(S, split, ["shoe"], progress=False) for split in ("release-train", "val"))
    assert set(fit.column("instance")) <= {100, 101} and set(val.column("instance")) == {900}
    assert all(90 <= a <= 120 for a in val.column("angle"))
    shutil.rmtree(matchers.release_artefact(S, variant, 1).folder, ignore_errors=True)   # trained here
    card = release.release_matcher(S, variant, 1, progress=False)
    assert card["steps"] == 3 and [c["step"] for c in card["curve"]] == [0, 3] and card["recipe"]["seed"] == 1
    assert card["data"]["val_instance_range"] == [900, 901] and card["train_cpu_s"] > 0
    assert [s["from_step"] for s in card["sessions"]] == [0] and card["sessions"][0]["commit"] == card["commit"]
    one = methods.load_variant(S, variant.name, 1)
    trained = io.load_checkpoint(matchers.release_artefact(S, variant, 1).folder / "model.pt")["model"]
    for k, v in one.state_dict().items():      # as encoded (card["dtype"]), the trained weights
        assert torch.allclose(v, trained[k], atol=0 if card["dtype"] == "float32" else 1e-2), k
    assert set(card["precision"]) == set(models.ENCODINGS)
    if models.is_delta(card["dtype"]):
        assert card["base"]["sha256"] == methods.lightglue_base(matchers.variant_config(S, variant)).sha256
    assert card["encoding_tolerance"] == release.ENCODING_TOLERANCE
    # a committed fp16 file re-encoded (release --repack; every encoding passing at this
    # tolerance): each smaller encoding scored anew from the file (the card's planted score
    # replaced), the smallest written, the weights kept
    name = methods.release_name(variant, 1)
    planted = {"precision": 1.0, "recall": 1.0, "bytes": 1}
    models.save_model(name, one, {k: v for k, v in card.items() if k != "precision"} | {"precision": {
        **{e: card["precision"][e] for e in ("float32", "float16")}, "int4-delta": planted}}, "float16")
    monkeypatch.setattr(release, "ENCODING_TOLERANCE", 2.0)
    repacked = release.repack_matcher(S, variant, 1, progress=False)
    assert repacked["dtype"] == min((e for e in models.ENCODINGS if models.is_delta(e)),
                                    key=lambda e: repacked["precision"][e]["bytes"])
    assert repacked["repacked"]["from"] == "float16" and repacked["encoding_tolerance"] == 2.0
    assert set(repacked["precision"]) == set(models.ENCODINGS) and repacked["precision"]["int4-delta"] != planted
    assert all(repacked["precision"][e] == card["precision"][e] for e in ("float32", "float16"))  # kept
    monkeypatch.undo()
    monkeypatch.setenv("LFM3D_MODELS", str(tmp_path / "models"))
    for k, v in methods.load_variant(S, variant.name, 1).state_dict().items():
        assert torch.allclose(v, trained[k], atol=1e-2), k
    with pytest.raises(FileNotFoundError, match="make train"):
        methods.load_variant(S, variant.name, 0)            # seed 0 was never written
    # without from_models (the smoke preset) the same recipe trains on first use into runs/
    trained_here = methods.load_variant(dataclasses.replace(S, matcher_release=dataclasses.replace(
        S.matcher_release, from_models=False)), variant.name, 1)
    assert all(torch.equal(v, trained[k]) for k, v in trained_here.state_dict().items())
    with pytest.raises(ValueError, match="seeds"):
        methods.load_variant(S, variant.name, 2)
    wider = dataclasses.replace(S, matcher=dataclasses.replace(S.matcher, signal_gate=False))
    with pytest.raises(models.ModelMismatchError, match="signal_gate"):
        methods.load_variant(wider, variant.name, 1)
    longer = dataclasses.replace(S, matcher_release=dataclasses.replace(
        S.matcher_release, variant_recipes=((variant.name, (("steps", 4),)),)))   # a recipe of more steps: not this model
    with pytest.raises(models.ModelMismatchError, match="another recipe.*steps: 3 \\(card\\) vs 4 \\(scale\\)"):
        methods.load_variant(longer, variant.name, 1)
    card = release.release_matcher(longer, variant, 1, progress=False)      # trained anew at its own steps
    assert card["steps"] == card["recipe"]["release"]["steps"] == card["recipe"]["train"]["steps"] == 4
    assert card["data"]["matcher_key"] != matchers.release_artefact(S, variant, 1).key
    methods.load_variant(longer, variant.name, 1)
    # staged (release --next): kept while its recipe's key holds, even with runs/ gone; else retrained
    staged = models.next_dir()
    first = release.release_matcher(longer, variant, 1, progress=False, folder=staged, keep_current=True)
    assert models.released(methods.release_name(variant, 1), staged) and first["steps"] == 4
    shutil.rmtree(matchers.release_artefact(longer.for_release_matcher(variant.name), variant, 1).folder)
    monkeypatch.setattr(release, "train_recorded", lambda *a, **k: pytest.fail("retrained"))
    kept = release.release_matcher(longer, variant, 1, progress=False, folder=staged, keep_current=True)
    assert kept == json.loads(json.dumps(first)) and kept["sha256"] == models.sha256_file(
        models.weights_path(methods.release_name(variant, 1), staged))
    with pytest.raises(pytest.fail.Exception, match="retrained"):
        release.release_matcher(S, variant, 1, progress=False, folder=staged, keep_current=True)  # another key


def test_fig4_compares_each_training_seed_with_the_finetuned_model_of_its_own_seed(monkeypatch, tmp_path):
    monkeypatch.setenv("LFM3D_MODELS", str(tmp_path / "models"))
    ft, lfm = "SG-Finetuned (shoe)", "LFM-3D NOCS (shoe)"
    S = dataclasses.replace(get_scale("smoke"), matcher_release=MatcherReleaseScale(
        variants=(ft, lfm), seeds=(0, 1), instances=(100, 102), pairs=4, image_size=128, steps=2, from_models=True))
    for name in (ft, lfm):
        for seed in (0, 1):
            release.release_matcher(S, matchers.variant_by_name(name), seed, progress=False)
    a, b = (methods.load_variant(S, lfm, s).state_dict() for s in (0, 1))
    assert any(not torch.equal(a[k], b[k]) for k in a)        # two seeds, two models
    rows = {r["method"]: r for r in tables.fig4_experiment(S, n_boot=20)["shoe"]["rows"]}
    assert {seed_row(ft, 1), seed_row(lfm, 1)} <= set(rows) and seed_row("SG + NOCS (shoe)", 1) not in rows
    for name, ref in ((lfm, ft), (seed_row(lfm, 1), seed_row(ft, 1))):   # recall gain = own seed's difference
        assert rows[name]["max_recall"] - rows[name]["recall_gain"] == pytest.approx(rows[ref]["max_recall"])
    assert rows[seed_row(ft, 1)]["recall_gain"] == 0


def test_each_training_seed_is_compared_with_the_reference_of_its_own_seed():
    """Hand-made match records of 2 pairs x 4 ground-truth matches: the seed-0 reference finds
    1 match a pair (recall 25 %), its seed-1 twin and LFM-3D seed 1 find 3 (75 %)."""
    def record(method, pair, found):
        gt = np.arange(4)
        return {"method": method, "pair": pair, "instance": f"shoe/{pair}", "gt0": gt, "scores0": np.ones(4),
                "matches0": np.where(np.arange(4) < found, gt, -1)}
    ft, lfm = "SG-Finetuned (shoe)", "LFM-3D NOCS (shoe)"
    records = [record(m, p, k) for p in (0, 1) for m, k in
               ((ft, 1), (lfm, 2), (seed_row(ft, 1), 3), (seed_row(lfm, 1), 3))]
    rows = {r["method"]: r for r in tables.pr_summary_by_seed(records, ft, {1: [seed_row(ft, 1), seed_row(lfm, 1)]},
                                                              n_boot=10)["rows"]}
    assert rows[lfm]["recall_gain"] == pytest.approx(25.0)           # 50 - 25
    assert rows[seed_row(lfm, 1)]["recall_gain"] == pytest.approx(0.0)   # 75 - 75, not 75 - 25
    assert rows[seed_row(lfm, 1)]["max_recall"] == pytest.approx(75.0) and len(rows) == 4


class TwoLayers(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.pretrained, self.new = torch.nn.Linear(3, 2), torch.nn.Linear(3, 1)


def test_int8_delta_stores_the_difference_from_the_base_within_half_a_step_per_row(monkeypatch, tmp_path):
    """A planted finetuning: row 0 of the weight moved by (0.127, -0.0635, 0), row 1 by
    (0, 0, -0.0254): scales 0.001 and 0.0002 a step, so the second entry of row 0 (-63.5 steps)
    is rounded to -64 steps (error 0.0005 = half a step) and the rest is exact."""
    monkeypatch.setenv("LFM3D_MODELS", str(tmp_path))
    torch.manual_seed(0)
    module = TwoLayers()
    base = models.Base({k: v.clone() for k, v in module.state_dict().items() if k.startswith("pretrained.")},
                       "a planted base", "ab" * 32)
    delta = torch.tensor([[0.127, -0.0635, 0.0], [0.0, 0.0, -0.0254]])
    with torch.no_grad():
        module.pretrained.weight += delta
    tensors = models.encode_state(module, "int8-delta", base)
    assert tensors["pretrained.weight@delta_int8"].dtype == torch.int8
    assert tensors["pretrained.weight@delta_int8"].tolist() == [[127, -64, 0], [0, 0, -127]]
    assert torch.allclose(tensors["pretrained.weight@delta_scale"], torch.tensor([0.001, 0.0002]))
    assert tensors["pretrained.bias"].dtype == tensors["new.weight"].dtype == torch.float16   # not matrices of the base
    back = models.round_trip(module, "int8-delta", base)
    error = (back["pretrained.weight"] - module.pretrained.weight.detach()).abs()
    assert error[0, 1] == pytest.approx(0.0005, abs=1e-6) and error.flatten()[[0, 2, 3, 4, 5]].max() < 1e-6
    assert torch.equal(back["new.weight"], module.new.weight.detach().half().float())
    with pytest.raises(ValueError, match="base"):
        models.encode_state(module, "int8-delta")
    with pytest.raises(ValueError, match="not given"):
        models.decode_state(tensors)
    nothing = models.Base({}, "an empty base", "ef" * 32)
    with pytest.raises(ValueError, match="nothing to store as a difference"):
        models.encode_state(module, "int8-delta", nothing)
    with pytest.raises(CorruptFileError, match="row scales"):
        models.decode_state({k: v for k, v in tensors.items() if not k.endswith("@delta_scale")}, base)

    card = {k: None for k in models.CARD_KEYS} | {"architecture": {"width": 3}}
    written = models.save_model("planted", module, card, "int8-delta", base)
    assert written["dtype"] == "int8-delta" and written["base"] == {"source": "a planted base", "sha256": "ab" * 32}
    loaded = TwoLayers()
    models.load_model("planted", loaded, {"width": 3}, base)
    assert torch.equal(loaded.state_dict()["pretrained.weight"], back["pretrained.weight"])
    with pytest.raises(models.ModelMismatchError, match="difference from a planted base.*none was given"):
        models.load_model("planted", TwoLayers(), {"width": 3})
    other = models.Base(base.state, "another wheel", "cd" * 32)
    with pytest.raises(models.ModelMismatchError, match="another wheel has sha256 cdcd"):
        models.load_model("planted", TwoLayers(), {"width": 3}, other)


class Wide(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.pretrained, self.small = torch.nn.Linear(80, 96), torch.nn.Linear(4, 3)


def test_int4_packs_two_values_a_byte_within_half_a_step_per_row(monkeypatch, tmp_path):
    """A planted difference of a 2 x 3 matrix (odd columns: one pad value a row): row 0 moved by
    (0.7, -0.3, 0) (scale 0.1: steps 7, -3, 0), row 1 by (0, 0, -0.07) (scale 0.01: 0, 0, -7),
    plus 0.004 everywhere (rounded off, at most half a step): bytes low nibble + 16 high, each
    value + 8, the pad 0 -> 8."""
    monkeypatch.setenv("LFM3D_MODELS", str(tmp_path))
    torch.manual_seed(0)
    module = TwoLayers()
    base = models.Base({k: v.clone() for k, v in module.state_dict().items() if k.startswith("pretrained.")},
                       "a planted base", "ab" * 32)
    with torch.no_grad():
        module.pretrained.weight += torch.tensor([[0.7, -0.3, 0.0], [0.0, 0.0, -0.07]])
    tensors = models.encode_state(module, "int4-delta", base)
    q = tensors["pretrained.weight@delta_int4"]
    assert q.dtype == torch.uint8 and q.tolist() == [[15 + 16 * 5, 8 + 16 * 8], [8 + 16 * 8, 1 + 16 * 8]]
    assert torch.allclose(tensors["pretrained.weight@delta_scale"], torch.tensor([0.1, 0.01]))
    with torch.no_grad():
        module.pretrained.weight += 0.004
    tensors = models.encode_state(module, "int4-delta", base)
    step = tensors["pretrained.weight@delta_scale"][:, None]
    back = models.round_trip(module, "int4-delta", base)
    error = (back["pretrained.weight"] - module.pretrained.weight.detach()).abs()
    assert (error <= step / 2 + 1e-6).all() and error.max() > 1e-3      # rounded, within half a step
    assert torch.equal(back["new.weight"], module.new.weight.detach().half().float())
    with pytest.raises(CorruptFileError, match="must be torch.uint8"):
        models.decode_state({**tensors, "pretrained.weight@delta_int4": q.to(torch.int8)}, base)
    with pytest.raises(CorruptFileError, match="belongs to pretrained.weight@delta_int8 or pretrained.weight@delta_int4"):
        models.decode_state({k: v for k, v in tensors.items() if k != "pretrained.weight@delta_int4"}, base)
    wider = models.Base({**base.state, "pretrained.weight": torch.zeros(2, 5)}, "a wider base", "ab" * 32)
    with pytest.raises(models.ModelMismatchError, match=r"pretrained.weight: its difference has shape \(2, 2\) "
                                                        r"\(packed two a byte\).*\(stored as \(2, 3\)\)"):
        models.decode_state(tensors, wider)
    # bytes the encoder never writes: a nibble 0 (-8), the odd column's pad other than 8
    for byte in (0x50, 0x18):
        damaged = q.clone()
        damaged[0, 0 if byte == 0x50 else 1] = byte
        with pytest.raises(CorruptFileError, match="never written with"):
            models.decode_state({**tensors, "pretrained.weight@delta_int4": damaged}, base)
    # one key in two forms: an int8 and an int4 difference, or the plain weight beside its difference
    int8 = models.encode_state(module, "int8-delta", base)
    for extra in ({"pretrained.weight@delta_int8": int8["pretrained.weight@delta_int8"]},
                  {"pretrained.weight": module.pretrained.weight.detach().half()}):
        with pytest.raises(CorruptFileError, match="pretrained.weight: stored in more than one form"):
            models.decode_state({**tensors, **extra}, base)


def test_a_low_rank_delta_keeps_the_singular_directions_that_hold_the_energy(monkeypatch, tmp_path):
    """A planted difference D = sum_i s_i u_i v_i^T (orthonormal u, v; 96 x 80) with s_i = 4 for
    i < 8 and 1 for 8 <= i < 40 (energy 8 16 + 32 = 160): 90 % (144) needs all eight 4s and
    sixteen 1s (rank 24, tail sqrt(16)), 95 % (152) rank 32 (tail sqrt(8)), 99 % (158.4) rank 39,
    even 40, whose int4 factors, (40 / 2 + 4) (96 + 80) bytes, would not be smaller than the full
    int4 difference (96 40 + 4 96): kept in full. Any rank-r matrix is at least the tail away
    (Eckart-Young), and the factors' int4 rounding at most a derived bound from the truncation."""
    monkeypatch.setenv("LFM3D_MODELS", str(tmp_path))
    torch.manual_seed(0)
    module = Wide()
    base = models.Base({k: v.clone() for k, v in module.state_dict().items()}, "a planted base", "ab" * 32)
    u, _ = torch.linalg.qr(torch.randn(96, 80, dtype=torch.float64))
    v, _ = torch.linalg.qr(torch.randn(80, 80, dtype=torch.float64))
    s = torch.cat([torch.full((8,), 4.0), torch.ones(32), torch.zeros(40)]).double()
    with torch.no_grad():
        module.pretrained.weight += ((u * s) @ v.T).float()
        module.small.weight += 0.01
    assert [models.kept_rank(s, e) for e in (0.9, 0.95, 0.99, 1.0)] == [24, 32, 39, 40]
    assert models.kept_rank(torch.zeros(5), 0.9) == 1
    moved = module.pretrained.weight.detach().double()
    for encoding, rank in (("int4-delta-energy90", 24), ("int4-delta-energy95", 32)):
        tensors = models.encode_state(module, encoding, base)
        assert tensors["pretrained.weight@lowrank_a"].shape == (96, rank // 2)
        assert tensors["pretrained.weight@lowrank_b"].shape == (80, rank // 2)
        assert tensors["pretrained.weight@lowrank_a"].dtype == torch.uint8
        assert "small.weight@delta_int4" in tensors and "small.weight@lowrank_a" not in tensors
        back = models.round_trip(module, encoding, base)["pretrained.weight"].double()
        tail = float(torch.sqrt((s[rank:] ** 2).sum()))
        truncated = base.state["pretrained.weight"].double() + (u[:, :rank] * s[:rank]) @ v[:, :rank].T
        # the int4 rounding of a = U sqrt(S), b = V sqrt(S) (spectral norms sqrt(s_0)): at most
        # half a step an entry, so |da|_F <= sqrt(rank sum(scale_a^2)) / 2, and |a b^T - a' b'^T|_F <=
        # (|da|_F + |db|_F) sqrt(s_0) + |da|_F |db|_F
        scales = [tensors[f"pretrained.weight@lowrank_{f}_scale"].double() for f in "ab"]
        da, db = (0.5 * float(torch.sqrt(rank * (x ** 2).sum())) for x in scales)
        bound = (da + db) * float(s[0].sqrt()) + da * db
        rounding = float(torch.linalg.norm(back - truncated))
        assert rounding <= bound, encoding
        assert tail - 1e-4 <= float(torch.linalg.norm(back - moved)) <= tail + rounding + 1e-4, encoding
    wide = models.encode_state(module, "int4-delta-energy99", base)
    assert "pretrained.weight@delta_int4" in wide and "pretrained.weight@lowrank_a" not in wide
    frozen = Wide()                                     # no difference at all: zero factors, the base back
    frozen.load_state_dict(base.state)
    back = models.round_trip(frozen, "int4-delta-energy90", base)
    assert models.encode_state(frozen, "int4-delta-energy90", base)["pretrained.weight@lowrank_a"].shape == (96, 1)
    assert torch.equal(back["pretrained.weight"], base.state["pretrained.weight"])

    card = {k: None for k in models.CARD_KEYS} | {"architecture": {"width": 80}}
    sizes = {e: models.save_model(e, module, card, e, base)["bytes"] for e in ("int8-delta", "int4-delta-energy90")}
    assert sizes["int4-delta-energy90"] < 0.45 * sizes["int8-delta"]   # (12 + 4) (96 + 80) bytes of factors vs 96 80
    written = models.read_card("int4-delta-energy90")
    assert written["dtype"] == "int4-delta-energy90" and written["base"]["sha256"] == "ab" * 32
    loaded = Wide()
    models.load_model("int4-delta-energy90", loaded, {"width": 80}, base)
    assert torch.equal(loaded.state_dict()["pretrained.weight"],
                       models.round_trip(module, "int4-delta-energy90", base)["pretrained.weight"])
    with pytest.raises(models.ModelMismatchError, match="none was given"):
        models.load_model("int4-delta-energy90", Wide(), {"width": 80})
    tensors = models.encode_state(module, "int4-delta-energy90", base)
    with pytest.raises(CorruptFileError, match="second factor"):
        models.decode_state({k: t for k, t in tensors.items() if "@lowrank_b" not in k}, base)
    with pytest.raises(CorruptFileError, match="@lowrank_a: its quantized difference has no row scales"):
        models.decode_state({k: t for k, t in tensors.items() if k != "pretrained.weight@lowrank_a_scale"}, base)
    with pytest.raises(CorruptFileError, match="which the file lacks"):
        models.decode_state({k: t for k, t in tensors.items() if k != "pretrained.weight@lowrank_a"}, base)
    with pytest.raises(CorruptFileError, match="factors are torch.uint8 and torch.int8, written as one"):
        b = tensors["pretrained.weight@lowrank_b"]
        models.decode_state({**tensors, "pretrained.weight@lowrank_b": torch.cat([b, b], 1).view(torch.int8)}, base)
    with pytest.raises(CorruptFileError, match="must be torch.int8 or torch.uint8"):
        models.decode_state({**tensors, "pretrained.weight@lowrank_a": tensors["pretrained.weight@lowrank_a"].float()},
                            base)
    other = models.Base({**base.state, "pretrained.weight": torch.zeros(96, 40)}, "a narrower base", "ab" * 32)
    with pytest.raises(models.ModelMismatchError, match="low-rank difference"):
        models.decode_state(tensors, other)


def test_the_smallest_encoding_at_most_one_point_below_fp32_is_chosen():
    def s(p, r, nbytes):
        return {"precision": p, "recall": r, "bytes": nbytes}
    fp32 = s(0.40, 0.10, 400)
    assert release.ENCODING_TOLERANCE == 0.01
    assert release._smallest_encoding({"float32": fp32, "float16": s(0.401, 0.10, 200),
                                       "int8-delta": s(0.391, 0.09, 100)}) == "int8-delta"  # 0.9, 1.0 below
    assert release._smallest_encoding({"float32": fp32, "float16": s(0.401, 0.10, 200),
                                       "int8-delta": s(0.389, 0.10, 100)}) == "float16"   # 1.1 points below
    assert release._smallest_encoding({"float32": fp32, "float16": s(0.40, 0.10, 200),
                                       "int8-delta": s(0.40, 0.089, 100)}) == "float16"   # recall too
    assert release._smallest_encoding({"float32": fp32, "int8-delta": s(0.43, 0.12, 100),
                                       "int4-delta": s(0.40, 0.10, 60)}) == "int4-delta"  # higher scores pass
    assert release._smallest_encoding({"float32": fp32, "float16": s(0.40, 0.085, 200)}) == "float32"
    # fewest bytes wins, whatever the order of ENCODINGS; an entry without bytes is no candidate
    assert release._smallest_encoding({"float32": fp32, "int4-delta-energy90": s(0.40, 0.10, 90),
                                       "int4-delta-energy99": s(0.40, 0.10, 50), "int4-delta": {
                                           "precision": 0.4, "recall": 0.1}}) == "int4-delta-energy99"
    # a repack scores against its card's fp32 (the file holds another encoding)
    assert release._smallest_encoding({"int8-delta": s(0.40, 0.10, 100), "int4-delta": s(0.385, 0.10, 60)},
                                      fp32) == "int8-delta"
    nan = s(float("nan"), 0.0, 400)                    # nothing predicted: NaN precision passes only against NaN
    assert release._smallest_encoding({"float32": nan, "float16": {**nan, "bytes": 200},
                                       "int8-delta": s(0.5, 0.0, 100)}) == "float16"
    assert release._smallest_encoding({"float32": fp32, "float16": {**nan, "bytes": 200}}) == "float32"


def test_one_seed_variants_are_released_for_the_first_seed_only():
    r = MatcherReleaseScale(variants=("SG-Finetuned (shoe)",), seeds=(0, 1), one_seed_variants=("SG-Finetuned (camera)",))
    assert r.releases() == (("SG-Finetuned (shoe)", 0), ("SG-Finetuned (shoe)", 1), ("SG-Finetuned (camera)", 0))
    assert r.seeds_of("SG-Finetuned (generic)") == ()
    S = dataclasses.replace(get_scale("smoke"), matcher_release=r)
    assert methods.release_seed(S, "SG-Finetuned (camera)", None) == 0
    with pytest.raises(ValueError, match=r"training seeds \(0,\), not 1"):
        methods.release_seed(S, "SG-Finetuned (camera)", 1)
    with pytest.raises(ValueError, match="both"):
        MatcherReleaseScale(variants=("SG-Finetuned (shoe)",), one_seed_variants=("SG-Finetuned (shoe)",))
    every = {n for n, _ in get_scale("release").matcher_release.releases()}
    assert every == {v.name for v in matchers.all_variants()}      # release trains every variant of the tables


def test_variant_recipes_train_and_key_a_release_matcher_by_its_own_recipe():
    """A variant of `variant_recipes` is trained, keyed and described by its own recipe (steps,
    pair set, bf16, patience); the others keep the recipe's, and so keep their artefacts (no
    retraining of what is unchanged)."""
    S = get_scale("smoke")
    long, short = "LFM-3D NOCS (shoe)", "SG-Finetuned (shoe)"
    own = (("steps", 7), ("instances", (100, 104)), ("pairs", 6), ("bf16", True), ("patience", 2))
    r = MatcherReleaseScale(variants=(short, long), steps=3, variant_recipes=((long, own),))
    L = dataclasses.replace(S, matcher_release=r)
    assert (r.steps_of(long), r.steps_of(short)) == (7, 3)
    cfg = matchers.release_training_config(L.for_release_matcher(long), 1)
    assert (cfg.steps, cfg.bf16, cfg.patience) == (7, True, 2)
    cfg = matchers.release_training_config(L.for_release_matcher(short), 1)
    assert (cfg.steps, cfg.bf16, cfg.patience) == (3, False, 0)
    pairs = datasets.pair_config(L.for_release_matcher(long), "release-train", ["shoe"])
    assert pairs.instances == (100, 101, 102, 103) and pairs.n_pairs == 6
    as_if_all = dataclasses.replace(S, matcher_release=dataclasses.replace(r, variant_recipes=(), **dict(own)))
    as_before = dataclasses.replace(S, matcher_release=dataclasses.replace(r, variant_recipes=()))
    for name, same in ((long, as_if_all), (short, as_before)):
        variant = matchers.variant_by_name(name)
        assert matchers.release_artefact(L.for_release_matcher(name), variant, 1).key == \
            matchers.release_artefact(same, variant, 1).key
    assert "3 steps (up to 7, instances (100, 104), pairs 6, bf16 True, patience 2: LFM-3D NOCS (shoe))" in \
        results.results_header(L, 0)
    with pytest.raises(ValueError, match="not released"):
        MatcherReleaseScale(variants=(short,), variant_recipes=((long, (("steps", 7),)),))
    with pytest.raises(ValueError, match="not recipe fields"):
        MatcherReleaseScale(variants=(short,), variant_recipes=((short, (("seeds", (3,)),)),))


def test_the_next_release_retrains_the_shoe_matchers_on_four_times_the_pairs():
    """What `release --next` stages: the seven shoe matchers, 8192 pairs of 256 instances, bf16,
    stopped at the plateau; the camera and generic ones unchanged (not staged)."""
    shoe = {"SG-Finetuned (shoe)", "SG + NOCS (shoe)", "LFM-3D NOCS (shoe)", "LFM-3D NOCS (shoe, rendered NOCS)"}
    assert {v.name for v, _ in release.NEXT_MATCHERS.values()} == shoe and len(release.NEXT_MATCHERS) == 7
    S = release.NEXT_SCALE.for_release_matcher("LFM-3D NOCS (shoe)")
    r = S.matcher_release
    assert r.pairs >= 4 * get_scale("release").matcher_release.pairs and r.instances[1] - r.instances[0] >= 256
    assert r.instances[1] <= S.train.val_instances[0]          # no validation instance among them
    assert r.bf16 and r.patience > 0
    assert matchers.release_training_config(S, 0).patience == r.patience


def test_all_released_weights_stay_under_60_mb():
    """The release make figures loads, the one it will load once models/next/ is promoted
    (each staged model replacing its namesake), and both together as committed."""
    now = {p.name: p.stat().st_size for p in models.models_dir().glob("*.safetensors")}
    staged = {p.name: p.stat().st_size for p in models.next_dir().glob("*.safetensors")}
    assert models.BUDGET_BYTES == 60e6 and sum((now | staged).values()) <= 60e6
    assert sum(now.values()) + sum(staged.values()) == models.committed_bytes() <= 60e6   # all at once


def test_a_model_that_would_break_the_budget_is_not_written(monkeypatch, tmp_path):
    """save_model refuses (BudgetError, nothing written) a file that would take models/ and
    models/next/ together over BUDGET_BYTES; the file it overwrites is not counted, nor a folder
    that is not committed."""
    monkeypatch.setenv("LFM3D_MODELS", str(tmp_path / "models"))
    net = torch.nn.Linear(10, 10)               # 110 fp32 values: 440 bytes of tensors
    card = {k: 0 for k in models.CARD_KEYS}
    size = len(save(models.encode_state(net, "float32")))
    monkeypatch.setattr(models, "BUDGET_BYTES", 1000 + size)
    models.save_model("a", net, card)                              # no models/next/ yet
    models.next_dir().mkdir()
    (models.next_dir() / "other.safetensors").write_bytes(b"x" * 1000)
    models.save_model("a", net, card)                              # exactly at the budget, overwriting itself
    assert models.committed_bytes() == 1000 + size
    with pytest.raises(models.BudgetError, match="over the .* MB budget: not written"):
        models.save_model("b", net, card, folder=models.next_dir())
    assert not models.weights_path("b", models.next_dir()).exists() and not models.released("b", models.next_dir())
    models.save_model("b", net, card, folder=tmp_path / "elsewhere")   # not committed: not counted
    assert models.committed_bytes() == 1000 + size
    monkeypatch.setattr(models, "BUDGET_BYTES", 1000)                  # over it already: a file may shrink
    models.save_model("a", net, card, "float16")
    with pytest.raises(models.BudgetError):
        models.save_model("a", net, card)                              # but not grow back


def test_a_released_network_loads_predicts_as_trained_and_fails_clearly_when_damaged(monkeypatch, tmp_path):
    monkeypatch.setenv("LFM3D_RUNS", str(tmp_path / "runs"))
    monkeypatch.setenv("LFM3D_MODELS", str(tmp_path / "models"))
    S, R = get_scale("smoke"), released_smoke()
    with pytest.raises(FileNotFoundError, match="make train"):
        estimators.ensure_nocs_net(R, progress=False)
    trained = estimators.ensure_nocs_net(S, progress=False)
    card = release.release_network(S, "nocs", ["shoe"])
    assert set(models.CARD_KEYS) <= set(card) and card["steps"] == S.signals.steps
    assert card["precision"]["val_cm_float32"] == pytest.approx(card["curve"][-1]["val_cm"], abs=1e-6)

    nocs_folder = estimators.training_artefact(S, "nocs", ["shoe"]).folder
    with pytest.raises(ValueError, match="holds another network.*signal: nocs \\(folder\\) vs inverse_depth"):
        release.release_network(S, "inverse_depth", ["shoe"], folder=nocs_folder)
    loaded = estimators.ensure_nocs_net(R, progress=False)
    for k, v in trained.net.state_dict().items():       # fp16 or fp32: the trained weights
        tol = 1e-3 * max(1.0, float(v.abs().max())) if card["dtype"] == "float16" else 0
        assert torch.allclose(loaded.net.state_dict()[k].float(), v.float(), atol=tol), k
    assert estimators.network_artefact(R, "nocs", ["shoe"]).params == {"sha256": card["sha256"]}
    assert estimators.network_log(R, "nocs", ["shoe"])["curve"] == card["curve"]
    assert estimators.mean_nocs_baseline(R).value == pytest.approx(tuple(card["mean_target"]))
    rgb = np.full((32, 32, 3), 120, np.uint8)
    mask = np.zeros((32, 32), bool)
    mask[8:24, 8:24] = True
    assert np.isfinite(loaded({"rgb": rgb, "mask": mask})[0]).all()

    other = dataclasses.replace(R, signals=dataclasses.replace(R.signals, nocs_width=8))
    with pytest.raises(models.ModelMismatchError, match=r"width: 4 \(card\) vs 8 \(code\)"):
        estimators.ensure_nocs_net(other, progress=False)
    weights = models.weights_path("nocs-shoe")
    weights.write_bytes(weights.read_bytes()[:-8] + b"\0" * 8)
    with pytest.raises(CorruptFileError, match="sha256.*damaged, replaced"):
        estimators.ensure_nocs_net(R, progress=False)
    weights.unlink()
    with pytest.raises(CorruptFileError, match="missing"):
        estimators.ensure_nocs_net(R, progress=False)


def test_oracles_need_no_released_model():
    assert isinstance(estimators.make_source("oracle_nocs", released_smoke()), Oracle)


def test_run_facts_need_the_run_they_describe(capsys):
    with pytest.raises(SystemExit) as e:
        release.main(["--commit", "abc"])
    assert e.value.code == 2 and "--from" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        release.main(["--from", "runs/x"])                    # --from needs exactly one --only
