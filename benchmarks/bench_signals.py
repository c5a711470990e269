"""Inference time per view of the NOCS and depth networks at the `small` and `paper` widths
(untrained weights: the time does not depend on them). A view is the data scale's image size;
the time covers crop, network and paste-back."""
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
from lfm3d import signalnet, signals  # noqa: E402
from lfm3d.experiments import estimators  # noqa: E402
from lfm3d.experiments.scales import get_scale  # noqa: E402


def time_per_view(source, view, repeats: int) -> float:
    source(view)                                        # warm-up
    t = time.perf_counter()
    for _ in range(repeats):
        source(view)
    return (time.perf_counter() - t) / repeats


def main():
    torch.set_num_threads(2)
    rng = np.random.default_rng(0)
    print(f"torch threads: {torch.get_num_threads()}")
    print("| scale | net | parameters | input | view | ms / view |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name in ("small", "paper"):
        S = get_scale(name)
        H = W = S.data.image_size
        mask = np.zeros((H, W), bool)
        mask[H // 5: 4 * H // 5, W // 4: 3 * W // 4] = True
        view = {"rgb": rng.integers(0, 255, (H, W, 3), dtype=np.uint8), "mask": mask}
        for signal in ("nocs", "inverse_depth"):
            torch.manual_seed(0)
            net = signalnet.UNet(estimators.net_config(S, signal))
            source = signals.NetworkSource(net, signal, S.signals.image_size)
            ms = 1000 * time_per_view(source, view, repeats=20 if name == "small" else 3)
            print(f"| {name} | {signal} | {signalnet.count_parameters(net) / 1e6:.2f}M | "
                  f"{S.signals.image_size}² | {W}x{H} | {ms:.1f} |", flush=True)


if __name__ == "__main__":
    main()
