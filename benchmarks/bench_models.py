"""Load time of each committed release model (models/: card read, sha256 checked, architecture
checked, fp16 / int8-delta weights decoded into the network; the wheel's pretrained LightGlue, the
int8 differences' base, is read and hashed once per process, before the timed loads) and one
inference, CPU: a signal network on a 256x256 view, a matcher on a pair of 1024 synthetic
keypoints each (the test regime's cap)."""
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
from lfm3d import featurepairs  # noqa: E402
from lfm3d.experiments import estimators, matchers, methods, models, release  # noqa: E402


def median_ms(load, run) -> tuple[float, float]:
    """Median load and run milliseconds of 5 tries (`load()` returns what `run` takes)."""
    loads, runs = [], []
    for _ in range(5):
        t = time.perf_counter()
        thing = load()
        loads.append(time.perf_counter() - t)
        t = time.perf_counter()
        run(thing)
        runs.append(time.perf_counter() - t)
    return 1000 * np.median(loads), 1000 * np.median(runs)


def main():
    torch.set_num_threads(2)
    rgb = np.random.default_rng(0).integers(0, 255, (256, 256, 3), dtype=np.uint8)
    mask = np.zeros((256, 256), bool)
    mask[64:192, 48:208] = True
    print(f"torch threads: {torch.get_num_threads()}")
    print("| model | MB | load ms (median of 5) | inference ms (median of 5) |")
    print("| --- | --- | --- | --- |")
    t = time.perf_counter()
    methods.lightglue_base(matchers.matcher_config_from_scale("release"))
    print(f"| the matchers' base (pretrained LightGlue, read and hashed once) | – | {1000 * (time.perf_counter() - t):.0f} | – |")
    pair = featurepairs.collate_pairs(featurepairs.synthetic_pairs(1, keypoints=1024, descriptor_dim=128, count_jitter=0))
    for name in list(release.NETWORKS) + list(release.MATCHERS):
        if not models.released(name):
            print(f"| {name} | – | not released | – |")
            continue
        if name in release.NETWORKS:
            signal, cats = release.NETWORKS[name]
            load, what = (lambda: estimators.ensure_network("release", signal, cats, progress=False)), "256x256 view"
            ms = median_ms(load, lambda source: source({"rgb": rgb, "mask": mask}))
        else:
            variant, seed = release.MATCHERS[name]
            load, what = (lambda: methods.load_variant("release", variant.name, seed)), "1024 + 1024 keypoints"
            with torch.no_grad():
                ms = median_ms(load, lambda model: model(pair))
        mb = models.weights_path(name).stat().st_size / 1e6
        print(f"| {name} | {mb:.1f} | {ms[0]:.0f} | {ms[1]:.0f} ({what}) |")

if __name__ == "__main__":
    main()
