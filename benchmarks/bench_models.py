"""Load time of each committed release model (models/: card read, sha256 checked, architecture
checked, fp16 weights cast into the network) and one inference on a 256x256 view, CPU."""
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
from lfm3d.experiments import estimators, models, release  # noqa: E402


def main():
    torch.set_num_threads(2)
    rgb = np.random.default_rng(0).integers(0, 255, (256, 256, 3), dtype=np.uint8)
    mask = np.zeros((256, 256), bool)
    mask[64:192, 48:208] = True
    print(f"torch threads: {torch.get_num_threads()}")
    print("| model | MB | load ms (median of 5) | inference ms, 256x256 view (median of 5) |")
    print("| --- | --- | --- | --- |")
    for name, (signal, cats) in release.NETWORKS.items():
        if not models.released(name):
            print(f"| {name} | – | not released | – |")
            continue
        loads, runs = [], []
        for _ in range(5):
            t = time.perf_counter()
            source = estimators.ensure_network("release", signal, cats, progress=False)
            loads.append(time.perf_counter() - t)
            t = time.perf_counter()
            source({"rgb": rgb, "mask": mask})
            runs.append(time.perf_counter() - t)
        mb = models.weights_path(name).stat().st_size / 1e6
        print(f"| {name} | {mb:.1f} | {1000 * np.median(loads):.0f} | {1000 * np.median(runs):.0f} |")


if __name__ == "__main__":
    main()
