"""Extraction time per image of each extractor at 256x256 (and the temple's 640x480), plus the
pretrained LightGlue matcher, on a textured test image with a central object mask.
SuperPoint runs with random weights in the official layout (the time does not depend on them)."""
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
from lfm3d import baselines, features, realdata  # noqa: E402


def timed(fn, repeats):
    fn()                                                    # warm-up (loads models)
    t = time.perf_counter()
    for _ in range(repeats):
        out = fn()
    return 1000 * (time.perf_counter() - t) / repeats, out


def main():
    torch.set_num_threads(2)
    views = realdata.load_temple_views()
    photo = realdata.read_rgb(views[0].path)
    with tempfile.TemporaryDirectory() as tmp:
        sp = Path(tmp) / "superpoint_v1.pth"
        torch.save(features.SuperPointNet().state_dict(), sp)
        print(f"torch threads: {torch.get_num_threads()}")
        print("| extractor | image | max keypoints | keypoints | ms / image |")
        print("| --- | --- | --- | --- | --- |")
        for size in ((256, 256), (640, 480)):
            import cv2

            img = cv2.resize(photo, size, interpolation=cv2.INTER_AREA)
            mask = realdata.brightness_mask(img)
            k = 1024
            for ex in features.EXTRACTORS:
                opts = {"superpoint_weights": str(sp), "superpoint_threshold": 0.0} if ex == "superpoint" else {}
                ms, f = timed(lambda: features.extract(img, mask, ex, k, **opts), 5 if size[0] == 256 else 2)
                print(f"| {ex} | {size[0]}x{size[1]} | {k} | {len(f['keypoints'])} | {ms:.1f} |")
        img = cv2.resize(photo, (256, 256), interpolation=cv2.INTER_AREA)
        for k in (512, 1024):
            f = features.extract(img, None, "aliked", k)
            ms, _ = timed(lambda: baselines.lightglue_match(f, f, (256, 256), (256, 256)), 3)
            print(f"| LightGlue match (ALIKED) | 256x256 | {k} | {len(f['keypoints'])} | {ms:.1f} / pair |")


if __name__ == "__main__":
    main()
