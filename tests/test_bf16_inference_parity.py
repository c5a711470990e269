"""studies/bf16_inference_parity.py: its bf16 method runs the model under bf16 autocast and
neither reads nor writes the fp32 stored forwards, whose key stays the notebooks'; its
comparison counts flips and pairs as they are."""
import importlib.util
import sys

import numpy as np
import pytest
import torch

from lfm3d.experiments import methods
from lfm3d.experiments.cache import REPO_ROOT
from lfm3d.experiments.methods import StoredForward
from lfm3d.matcher import Matcher, MatcherConfig


@pytest.fixture(scope="module")
def study():
    sys.path.insert(0, str(REPO_ROOT / "studies"))
    spec = importlib.util.spec_from_file_location("bf16_inference_parity",
                                                  REPO_ROOT / "studies" / "bf16_inference_parity.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_bf16_method_runs_under_autocast_and_keeps_off_the_fp32_store(study, tmp_path, monkeypatch):
    monkeypatch.setenv("LFM3D_RUNS", str(tmp_path))
    torch.manual_seed(0)
    weights = Matcher(MatcherConfig(descriptor_dim=32, dim=32, layers=2, heads=2, keypoint_encoder=(16, 32),
                                    sinkhorn_iterations=20), pretrained=False).state_dict()
    dtypes = []                                  # (model, dtype of its first linear layer's output)

    def load(scale, name, seed=None, progress=True):   # the release model, as load_variant gives it
        model = Matcher(MatcherConfig(descriptor_dim=32, dim=32, layers=2, heads=2, keypoint_encoder=(16, 32),
                                      sinkhorn_iterations=20), pretrained=False)
        model.load_state_dict(weights)
        linear = next(m for m in model.modules() if isinstance(m, torch.nn.Linear))
        linear.register_forward_hook(lambda mod, args, out: dtypes.append((id(model), out.dtype)))
        return model.eval()

    monkeypatch.setattr(methods, "load_variant", load)
    monkeypatch.setattr(study, "load_variant", load)
    fp32, bf16 = study.parity_methods("smoke", "SG-Finetuned (shoe)", 0, "SG-Finetuned (shoe)")
    assert (fp32.name, bf16.name) == ("SG-Finetuned (shoe)", "SG-Finetuned (shoe) [bf16]")
    rng = np.random.default_rng(0)
    pair = {f"rgb{i}": np.zeros((64, 64, 3), np.uint8) for i in "01"}
    feats = [{"keypoints": rng.uniform(0, 64, (40, 2)).astype(np.float32),
              "scores": rng.uniform(size=40).astype(np.float32),
              "descriptors": rng.normal(size=(40, 32)).astype(np.float32)} for _ in "01"]

    m32, s32 = fp32.matcher(pair, *feats)
    store = tmp_path / "smoke" / "predictions"
    files = sorted(store.rglob("*.npz"))
    key = StoredForward(load("smoke", "x"), store).folder          # the notebooks' key, built apart
    assert len(files) == 1 and files[0].parent == key
    assert dtypes[-1][1] == torch.float32
    m16, s16 = bf16.matcher(pair, *feats)
    assert dtypes[-1][1] == torch.bfloat16 and dtypes[-1][0] != dtypes[0][0]   # another model, in bf16
    assert sorted(store.rglob("*.npz")) == files                   # nothing stored for bf16
    assert m16.shape == m32.shape and not np.array_equal(s16, s32)  # bf16 rounding moved the scores
    again, _ = study.parity_methods("smoke", "SG-Finetuned (shoe)", 0, "SG-Finetuned (shoe)")
    calls = len(dtypes)
    m, s = again.matcher(pair, *feats)                             # fp32 read back from its store
    assert len(dtypes) == calls and np.array_equal(m, m32) and np.array_equal(s, s32)


def test_the_parity_row_counts_flips_and_pairs_against_hand_counts(study):
    fp32 = [{"pair": k, "rot_err": e, "matches0": np.array([k, -1])}
            for k, e in enumerate([3.0, 8.0, 12.0, 14.0, 20.0, float("nan")])]
    bf16 = [{"pair": k, "rot_err": e, "matches0": np.array([k, -1 if k else 1])}
            for k, e in enumerate([3.5, 8.0, 12.0, 16.0, 20.0, 180.0])][::-1]
    row = study.parity_row(fp32, bf16)
    assert row["pairs"] == 6 and row["flips@15"] == 1          # pair 3 crosses 15 deg
    assert row["same_matches"] == 5                            # pair 0's second keypoint differs
    assert row["Acc@15"] == pytest.approx((400 / 6, 300 / 6)) and row["Acc@5"] == pytest.approx((100 / 6,) * 2)
    assert row["median_abs_diff"] == pytest.approx(0.0)      # |diffs| 0.5, 0, 0, 2, 0, 0 (NaN = 180)
    assert row["verdict"] == "within one pair"
    bf16[0]["rot_err"] = 100.0                                 # pair 5 is already a failure
    bf16[-1]["rot_err"] = 30.0                                 # pair 0: now two Acc@15 flips
    row = study.parity_row(fp32, bf16)
    assert row["flips@15"] == 2 and row["verdict"] == "not"
    with pytest.raises(ValueError, match="same pairs"):
        study.parity_row(fp32, bf16[1:])
