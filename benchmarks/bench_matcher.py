"""Matcher benchmark: forward latency (median ms/pair) and peak memory at 256-2048 keypoints
for both backbones with and without the 3D branch, next to kornia's LightGlue; the share of
Sinkhorn in the superglue forward; training throughput (pairs/s) of the `small` variants.

    .venv/bin/python benchmarks/bench_matcher.py [--sizes 256 512 1024 2048] [--repeats 3] [--threads 1]
        [--precision-sizes 256 1024] [--precision-only]

float32 against bfloat16 autocast: the release matcher's training step and inference side by side
(`precision_comparison`).

On CPU the latency is the CPU time of the process with one thread (default `--threads 1`):
the time on an idle core, robust to the other jobs of a shared machine; the wall time is
printed beside it. Models are timed round-robin within a backbone (2D, 3D and kornia's
LightGlue in turn), so that changes of load hit the compared models alike. Peak memory comes
from one forward per size, sizes ascending, in each model's own subprocess (CPU: growth of
ru_maxrss over the model's idle footprint; CUDA: max_memory_allocated). The superglue backbone
is the `paper` preset (D=256, 9 layer pairs, 100 Sinkhorn iterations, 256-d descriptors);
lightglue is the pretrained ALIKED LightGlue (9 layers, 128-d descriptors). Inputs are `lfm3d.train.synthetic_pairs` (random points with a planted
partial permutation), one pair per forward, no padding. kornia's LightGlue runs with early
stopping and pruning off, so that all compare the same work.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
MODELS = ["superglue", "superglue+3d", "lightglue", "lightglue+3d", "kornia-lightglue"]


def _sync(device):
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize()


def _peak_mb(device, baseline_kb: float) -> float:
    import torch

    if device.type == "cuda":
        return torch.cuda.max_memory_allocated() / 2**20
    return max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - baseline_kb, 0) / 1024


def _build(name: str, device):
    import torch
    from lfm3d.experiments.matchers import matcher_config_from_scale
    from lfm3d.matcher import Matcher, lightglue_config

    encoding = "pe" if name.endswith("+3d") else "none"
    if name.startswith("superglue"):
        model = Matcher(matcher_config_from_scale("paper", signal_encoding=encoding))
    elif name.startswith("lightglue"):
        model = Matcher(lightglue_config(layers=9, signal_encoding=encoding))
    else:
        from lfm3d.baselines import kornia_lightglue

        model = kornia_lightglue(depth_confidence=-1, width_confidence=-1, flash=False,
                                          filter_threshold=0.1)
    if encoding == "pe":   # a finetuned 3D branch: non-zero last layer (cost is the same)
        with torch.no_grad():
            model.signal_encoder.mlp[-1].weight.normal_(0, 0.01)
    return model.eval().to(device)


def _inputs(name: str, keypoints: int, device):
    from lfm3d.featurepairs import collate_pairs, synthetic_pairs

    dim = 256 if name.startswith("superglue") else 128
    pair = synthetic_pairs(1, keypoints, dim, seed=keypoints, count_jitter=0.0)[0]
    batch = collate_pairs([pair], device)
    batch = {k: v for k, v in batch.items() if not k.startswith("keypoint_mask")}
    if name == "kornia-lightglue":
        return {f"image{s}": {"keypoints": batch[f"keypoints{s}"], "descriptors": batch[f"descriptors{s}"],
                              "image_size": batch[f"image_size{s}"]} for s in "01"}
    return batch


def _clock(device) -> tuple[float, float]:
    """(wall, CPU) seconds now. On CPU the CPU time of the process counts only the time this
    process computes: with one thread it is the latency on an idle core, whatever the load of
    the shared machine (wall time is reported beside it)."""
    _sync(device)
    return time.perf_counter(), time.process_time()


def _time(fn, repeats: int, device, warmup: bool = True) -> tuple[float, float]:
    """Median (wall ms, CPU ms) of `repeats` calls."""
    if warmup:
        fn()
    walls, cpus = [], []
    for _ in range(repeats):
        w0, c0 = _clock(device)
        fn()
        w1, c1 = _clock(device)
        walls.append(w1 - w0)
        cpus.append(c1 - c0)
    return statistics.median(walls) * 1000, statistics.median(cpus) * 1000


def peak_memory(name: str, sizes: list[int], device_name: str) -> list[dict]:
    """Peak memory of one forward per size, sizes ascending (runs in the model's own subprocess)."""
    import torch

    device = torch.device(device_name)
    model = _build(name, device)
    with torch.no_grad():
        model(_inputs(name, 32, device))   # idle footprint: weights, allocator, kernels
    baseline = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rows = []
    for n in sizes:
        data = _inputs(name, n, device)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats()
        with torch.no_grad():
            model(data)
        _sync(device)
        rows.append({"model": name, "keypoints": n, "peak_mb": _peak_mb(device, baseline)})
    return rows


def latencies(names: list[str], sizes: list[int], repeats: int, device_name: str) -> list[dict]:
    """Median forward latency of the models `names`, timed round-robin (one run of each in
    turn) so that a change in machine load hits all of them alike; for superglue also the
    Sinkhorn alone on a score matrix of the same size."""
    import torch
    from lfm3d.matcher import log_optimal_transport

    device = torch.device(device_name)
    models = {name: _build(name, device) for name in names}
    rows = []
    for n in sizes:
        data = {name: _inputs(name, n, device) for name in names}
        calls = {name: (lambda m=models[name], d=data[name]: m(d)) for name in names}
        if "superglue" in names:
            scores, bin_score = torch.randn(1, n, n, device=device), torch.tensor(1.0, device=device)
            iters = models["superglue"].config.sinkhorn_iterations
            calls["sinkhorn"] = lambda: log_optimal_transport(scores, bin_score, iters)
        times: dict[str, list[tuple[float, float]]] = {name: [] for name in calls}
        with torch.no_grad():
            if n == sizes[0]:
                for fn in calls.values():
                    fn()   # warm-up (kernels, allocator)
            for _ in range(repeats):
                for name, fn in calls.items():
                    times[name].append(_time(fn, 1, device, warmup=False))
        median = {name: (statistics.median(t[0] for t in ts), statistics.median(t[1] for t in ts))
                  for name, ts in times.items()}
        for name in names:
            row = {"model": name, "keypoints": n, "wall_ms": median[name][0], "ms": median[name][1]}
            if name == "superglue":
                row["sinkhorn_ms"] = median["sinkhorn"][1]
            rows.append(row)
    return rows


def training_throughput(device_name: str, repeats: int) -> list[dict]:
    """Pairs/s of a full training step (forward, backward, Adam) of the `small` variants on
    batches of 8 pairs with `small`'s max_keypoints."""
    import torch
    from lfm3d.experiments.matchers import matcher_config_from_scale
    from lfm3d.experiments.scales import get_scale
    from lfm3d.featurepairs import collate_pairs, synthetic_pairs
    from lfm3d.matcher import Matcher
    from lfm3d.train import TrainConfig, assignment_nll, set_trainable, train_mode

    device = torch.device(device_name)
    small = get_scale("small")
    keypoints, batch_size = small.train.max_keypoints, small.train.batch_size
    cases = [(f"small ({small.matcher.backbone}, {small.matcher.layers} layers), 2D",
              matcher_config_from_scale("small"), "all"),
             (f"small ({small.matcher.backbone}, {small.matcher.layers} layers), +3D (pe)",
              matcher_config_from_scale("small", signal_encoding="pe"), "all"),
             (f"small ({small.matcher.backbone}, {small.matcher.layers} layers), +3D (pe), 3d_top",
              matcher_config_from_scale("small", signal_encoding="pe"), "3d_top")]
    rows = []
    for label, config, trainable in cases:
        torch.manual_seed(0)
        model = Matcher(config).to(device)
        params = set_trainable(model, TrainConfig(trainable=trainable, top_layers=small.train.top_layers))
        train_mode(model)
        optimizer = torch.optim.Adam(params, 1e-4)
        batch = collate_pairs(synthetic_pairs(batch_size, keypoints, config.descriptor_dim, count_jitter=0.1), device)

        def step():
            out = model(batch)
            loss = assignment_nll(out["log_assignment"], batch["gt_matches0"], batch["gt_matches1"]).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()

        wall_ms, ms = _time(step, repeats, device)
        rows.append({"case": label, "keypoints": keypoints, "batch": batch_size, "step_s": ms / 1000,
                     "wall_step_s": wall_ms / 1000, "pairs_per_s": batch_size / (ms / 1000)})
    return rows


def precision_comparison(device_name: str, sizes: list[int], repeats: int) -> list[dict]:
    """float32 against bfloat16 autocast (`lfm3d.matcher.autocast`) for the release matcher
    (pretrained LightGlue backbone, 9 layers, NOCS through PE with the gate): a training step
    (forward, backward, Adam) on a batch of 8 padded pairs and an inference forward of one pair,
    at each keypoint count, timed interleaved (fp32, bf16, fp32, ...) so that load changes hit
    both alike. The Adam step runs at lr 0 (the weights stay, so every repeat times the same work)."""
    import torch
    from lfm3d.featurepairs import collate_pairs, synthetic_pairs
    from lfm3d.matcher import Matcher, autocast, lightglue_config
    from lfm3d.train import TrainConfig, assignment_nll, set_trainable, train_mode

    device = torch.device(device_name)
    torch.manual_seed(0)
    model = Matcher(lightglue_config(9, signal_encoding="pe", signal_gate=True)).to(device)
    params = set_trainable(model, TrainConfig())
    optimizer = torch.optim.Adam(params, 0.0)
    rows = []
    for n in sizes:
        batch = collate_pairs(synthetic_pairs(8, n, 128, count_jitter=0.1, seed=n), device)
        single = collate_pairs(synthetic_pairs(1, n, 128, count_jitter=0.0, seed=n), device)

        def train_step(bf16):
            train_mode(model)
            with autocast(device, bf16):
                out = model(batch)
            loss = assignment_nll(out["log_assignment"], batch["gt_matches0"], batch["gt_matches1"]).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()

        @torch.no_grad()
        def forward(bf16):
            model.eval()
            with autocast(device, bf16):
                model(single)

        for what, fn in (("train step (batch 8)", train_step), ("inference (1 pair)", forward)):
            times = {False: [], True: []}
            for bf16 in (False, True):
                fn(bf16)                                   # warm-up
            for _ in range(repeats):
                for bf16 in (False, True):
                    times[bf16].append(_time(lambda: fn(bf16), 1, device, warmup=False))
            fp32, bf16 = ((statistics.median(t[1] for t in times[b]), statistics.median(t[0] for t in times[b]))
                          for b in (False, True))
            rows.append({"what": what, "keypoints": n, "fp32_ms": fp32[0], "bf16_ms": bf16[0],
                         "fp32_wall_ms": fp32[1], "bf16_wall_ms": bf16[1]})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 512, 1024, 2048])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default=None)
    parser.add_argument("--models", nargs="+", default=MODELS)
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--no-train", action="store_true")
    parser.add_argument("--precision-sizes", type=int, nargs="*", default=[256, 1024],
                        help="keypoint counts of the float32 / bfloat16 comparison (none: skip it)")
    parser.add_argument("--precision-only", action="store_true", help="only the float32 / bfloat16 comparison")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if args.worker:
        kind, _, names = args.worker.partition(":")
        if kind == "train":
            rows = training_throughput(device, args.repeats)
        elif kind == "precision":
            rows = precision_comparison(device, args.precision_sizes, args.repeats)
        elif kind == "memory":
            rows = peak_memory(names, args.sizes, device)
        else:
            rows = latencies(names.split(","), args.sizes, args.repeats, device)
        print("ROWS " + json.dumps(rows))
        return

    start = time.time()
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    rows: list[dict] = []
    groups = [[m for m in args.models if m.startswith("superglue")],
              [m for m in args.models if not m.startswith("superglue")]]
    workers = [f"latency:{','.join(g)}" for g in groups if g] + [f"memory:{m}" for m in args.models] \
        + ([] if args.no_train else ["train"]) + (["precision"] if args.precision_sizes else [])
    if args.precision_only:
        workers = ["precision"]
    for worker in workers:
        cmd = [sys.executable, __file__, "--worker", worker, "--sizes", *map(str, args.sizes),
               "--repeats", str(args.repeats), "--threads", str(args.threads), "--device", device,
               "--precision-sizes", *map(str, args.precision_sizes)]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if out.returncode:
            raise SystemExit(f"{worker} failed:\n{out.stderr[-3000:]}")
        rows += json.loads(next(line for line in out.stdout.splitlines() if line.startswith("ROWS "))[5:])

    latency: dict = {}
    for r in rows:
        if "model" in r:
            latency.setdefault((r["model"], r["keypoints"]), {}).update(r)
    clock = "CPU time" if device == "cpu" else "wall time"
    if latency:
        print(f"## Matcher forward, one pair, {device}, {args.threads} thread(s): median {clock} of {args.repeats} "
              f"(wall time in brackets)\n")
        print("| keypoints (per image) | " + " | ".join(f"{m} ms" for m in args.models) + " | peak MB ("
              + ", ".join(args.models) + ") |")
        print("|---" * (len(args.models) + 2) + "|")
        for n in args.sizes:
            cells = [f"{latency[(m, n)]['ms']:.0f} ({latency[(m, n)]['wall_ms']:.0f})" for m in args.models]
            peaks = ", ".join(f"{latency[(m, n)]['peak_mb']:.0f}" for m in args.models)
            print(f"| {n} | " + " | ".join(cells) + f" | {peaks} |")
        print()

        def ratio(a, b, n):
            if (a, n) in latency and (b, n) in latency:
                return latency[(a, n)]["ms"] / latency[(b, n)]["ms"]
            return float("nan")

        ref = 1024 if 1024 in args.sizes else args.sizes[-1]
        print(f"- 3D branch cost at {ref} keypoints: superglue x{ratio('superglue+3d', 'superglue', ref):.3f}, "
              f"lightglue x{ratio('lightglue+3d', 'lightglue', ref):.3f} (target <= 1.05)")
        print(f"- lightglue backbone / kornia LightGlue at {ref}: x{ratio('lightglue', 'kornia-lightglue', ref):.3f} "
              f"(target <= 1.10); with the 3D branch x{ratio('lightglue+3d', 'kornia-lightglue', ref):.3f}")
        shares = [f"{n}: {100 * latency[('superglue', n)]['sinkhorn_ms'] / latency[('superglue', n)]['ms']:.0f}%"
                  for n in args.sizes if ("superglue", n) in latency]
        print(f"- Sinkhorn (100 iterations) share of the superglue forward: {', '.join(shares)}")
    train_rows = [r for r in rows if "case" in r]
    if train_rows:
        print(f"\n## Training step (forward + backward + Adam), {device}, {args.threads} thread(s), {clock}\n")
        print("| case | keypoints | batch | s/step (wall) | pairs/s |\n|---|---|---|---|---|")
        for r in train_rows:
            print(f"| {r['case']} | {r['keypoints']} | {r['batch']} | {r['step_s']:.2f} ({r['wall_step_s']:.2f}) "
                  f"| {r['pairs_per_s']:.1f} |")
    precision_rows = [r for r in rows if "what" in r]
    if precision_rows:
        sys.path.insert(0, str(REPO))
        from lfm3d.matcher import hardware_name, native_bf16
        print(f"\n## float32 against bfloat16 autocast, release matcher (lightglue, 9 layers, NOCS + PE), {device}, "
              f"{args.threads} thread(s), {clock} (wall), timed interleaved\n\n{hardware_name(device)}, native bfloat16: "
              f"{'yes' if native_bf16(device) else 'no (emulated: expect bf16 slower than fp32)'}\n")
        print("| what | keypoints | fp32 ms | bf16 ms | fp32 / bf16 |\n|---|---|---|---|---|")
        for r in precision_rows:
            print(f"| {r['what']} | {r['keypoints']} | {r['fp32_ms']:.0f} ({r['fp32_wall_ms']:.0f}) | "
                  f"{r['bf16_ms']:.0f} ({r['bf16_wall_ms']:.0f}) | x{r['fp32_ms'] / r['bf16_ms']:.2f} |")
    print(f"\n(total {time.time() - start:.0f} s)")


if __name__ == "__main__":
    main()
