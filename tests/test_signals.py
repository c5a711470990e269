"""3D signal sources: oracle, noisy oracle, external slot, the NOCS / depth networks, metrics."""
import numpy as np
import pytest
import torch

from lfm3d import signalnet as sn
from lfm3d import signals as sg
from lfm3d.featurepairs import pair_views

torch.set_num_threads(1)


def synthetic_view(seed: int, size: int = 40) -> dict:
    """A disc object: NOCS varies linearly across it, depth = 0.5 m + a tilt, colour = f(NOCS)."""
    rng = np.random.default_rng(seed)
    H, W = size, size + 8
    cx, cy, r = rng.uniform(15, 30), rng.uniform(15, 25), rng.uniform(8, 13)
    y, x = np.mgrid[:H, :W].astype(np.float32)
    mask = (x - cx) ** 2 + (y - cy) ** 2 < r * r
    nocs = np.stack([(x - cx) / (2 * r) + 0.5, (y - cy) / (2 * r) + 0.5,
                     np.full_like(x, rng.uniform(0.2, 0.8))], -1).astype(np.float32)
    nocs[~mask] = np.nan
    depth = np.where(mask, 0.5 + 0.1 * (x - cx) / r + 0.05 * rng.standard_normal(), 0).astype(np.float32)
    rgb = np.where(mask[..., None], np.nan_to_num(nocs) * 200 + 30, 10).astype(np.uint8)
    return {"rgb": rgb, "mask": mask, "nocs": nocs, "depth": depth}


def test_oracle_is_the_rendered_maps():
    v = synthetic_view(0)
    nocs, valid = sg.Oracle("nocs")(v)
    assert np.array_equal(valid, v["mask"]) and nocs.dtype == np.float32 and nocs.shape == v["nocs"].shape
    assert np.array_equal(nocs[valid], v["nocs"][valid]) and not nocs[~valid].any()
    inv, valid = sg.Oracle("inverse_depth")(v)
    assert inv.shape == v["depth"].shape + (1,)
    assert np.array_equal(inv[valid, 0], (1.0 / v["depth"][v["mask"]]).astype(np.float32))


def test_pair_views_split_a_pair_dict():
    a, b = synthetic_view(1), synthetic_view(2)
    pair = {f"{k}{i}": v[k] for i, v in enumerate((a, b)) for k in v} | {"category": "shoe", "instance": 3}
    v0, v1 = pair_views(pair)
    assert v0["rgb"] is a["rgb"] and v1["depth"] is b["depth"] and v1["category"] == "shoe"


def test_noisy_oracle_has_the_requested_sigma_and_outlier_fraction():
    v = synthetic_view(3, size=200)
    v["mask"] = np.ones_like(v["mask"])
    v["nocs"] = np.full(v["rgb"].shape, 0.5, np.float32)
    clean, _ = sg.Oracle("nocs")(v)
    noisy, valid = sg.NoisyOracle("nocs", sigma=0.05, seed=1)(v)
    assert valid.all() and abs(np.std(noisy - clean) - 0.05) < 0.05 * 0.02
    again, _ = sg.NoisyOracle("nocs", sigma=0.05, seed=1)(v)
    assert np.array_equal(noisy, again)                       # a fixed function of (seed, view)
    out, _ = sg.NoisyOracle("nocs", sigma=0.0, outlier_fraction=0.1, seed=2)(v)
    changed = np.any(out != clean, axis=-1)
    assert changed.mean() == pytest.approx(0.1, abs=1 / valid.sum())
    assert out.min() >= 0 and out.max() <= 1 and abs(out[changed].mean() - 0.5) < 0.02   # U[0,1]
    with pytest.raises(ValueError):
        sg.NoisyOracle("nocs", sigma=-1)


def test_external_slot_is_called_and_resampled():
    v = synthetic_view(4)
    H, W = v["mask"].shape
    calls = []

    def tiny_depth_model(rgb):                  # a ramp at a coarse 10 x 20 resolution
        calls.append(rgb.shape)
        return np.tile(np.linspace(1.0, 3.0, 20, dtype=np.float32), (10, 1))

    inv, valid = sg.ExternalDepth(tiny_depth_model)(v)
    assert calls == [v["rgb"].shape] and inv.shape == (H, W, 1) and np.array_equal(valid, v["mask"])
    full, _ = sg.ExternalDepth(tiny_depth_model)({"rgb": v["rgb"]})
    assert np.allclose(full[:, 0, 0], 1.0) and np.allclose(full[:, -1, 0], 3.0)
    assert np.all(np.diff(full[0, :, 0]) >= 0)                # resampled, still a ramp
    with pytest.raises(ValueError, match="inverse depth map"):
        sg.ExternalDepth(lambda rgb: np.zeros((2, 3, 4)))(v)


def test_bad_inputs_get_clear_errors_and_empty_mask_gives_invalid_map():
    net = sg.NetworkSource(sn.UNet(sn.UNetConfig(3, width=4)), "nocs", 16)
    v = synthetic_view(5)
    with pytest.raises(TypeError, match="uint8"):
        net({"rgb": v["rgb"].astype(np.float32)})
    with pytest.raises(ValueError, match="shape"):
        net({"rgb": v["rgb"][..., :2]})
    with pytest.raises(ValueError, match="does not match"):
        net({"rgb": v["rgb"], "mask": v["mask"][1:]})
    with pytest.raises(ValueError, match="nocs map"):
        sg.Oracle("nocs")({"rgb": v["rgb"], "mask": v["mask"]})
    out, valid = net({"rgb": v["rgb"], "mask": np.zeros_like(v["mask"])})
    assert out.shape == v["rgb"].shape and not valid.any() and not out.any()
    out, valid = net(v)                                       # normal call: valid = mask
    assert np.array_equal(valid, v["mask"]) and np.isfinite(out).all()


def test_crop_and_uncrop_are_inverse_on_a_smooth_image():
    H, W = 50, 70
    y, x = np.mgrid[:H, :W].astype(np.float32)
    img = np.stack([x / W, y / H, (x + y) / (H + W)], -1).astype(np.float32)
    mask = np.zeros((H, W), bool)
    mask[10:40, 20:45] = True
    box = sg.square_box(mask, (H, W), margin=0.0)
    assert box == (17.5, 10.0, 30.0)                         # square of the larger side, centred
    back = sg.uncrop(sg.crop(img, box, 60), box, (H, W))
    assert np.abs(back - img)[mask].max() < 1e-3             # linear image: bilinear is exact


def test_metrics_on_hand_computed_cases():
    gt = np.random.default_rng(0).uniform(0, 1, (8, 8, 3)).astype(np.float32)
    valid = np.ones((8, 8), bool)
    assert sg.nocs_error_cm(gt + np.array([0.1, 0, 0], np.float32), gt, valid) == pytest.approx(3.0, rel=1e-5)
    depth = np.random.default_rng(1).uniform(0.4, 0.8, (8, 8))
    perfect = sg.depth_metrics(2.0 / depth + 3.0, depth, valid)          # any scale and shift
    assert perfect["absrel"] == pytest.approx(0.0, abs=1e-9) and perfect["delta1"] == 1.0
    const = sg.depth_metrics(np.ones((8, 8)), depth, valid)              # -> 1 / mean(1/d)
    d_hat = 1.0 / np.mean(1.0 / depth)
    assert const["absrel"] == pytest.approx(np.mean(np.abs(d_hat - depth) / depth))
    p = torch.rand(2, 5, 5)
    s, t = sn.align_scale_shift(p, 4 * p - 1, torch.ones(2, 5, 5, dtype=torch.bool))
    assert torch.allclose(s, torch.tensor(4.0)) and torch.allclose(t, torch.tensor(-1.0), atol=1e-5)


def test_ssi_loss_ignores_scale_and_shift():
    t = torch.rand(2, 6, 6) + 0.5
    m = torch.ones(2, 6, 6, dtype=torch.bool)
    assert sn.ssi_loss(3 * t + 7, t, m) < 1e-8 and sn.ssi_loss(torch.rand(2, 6, 6), t, m) > 0.01


def _overfit(signal, views, steps=120):
    torch.manual_seed(0)
    net = sn.UNet(sn.UNetConfig(sg.SIGNAL_DIMS[signal], width=8, mask_head=signal == "nocs"))
    data = sg.training_crops(views, signal, 32)
    source = sg.NetworkSource(net, signal, 32)
    before = sg.evaluate_source(source, views, signal)
    sn.train_network(net, signal, data, sn.NetTrainConfig(steps=steps, batch_size=4, lr=3e-3,
                                                      color_jitter=0.0, channel_jitter=0.0), progress=False)
    return before, sg.evaluate_source(source, views, signal)


def test_nocs_net_overfits_a_few_views():
    before, after = _overfit("nocs", [synthetic_view(s) for s in range(4)], steps=200)
    assert after["nocs_cm"] < before["nocs_cm"] / 5, (before, after)


def test_depth_net_overfits_a_few_views():
    before, after = _overfit("inverse_depth", [synthetic_view(s) for s in range(4)])
    assert after["absrel"] < before["absrel"] / 3, (before, after)


def test_training_resumes_from_checkpoint_exactly(tmp_path):
    data = sg.training_crops([synthetic_view(s) for s in range(3)], "nocs", 16)
    cfg = sn.NetTrainConfig(steps=6, batch_size=2, checkpoint_every=3)

    def fresh():
        torch.manual_seed(0)
        return sn.UNet(sn.UNetConfig(3, width=4))

    straight = fresh()
    sn.train_network(straight, "nocs", data, cfg, tmp_path / "a.pt", progress=False)
    half = fresh()
    sn.train_network(half, "nocs", data, cfg, tmp_path / "b.pt", progress=False, until=3)  # 'killed'
    resumed = fresh()
    losses = sn.train_network(resumed, "nocs", data, cfg, tmp_path / "b.pt", progress=False)
    assert len(losses) == 6
    for p, q in zip(straight.state_dict().values(), resumed.state_dict().values()):
        assert torch.allclose(p, q, atol=1e-6)


def test_oracle_reproduces_rendered_view_exactly():
    import trimesh

    from lfm3d import geometry, render, shapes

    parts, world_from_nocs = shapes.normalize_parts([trimesh.creation.box((0.3, 0.2, 0.1))])
    obj = shapes.ObjectMesh(parts, world_from_nocs, "box", 0, "box")
    camera = render.sample_camera(np.random.default_rng(0), 64, render.bounding_sphere(obj)[1])
    with render.Renderer() as r:
        view = r.render(obj, camera, background=(0, 0, 0))
    nocs, valid = sg.Oracle("nocs")(view)
    assert valid.sum() > 100 and np.array_equal(valid, view.mask)
    assert np.array_equal(nocs[valid], view.nocs[valid])
    inv, valid_d = sg.Oracle("inverse_depth")(view)
    assert np.array_equal(valid_d, view.mask) and np.array_equal(inv[valid_d, 0], 1 / view.depth[view.mask])
    # independent check: unprojecting 1 / inverse depth lands on the box's NOCS
    depth = np.where(valid_d, 1 / np.maximum(inv[..., 0], 1e-9), 0)
    n = geometry.transform(obj.nocs_from_world, geometry.unproject_depth(view.K, view.cam_from_world, depth)[valid_d])
    assert np.abs(n - nocs[valid]).max() < 0.02


def test_resuming_with_another_config_is_refused(tmp_path):
    data = sg.training_crops([synthetic_view(s) for s in range(2)], "nocs", 16)
    cfg = sn.NetTrainConfig(steps=6, batch_size=2, checkpoint_every=3)
    torch.manual_seed(0)
    net = sn.UNet(sn.UNetConfig(3, width=4))
    sn.train_network(net, "nocs", data, cfg, tmp_path / "n.pt", progress=False, until=3)
    other = sn.NetTrainConfig(steps=6, batch_size=2, checkpoint_every=3, lr=1e-3)
    with pytest.raises(ValueError, match=r"n\.pt.*lr: 0\.002 \(checkpoint\) vs 0\.001 \(now\)"):
        sn.train_network(net, "nocs", data, other, tmp_path / "n.pt", progress=False)
    assert len(sn.train_network(net, "nocs", data, cfg, tmp_path / "n.pt", progress=False)) == 6


def test_paste_back_ignores_the_background_outputs_of_the_crop():
    """Mask-normalized paste-back: whatever the net outputs off the crop's mask never reaches
    an object pixel, also next to the silhouette."""
    torch.manual_seed(0)
    source = sg.NetworkSource(sn.UNet(sn.UNetConfig(3, width=4)), "nocs", 32)

    def fake(rgb, mask):        # 0.25 on the crop's mask, 1.0 (garbage) elsewhere
        return np.where(mask[..., None], 0.25, 1.0).astype(np.float32) * np.ones(rgb.shape[:3] + (3,), np.float32)

    source.predict_crops = fake
    v = synthetic_view(3, size=90)
    pred, valid = source(v)
    assert np.array_equal(valid, v["mask"]) and np.allclose(pred[valid], 0.25, atol=1e-5)


def test_nocs_losses_on_a_hand_computed_case():
    target = torch.zeros(1, 3, 2, 2)
    pred = target.clone()
    pred[0, :, 0, 0] = torch.tensor([0.3, 0.4, 0.0])            # one pixel off by (0.3, 0.4, 0): |e| = 0.5
    pred[0, :, 1, 1] = 9.0                                      # off the mask: ignored
    mask = torch.tensor([[[True, True], [True, False]]])
    assert sn.nocs_loss(pred, target, mask, "l2").item() == pytest.approx(0.5 / 3, abs=1e-3)   # eps in the sqrt
    assert sn.nocs_loss(pred, target, mask, "l1").item() == pytest.approx(0.7 / 9, rel=1e-4)
    with pytest.raises(ValueError, match="loss"):
        sn.nocs_loss(pred, target, mask, "huber")


def test_crop_error_of_the_truth_and_a_shifted_truth():
    rng = np.random.default_rng(0)
    target = rng.uniform(0.2, 0.8, (3, 16, 16, 3)).astype(np.float32)
    mask = rng.uniform(size=(3, 16, 16)) < 0.5
    crops = {"rgb": np.zeros((3, 16, 16, 3), np.uint8), "target": target, "mask": mask}
    source = sg.NetworkSource(sn.UNet(sn.UNetConfig(3, width=4, mults=(1, 2))), "nocs", 16)
    source.predict_crops = lambda rgb, m: target[: len(rgb)] + np.float32(0.1)    # every axis off by 0.1
    assert sg.crop_error(source, crops, "nocs") == pytest.approx(30 * 0.1 * np.sqrt(3), rel=1e-4)


def test_nocs_error_sums_per_axis_and_pooled_over_instances():
    from lfm3d.experiments import estimators

    views = []
    for s in range(4):
        v = synthetic_view(s)
        v["instance"] = s // 2
        v["cam_from_world"] = np.eye(4)
        v["cam_from_world"][:3, 3] = [0, 0, 1.0]                # camera centre (0, 0, -1): elevation -90
        views.append(v)
    truth = estimators.nocs_error_sums(sg.Oracle("nocs"), views)
    assert not truth["pixels"][:, :4].any() and np.array_equal(truth["pixels"][:, 4], [v["mask"].sum() for v in views])
    assert np.allclose(truth["elevation"], -90.0)
    shifted = estimators.nocs_error_sums(lambda v: (np.where(v["mask"][..., None], np.nan_to_num(v["nocs"]) +
                                                             np.float32([0.1, 0, 0]), 0), v["mask"]), views)
    row = estimators.pooled_row(shifted["pixels"], shifted["instance"])
    assert row["nocs_cm"] == pytest.approx(3.0, rel=1e-4) and row["x_cm"] == pytest.approx(3.0, rel=1e-4)
    assert row["y_cm"] == row["z_cm"] == 0 and row["instances"] == 2
    assert row["nocs_cm_lo"] == pytest.approx(3.0, rel=1e-4) == row["nocs_cm_hi"]
