"""One point of the signal-network sweep (issue 11): train a U-Net on `render_crops` crops of
`--instances` training-range instances x `--views` views, and print the validation error on
held-out training-range instances (`EVAL_CROPS`, never test instances) every `--eval-every`
steps, with the CPU time. Crops are cached in --cache (rendering is deterministic).

    OMP_NUM_THREADS=1 python studies/sweep_signalnet.py --instances 256 --views 16 --steps 1000
"""
import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
sys.path.insert(0, str(Path(__file__).resolve().parent))
from page import tee  # noqa: E402
from lfm3d import io, signaldata, signalnet, signals  # noqa: E402
from lfm3d.shapes import SEEN_CATEGORIES  # noqa: E402

VAL_START, FIRST = 1000, 1008   # validation instances [1000, 1008), training from 1008


def crops(cache: Path, objects, count, size, signal, cameras, seed) -> dict:
    path = cache / f"{signal}-{objects[0][1]}-{len(objects)}-{count}-{size}-{seed}-{cameras.upright_fraction}.npz"
    if path.exists():
        return io.load_npz(path)
    data = signaldata.render_crops(objects, count, seed, size, signal, cameras)
    io.save_npz(path, data, compress=False)
    return data


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--signal", default="nocs")
    ap.add_argument("--instances", type=int, default=256)
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument("--val-instances", type=int, default=8)
    ap.add_argument("--val-views", type=int, default=32)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--width", type=int, default=16)
    ap.add_argument("--mults", default="1,2,4,8,8")
    ap.add_argument("--blocks", type=int, default=1)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--loss", default="l1")
    ap.add_argument("--coords", type=int, default=0)
    ap.add_argument("--upright", type=float, default=0.75)
    ap.add_argument("--eval-every", type=int, default=200)
    ap.add_argument("--cache", default="/tmp/lfm3d-crops")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    tee(__file__)
    torch.set_num_threads(1)
    cache = Path(a.cache)
    cache.mkdir(parents=True, exist_ok=True)
    cats = ["shoe"] if a.signal == "nocs" else list(SEEN_CATEGORIES)
    t0 = time.process_time()
    train = crops(cache, [(c, FIRST + i) for c in cats for i in range(a.instances)], a.instances * a.views * len(cats),
                  a.size, a.signal, signaldata.CropDistribution(upright_fraction=a.upright), 0)
    val = crops(cache, [(c, VAL_START + i) for c in cats for i in range(a.val_instances)],
                a.val_instances * a.val_views * len(cats), a.size, a.signal, signaldata.EVAL_CROPS, 1)
    render_s = time.process_time() - t0
    cfg = signalnet.UNetConfig(out_channels=signals.SIGNAL_DIMS[a.signal], width=a.width,
                               mults=tuple(int(m) for m in a.mults.split(",")), blocks=a.blocks, mask_input=True,
                               coord_input=bool(a.coords))
    torch.manual_seed(0)
    net = signalnet.UNet(cfg)
    tcfg = signalnet.NetTrainConfig(steps=a.steps, batch_size=a.batch, lr=a.lr, loss=a.loss,
                                    checkpoint_every=a.steps)
    ckpt = cache / f"ckpt-{time.time_ns()}.pt"
    curve, t1 = [], time.process_time()
    for until in list(range(a.eval_every, a.steps, a.eval_every)) + [a.steps]:
        signalnet.train_network(net, a.signal, train, tcfg, ckpt, progress=False, until=until)
        t_eval = time.process_time()
        source = signals.NetworkSource(net, a.signal, a.size)
        err = signals.crop_error(source, val, a.signal)
        fit = signals.crop_error(source, {k: v[::len(v) // 256 or 1][:256] for k, v in train.items()}, a.signal)
        t1 += time.process_time() - t_eval                     # evaluation is not training time
        curve.append({"step": until, "val_cm": round(err, 3), "train_cm": round(fit, 3),
                      "train_cpu_s": round(time.process_time() - t1, 1)})
        print(json.dumps(curve[-1]), flush=True)
        net.train()
    ckpt.unlink(missing_ok=True)
    result = {"args": vars(a), "crops": len(train["rgb"]), "render_cpu_s": round(render_s, 1),
              "parameters": signalnet.count_parameters(net), "curve": curve}
    print(json.dumps(result))
    if a.out:
        with open(a.out, "a") as f:
            f.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
