import math
import warnings

import pytest
import torch

from lfm3d.featurepairs import collate_pairs, synthetic_pairs
from lfm3d.io import wheel_file
from lfm3d.train import assignment_nll
from lfm3d.matcher import (LIGHTGLUE_WEIGHTS, CheckpointMismatchError, LightGlueAttention, Matcher, MatcherConfig,
                           autocast, lightglue_config, native_bf16,
                           load_matcher_state, load_superglue_weights, log_optimal_transport, positional_encoding)

torch.set_num_threads(1)

SMALL = dict(descriptor_dim=32, dim=32, layers=2, heads=2, keypoint_encoder=(16, 32), sinkhorn_iterations=30)


def superglue(**kw) -> Matcher:
    torch.manual_seed(0)
    return Matcher(MatcherConfig(**{**SMALL, **kw})).eval()


def activate_3d(model: Matcher) -> Matcher:
    """Give the zero-initialized last layer of MLP_3D random weights, so the branch matters."""
    torch.manual_seed(1)
    with torch.no_grad():
        model.signal_encoder.mlp[-1].weight.normal_(0, 0.3)
    return model


def batch(count=2, keypoints=40, descriptor_dim=32, seed=0, **kw):
    return collate_pairs(synthetic_pairs(count, keypoints, descriptor_dim, seed=seed, **kw))


def strip(b):
    """Drop the masks of an unpadded batch (all keypoints real)."""
    return {k: v for k, v in b.items() if not k.startswith("keypoint_mask")}


# --- Sinkhorn -------------------------------------------------------------------------------

def test_sinkhorn_marginals_match_closed_form_with_padding():
    torch.manual_seed(0)
    scores = torch.randn(3, 7, 9) * 3
    valid0 = torch.tensor([[True] * 7, [True] * 4 + [False] * 3, [True] * 5 + [False] * 2])
    valid1 = torch.tensor([[True] * 9, [True] * 9, [True] * 2 + [False] * 7])
    z = log_optimal_transport(scores, torch.tensor(0.7), 500, valid0, valid1)
    p = z.exp()
    for b in range(3):
        m, n = int(valid0[b].sum()), int(valid1[b].sum())
        # prescribed (times m + n): 1 per real keypoint, n / m for the dustbin row / column, 0 at padding
        rows = torch.tensor([1.0] * m + [0.0] * (7 - m) + [n])
        cols = torch.tensor([1.0] * n + [0.0] * (9 - n) + [m])
        assert torch.allclose(p[b].sum(1), rows, atol=1e-4)
        assert torch.allclose(p[b].sum(0), cols, atol=1e-4)
    assert torch.isneginf(z[1, 4:7, :]).all() and torch.isneginf(z[2, :, 2:9]).all()


def textbook_sinkhorn(scores, alpha, iterations):
    """SuperGlue's log-domain loop with torch.logsumexp, one unpadded pair at a time."""
    b, m, n = scores.shape
    couplings = torch.cat([torch.cat([scores, alpha.expand(b, m, 1)], -1),
                           torch.cat([alpha.expand(b, 1, n), alpha.expand(b, 1, 1)], -1)], 1)
    norm = -math.log(m + n)
    log_mu = scores.new_tensor([norm] * m + [math.log(n) + norm])[None]
    log_nu = scores.new_tensor([norm] * n + [math.log(m) + norm])[None]
    u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
    for _ in range(iterations):
        u = log_mu - torch.logsumexp(couplings + v[:, None, :], dim=2)
        v = log_nu - torch.logsumexp(couplings + u[:, :, None], dim=1)
    return couplings + u[:, :, None] + v[:, None, :] - norm


def test_sinkhorn_equals_the_textbook_log_domain_loop_and_has_finite_gradients_with_padding():
    torch.manual_seed(1)
    scores = (torch.randn(2, 6, 8) * 8).requires_grad_()
    valid0 = torch.tensor([[True] * 6, [True] * 3 + [False] * 3])
    valid1 = torch.tensor([[True] * 8, [True] * 5 + [False] * 3])
    z = log_optimal_transport(scores, torch.tensor(0.3), 25, valid0, valid1)
    for b, (m, n) in enumerate([(6, 8), (3, 5)]):
        ref = textbook_sinkhorn(scores[b:b + 1, :m, :n].detach().double(), torch.tensor(0.3).double(), 25)[0]
        ours = z[b][torch.cat([torch.arange(m), torch.tensor([6])])][:, torch.cat([torch.arange(n), torch.tensor([8])])]
        assert torch.allclose(ours.double(), ref, atol=1e-4)
    grad, = torch.autograd.grad(z[torch.isfinite(z)].sum(), scores)
    assert torch.isfinite(grad).all() and (grad[1, 3:] == 0).all() and (grad[1, :, 5:] == 0).all()


def test_sinkhorn_without_keypoints_on_one_side_puts_everything_in_the_dustbin():
    scores = torch.randn(1, 4, 3)
    z = log_optimal_transport(scores, torch.tensor(1.0), 50, torch.ones(1, 4, dtype=torch.bool),
                              torch.zeros(1, 3, dtype=torch.bool))
    assert not z.isnan().any()
    assert torch.allclose(z[0, :4, 3].exp(), torch.ones(4), atol=1e-5)


# --- positional encoding ----------------------------------------------------------------------

def test_positional_encoding_equals_the_nerf_formula():
    n = torch.tensor([[0.25, 0.5, 0.9], [0.0, 1.0, 0.125]])
    pe = positional_encoding(n, 10)
    assert pe.shape == (2, 3 * 21)
    expected = [n]
    for k in range(10):
        expected += [torch.sin(2.0 ** k * math.pi * n), torch.cos(2.0 ** k * math.pi * n)]
    assert torch.allclose(pe, torch.cat(expected, -1), atol=1e-6)
    # hand values: sin(pi/4), cos(pi/4) for n = 0.25 at k = 0; sin(2 pi 0.25) = 1 at k = 1
    assert math.isclose(pe[0, 3], math.sqrt(0.5), rel_tol=1e-6)
    assert math.isclose(pe[0, 6], math.sqrt(0.5), rel_tol=1e-6)
    assert math.isclose(pe[0, 9], 1.0, rel_tol=1e-6)


# --- equivariance and padding --------------------------------------------------------------

def permute_side1(b, perm):
    out = dict(b)
    for key in ("keypoints1", "descriptors1", "scores1", "signal1", "gt_matches1"):
        out[key] = b[key][:, perm]
    return out


@pytest.mark.parametrize("backbone", ["superglue", "lightglue"])
def test_permuting_one_image_permutes_the_matches(backbone):
    if backbone == "superglue":
        model, b = activate_3d(superglue(signal_encoding="pe", match_threshold=0.0)), strip(batch(1))
    else:
        model = activate_3d(Matcher(lightglue_config(layers=2, signal_encoding="pe", match_threshold=0.0)).eval())
        b = strip(batch(1, descriptor_dim=128))
    n = b["keypoints1"].shape[1]
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(3))
    inverse = torch.argsort(perm)
    with torch.no_grad():
        ref, out = model(b), model(permute_side1(b, perm))
    assert (ref["matches0"] >= 0).sum() > 5
    expected = torch.where(ref["matches0"] >= 0, inverse[ref["matches0"].clamp(min=0)], -1)
    assert torch.equal(out["matches0"], expected)
    assert torch.equal(out["matches1"], ref["matches1"][:, perm])
    cols = torch.cat([perm, torch.tensor([n])])
    assert torch.allclose(out["log_assignment"], ref["log_assignment"][:, :, cols], atol=1e-4)


@pytest.mark.parametrize("backbone", ["superglue", "lightglue"])
def test_padding_does_not_change_the_unpadded_pairs(backbone):
    if backbone == "superglue":
        model, dim = activate_3d(superglue(signal_encoding="pe", match_threshold=0.0)), 32
    else:
        model, dim = activate_3d(Matcher(lightglue_config(layers=2, signal_encoding="pe")).eval()), 128
    pairs = synthetic_pairs(3, 48, dim, seed=5)
    padded = collate_pairs(pairs)
    counts0, counts1 = padded["keypoint_mask0"].sum(1), padded["keypoint_mask1"].sum(1)
    assert len(set(counts0.tolist())) > 1 or len(set(counts1.tolist())) > 1   # the batch is padded
    with torch.no_grad():
        together = model(padded)
        for i, pair in enumerate(pairs):
            alone = model(strip(collate_pairs([pair])))
            m, n = int(counts0[i]), int(counts1[i])
            assert torch.equal(together["matches0"][i, :m], alone["matches0"][0])
            assert (together["matches0"][i, m:] == -1).all() and (together["matches1"][i, n:] == -1).all()
            rows = torch.cat([torch.arange(m), torch.tensor([padded["keypoints0"].shape[1]])])
            cols = torch.cat([torch.arange(n), torch.tensor([padded["keypoints1"].shape[1]])])
            assert torch.allclose(together["log_assignment"][i][rows][:, cols], alone["log_assignment"][0], atol=1e-4)


def test_batchnorm_statistics_ignore_padding():
    model = superglue().train()
    pairs = synthetic_pairs(2, 40, 32, seed=2)
    padded = collate_pairs(pairs)
    padded["keypoints1"][padded["keypoint_mask1"].logical_not()] = 1e4   # garbage where padded
    model(padded)
    stats = model.kenc.encoder[1].running_mean.clone()
    model2 = superglue().train()
    model2(collate_pairs(pairs))
    assert torch.allclose(stats, model2.kenc.encoder[1].running_mean)


# --- the 3D branch starts at zero ------------------------------------------------------------

@pytest.mark.parametrize("encoding,gate", [("raw", False), ("pe", False), ("pe", True)])
def test_zero_initialized_3d_branch_reproduces_the_2d_model(encoding, gate):
    model2d = superglue()
    model3d = Matcher(MatcherConfig(**SMALL, signal_encoding=encoding, signal_gate=gate)).eval()
    load_matcher_state(model3d, model2d.state_dict(), allow_2d_into_3d=True)
    b = batch(2)
    with torch.no_grad():
        out2d, out3d = model2d(b), model3d(b)
    for key in ("matches0", "matches1", "log_assignment"):
        assert torch.equal(out2d[key], out3d[key])
    b["signal0"] = b["signal0"] * 0 + 0.5       # the signal itself is ignored at zero init
    with torch.no_grad():
        assert torch.equal(model3d(b)["log_assignment"], out2d["log_assignment"])


def test_gated_3d_term_is_bounded_by_its_gate_whatever_the_signal():
    model = Matcher(MatcherConfig(**SMALL, signal_encoding="pe", signal_gate=True)).eval()
    with torch.no_grad():
        model.signal_encoder.gate.fill_(0.25)
        for scale in (0.1, 1.0, 1e3):                   # small to huge MLP outputs
            model.signal_encoder.mlp[-1].weight.normal_(0, scale)
            term = model.signal_encoder(torch.rand(2, 40, 3))
            # LayerNorm without affine: each keypoint's vector has zero mean, unit variance
            norm, bound = term.norm(dim=-1), 0.25 * SMALL["dim"] ** 0.5
            assert (norm <= bound * (1 + 1e-5)).all() and torch.allclose(norm, torch.full_like(norm, bound), rtol=0.01)


def test_lightglue_backbone_reproduces_kornia_lightglue():
    from kornia.feature import LightGlue

    reference = LightGlue(features=None, input_dim=128, descriptor_dim=256, depth_confidence=-1,
                          width_confidence=-1, flash=False, filter_threshold=0.1)
    reference.load_state_dict(torch.load(wheel_file(*LIGHTGLUE_WEIGHTS), weights_only=True), strict=False)
    reference.eval()
    ours = Matcher(lightglue_config(layers=9, signal_encoding="pe")).eval()   # 3D branch at zero
    b = strip(batch(1, keypoints=160, descriptor_dim=128, seed=4, noise=0.6))
    with torch.no_grad():
        out = ours(b)
        ref = reference({f"image{s}": {"keypoints": b[f"keypoints{s}"], "descriptors": b[f"descriptors{s}"],
                                       "image_size": b[f"image_size{s}"]} for s in "01"})
    assert (ref["matches0"] >= 0).sum() > 20
    assert torch.equal(out["matches0"], ref["matches0"]) and torch.equal(out["matches1"], ref["matches1"])
    assert torch.allclose(out["matching_scores0"], ref["matching_scores0"], atol=1e-5)
    assert torch.allclose(out["log_assignment"], ref["log_assignment"], atol=1e-4)


# --- weights ---------------------------------------------------------------------------------

def official_superglue_state(dim=32, layers=2, encoder=(16, 32), seed=0):
    """A random state dict in the layout of the official SuperGlue (Conv1d weights, BatchNorm)."""
    g = torch.Generator().manual_seed(seed)
    rnd = lambda *shape: torch.randn(*shape, generator=g) * 0.2
    state = {}

    def mlp(prefix, channels):
        index = 0
        for i in range(1, len(channels)):
            state[f"{prefix}.{index}.weight"] = rnd(channels[i], channels[i - 1], 1)
            state[f"{prefix}.{index}.bias"] = rnd(channels[i])
            index += 1
            if i < len(channels) - 1:
                c = channels[i]
                state.update({f"{prefix}.{index}.weight": 1 + rnd(c), f"{prefix}.{index}.bias": rnd(c),
                              f"{prefix}.{index}.running_mean": rnd(c), f"{prefix}.{index}.running_var": 1 + rnd(c).abs(),
                              f"{prefix}.{index}.num_batches_tracked": torch.tensor(7)})
                index += 2   # BatchNorm, ReLU

    mlp("kenc.encoder", [3, *encoder, dim])
    for layer in range(2 * layers):
        p = f"gnn.layers.{layer}"
        for name in ("merge", "proj.0", "proj.1", "proj.2"):
            state[f"{p}.attn.{name}.weight"], state[f"{p}.attn.{name}.bias"] = rnd(dim, dim, 1), rnd(dim)
        mlp(f"{p}.mlp", [2 * dim, 2 * dim, dim])
    state["final_proj.weight"], state["final_proj.bias"] = rnd(dim, dim, 1), rnd(dim)
    state["bin_score"] = torch.tensor(2.5)
    return state


def official_attention(attn_state, heads, x, source):
    """The official multi-head attention, channels first: view(B, D / H, H, N)."""
    conv = lambda name, t: torch.nn.functional.conv1d(t, attn_state[name + ".weight"], attn_state[name + ".bias"])
    b, d, _ = x.shape
    q, k, v = (conv(f"proj.{i}", t).view(b, d // heads, heads, -1) for i, t in enumerate((x, source, source)))
    prob = torch.softmax(torch.einsum("bdhn,bdhm->bhnm", q, k) / (d // heads) ** 0.5, dim=-1)
    out = torch.einsum("bhnm,bdhm->bdhn", prob, v)
    return conv("merge", out.reshape(b, d, -1))


def test_official_superglue_layout_loads_and_attention_heads_agree():
    state = official_superglue_state()
    model = Matcher(MatcherConfig(**{**SMALL, "signal_encoding": "pe"})).eval()
    load_superglue_weights(model, state)
    assert float(model.bin_score.detach()) == 2.5
    assert torch.equal(model.kenc.encoder[3].weight, state["kenc.encoder.3.weight"][..., 0])
    assert torch.equal(model.gnn.layers[3].mlp[1].running_var, state["gnn.layers.3.mlp.1.running_var"])
    assert (model.signal_encoder.mlp[-1].weight == 0).all()          # 3D branch stays at zero
    x, src = torch.randn(2, 32, 11), torch.randn(2, 32, 13)           # channels first
    attn_state = {k[len("gnn.layers.1.attn."):]: v for k, v in state.items() if k.startswith("gnn.layers.1.attn.")}
    expected = official_attention(attn_state, 2, x, src)
    with torch.no_grad():
        ours = model.gnn.layers[1].attn(x.transpose(1, 2), src.transpose(1, 2), None)
    assert torch.allclose(ours.transpose(1, 2), expected, atol=1e-5)


def test_official_superglue_layout_with_missing_entries_is_refused():
    state = official_superglue_state()
    del state["gnn.layers.2.attn.merge.weight"]
    model = Matcher(MatcherConfig(**SMALL))
    with pytest.raises(CheckpointMismatchError, match="missing: gnn.layers.2.attn.merge.weight"):
        load_superglue_weights(model, state)


def test_checkpoint_of_another_variant_is_refused_with_a_clear_message():
    model2d = superglue()
    raw = Matcher(MatcherConfig(**SMALL, signal_encoding="raw"))
    pe = Matcher(MatcherConfig(**SMALL, signal_encoding="pe"))
    with pytest.raises(CheckpointMismatchError, match=r"missing: signal_encoder\.mlp\.0\.weight") as e:
        load_matcher_state(pe, model2d.state_dict())
    assert "allow_2d_into_3d=True" in str(e.value)
    with pytest.raises(CheckpointMismatchError, match=r"unexpected: signal_encoder"):
        load_matcher_state(model2d, pe.state_dict())
    with pytest.raises(CheckpointMismatchError, match=r"mis-shaped: signal_encoder\.mlp\.0\.weight: checkpoint \(64, 3\) vs model \(64, 63\)"):
        load_matcher_state(pe, raw.state_dict(), allow_2d_into_3d=True)
    lg = Matcher(lightglue_config(layers=1), pretrained=False)
    with pytest.raises(CheckpointMismatchError, match="unexpected: bin_score, kenc"):
        load_matcher_state(lg, model2d.state_dict())


# --- bad input -------------------------------------------------------------------------------

def test_nan_signal_is_an_error_naming_the_keypoint():
    model = superglue(signal_encoding="pe")
    b = batch(2)
    b["signal1"][1, 7, 2] = float("nan")
    with pytest.raises(ValueError, match="batch 1, side 1, keypoint 7"):
        model(b)
    # NaN at a padded position is not an error
    b = batch(2)
    pad = (~b["keypoint_mask0"]).nonzero()
    assert len(pad)
    b["signal0"][pad[0, 0], pad[0, 1]] = float("nan")
    model(b)


@pytest.mark.parametrize("backbone", ["superglue", "lightglue"])
def test_zero_keypoints_on_one_side_returns_all_unmatched(backbone):
    model = superglue(signal_encoding="pe") if backbone == "superglue" else \
        Matcher(lightglue_config(layers=2, signal_encoding="pe")).eval()
    dim = model.config.descriptor_dim
    b = strip(batch(1, descriptor_dim=dim))
    for key in ("keypoints1", "descriptors1", "scores1", "signal1"):
        b[key] = b[key][:, :0]
    with torch.no_grad():
        out = model(b)
    assert (out["matches0"] == -1).all() and out["matches1"].shape == (1, 0)
    assert not out["matching_scores0"].isnan().any()
    # the same inside a padded batch: the second pair has no real keypoint in view 1
    b = batch(2, descriptor_dim=dim)
    b["keypoint_mask1"][1] = False
    with torch.no_grad():
        out = model(b)
    assert (out["matches0"][1] == -1).all() and (out["matches1"][1] == -1).all()
    assert not out["matching_scores0"].isnan().any() and not out["log_assignment"][0].isnan().any()
    assert (out["matches0"][0] >= -1).all()


def test_missing_or_misshaped_inputs_are_errors():
    model = superglue(signal_encoding="raw", signal_dim=1)
    b = batch(1)
    with pytest.raises(ValueError, match=r"signal0 must be \(B, N, 1\)"):
        model(b)
    del b["signal0"]
    with pytest.raises(KeyError, match="signal0"):
        model(b)


@pytest.mark.parametrize("explicit_max_logits", [LightGlueAttention.EXPLICIT_MAX_LOGITS, 0],
                         ids=["explicit product", "fused kernel above the size limit"])
def test_bf16_attention_equals_float32_attention_and_keeps_masked_rows_finite(explicit_max_logits, monkeypatch):
    """Both CPU bfloat16 paths of LightGlueAttention (the explicit product, and the fused kernel
    above `EXPLICIT_MAX_LOGITS`) compute softmax(q k^T / sqrt(d)) v like the float32 kernel (to
    bfloat16's ~3 significant digits); a fully masked query row (a padded keypoint) gives 0 and
    a finite gradient."""
    monkeypatch.setattr(LightGlueAttention, "EXPLICIT_MAX_LOGITS", explicit_max_logits)
    torch.manual_seed(0)
    q, k, v = (torch.randn(2, 4, 16, 8) for _ in range(3))
    mask = torch.ones(2, 1, 16, 16, dtype=torch.bool)
    mask[0, :, 12:, :] = False          # padded queries of pair 0: fully masked rows
    mask[0, :, :, 12:] = False          # and its padded keys
    attn = LightGlueAttention()
    reference = attn(q, k, v, mask)     # float32: scaled_dot_product_attention
    assert torch.equal(reference[0, :, 12:], torch.zeros_like(reference[0, :, 12:]))
    q16, k16, v16 = (t.bfloat16().requires_grad_() for t in (q, k, v))
    out = attn(q16, k16, v16, mask)
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), reference, atol=2e-2, rtol=2e-2)
    assert torch.equal(out[0, :, 12:].float(), torch.zeros_like(reference[0, :, 12:]))
    out.float().sum().backward()
    assert all(torch.isfinite(t.grad.float()).all() for t in (q16, k16, v16))


@pytest.mark.parametrize("avx512_bf16, amx, native", [(True, False, True), (False, True, True), (False, False, False)])
def test_bf16_autocast_warns_once_where_the_cpu_emulates_bfloat16(avx512_bf16, amx, native, monkeypatch):
    """A CPU with AVX512-BF16 or AMX runs bfloat16 natively, silently; one with neither (AVX2
    only) still autocasts, with one warning that float32 would be faster."""
    from lfm3d import matcher
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    monkeypatch.setattr(matcher, "_warned_emulated_bf16", set())
    assert native_bf16("cpu") is native
    with pytest.warns(UserWarning, match="without native bfloat16") if not native else warnings.catch_warnings():
        if native:
            warnings.simplefilter("error")
        with autocast("cpu", bf16=True):
            assert torch.get_autocast_dtype("cpu") == torch.bfloat16 and torch.is_autocast_enabled("cpu")
    with warnings.catch_warnings():
        warnings.simplefilter("error")                # once: the second region is silent
        with autocast("cpu", bf16=True), autocast("cpu", bf16=False):
            pass


@pytest.mark.parametrize("backbone", ["superglue", "lightglue"])
def test_bf16_autocast_keeps_the_assignment_in_float32_and_finds_the_planted_matches(backbone):
    """Under `autocast(bf16=True)` the log-assignment stays float32, every gradient is finite with
    padding, and on planted pairs the matches agree with float32's almost everywhere."""
    torch.manual_seed(0)
    config = (lightglue_config(3, signal_encoding="pe", signal_gate=True) if backbone == "lightglue"
              else MatcherConfig(layers=2, descriptor_dim=32, signal_encoding="pe"))
    model = Matcher(config)
    with torch.no_grad():
        model.signal_encoder.mlp[-1].weight.normal_(0, 0.05)
        if config.signal_gate:
            model.signal_encoder.gate.fill_(0.5)
    batch = collate_pairs(synthetic_pairs(4, 96, config.descriptor_dim, count_jitter=0.2), "cpu")
    assert (~batch["keypoint_mask0"]).any()           # padded
    model.eval()
    with torch.no_grad():
        full = model(batch)
        with autocast("cpu", bf16=True):
            half = model(batch)
    assert half["log_assignment"].dtype == torch.float32
    real = batch["keypoint_mask0"]
    agreement = (full["matches0"] == half["matches0"])[real].float().mean()
    assert agreement > 0.95, float(agreement)
    model.train()
    with autocast("cpu", bf16=True):
        out = model(batch)
    assignment_nll(out["log_assignment"], batch["gt_matches0"], batch["gt_matches1"]).mean().backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
