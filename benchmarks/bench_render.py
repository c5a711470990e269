"""Rendered views per second (colour + depth + mask + float NOCS) of a textured procedural
object, on one core (llvmpipe limited to one thread), at 256x256 and 640x480; and wide-baseline
pairs per second (two views, co-visibility check, re-draws included). Two rates: per second of
wall-clock time, and per second of this process's CPU time (what an idle core would give; the
two agree on an unloaded machine, the CPU rate is robust to other jobs sharing the cores).

    .venv/bin/python benchmarks/bench_render.py
"""
import os

os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa llvmpipe: one rasterizer thread (before GL loads)

import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
from lfm3d import data, render  # noqa: E402


def timed(fn) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process) of fn()."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def views_per_second(obj, width: int, height: int, n: int, photos) -> tuple[float, float]:
    rng = np.random.default_rng(0)
    centre, radius = render.bounding_sphere(obj)
    aspect = width / height
    dist = render.CameraDistribution(aspect=(aspect, aspect))
    cams = [render.sample_camera(rng, max(width, height), radius, centre, dist) for _ in range(n)]
    assert all((c.width, c.height) == (width, height) for c in cams)
    backgrounds = [render.random_background(rng, width, height, photos) for _ in range(8)]
    with render.Renderer() as r:
        for cam in cams[:5]:  # warm-up: context, shaders, texture upload
            r.render(obj, cam)
        wall, cpu = timed(lambda: [r.render(obj, cam, background=backgrounds[i % 8], light=render.random_light(rng))
                                   for i, cam in enumerate(cams)])
        return n / wall, n / cpu


def pairs_per_second(obj, image_size: int, n: int, photos) -> tuple[float, float]:
    rng = np.random.default_rng(0)
    with render.Renderer() as r:
        data.sample_pair(obj, rng, renderer=r, image_size=image_size, photos=photos)
        wall, cpu = timed(lambda: [data.sample_pair(obj, rng, (90.0, 120.0), r, image_size, photos=photos)
                                   for _ in range(n)])
        return n / wall, n / cpu


def main() -> None:
    obj = data.cached_object("shoe", 0)
    photos = list(data.background_images())
    faces = sum(len(p.faces) for p in obj.parts)
    print(f"object: {obj.name} ({faces} triangles, textured); LP_NUM_THREADS={os.environ['LP_NUM_THREADS']}")
    print("| what | size | per wall second | per CPU second | CPU ms each |")
    print("| --- | --- | --- | --- | --- |")
    for w, h, n in [(256, 256, 300), (640, 480, 100)]:
        wall, cpu = views_per_second(obj, w, h, n, photos)
        print(f"| view (rgb+depth+mask+NOCS) | {w}x{h} | {wall:.0f} | {cpu:.0f} | {1000 / cpu:.1f} |")
    wall, cpu = pairs_per_second(obj, 256, 30, photos)
    print(f"| pair 90-120 deg (co-visibility checked) | 256 | {wall:.1f} | {cpu:.1f} | {1000 / cpu:.1f} |")
    print(f"load average while measuring: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
