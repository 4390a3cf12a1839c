"""Planning and predict times on non-pinhole cameras beside the pinhole ones, measured side by side.

``python -m patchwrap.evals.bench_any_camera [--repeats 3]`` prints, per camera, the median of: a cold plan (a new
wrapper and a new camera object: the camera's rays, the field-of-view search), a cached plan (the layout from the
wrapper's cache), and two predicts of the distance oracle (``patchwrap.synthetic``: the pipeline's own cost,
extraction, merge and depth kinds, with a model that costs almost nothing): the first builds the layout's ray
maps, the later one reads them. The variants are interleaved
within each repeat, so the ratios hold on a shared machine even where the absolute times do not.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from patchwrap import PatchWrapper
from patchwrap.cameras import Equirectangular, Fisheye, camera_from_dict
from patchwrap.synthetic import DistanceOracle, render_scene

__all__ = ["CAMERAS", "main"]

KITTI_K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
KITTI360 = {"model": "mei", "width": 1400, "height": 1400, "fx": 1336.3220825849971, "fy": 1335.7883350012958,
            "cx": 716.9432351012632, "cy": 705.7649830822158, "xi": 2.213404750785489, "k1": 0.01679823566011368,
            "k2": 1.6548773243373522, "p1": 0.00042223943394772046, "p2": 0.00042462134260997584,
            "max_angle_deg": 100.0}

#: name -> a function building a fresh camera (a new object: no per-camera cache survives) and the image size.
CAMERAS: dict[str, Callable[[], tuple[object, tuple[int, int]]]] = {
    "pinhole KITTI 375x1242": lambda: (KITTI_K.copy(), (375, 1242)),
    "MEI KITTI-360 1400x1400": lambda: (camera_from_dict(KITTI360), (1400, 1400)),
    "Kannala-Brandt 190 deg 1024x1024": lambda: (
        Fisheye(fx=300.0, fy=300.0, cx=511.5, cy=511.5, k1=0.02, k2=-0.003, width=1024, height=1024,
                max_angle=math.radians(95.0)), (1024, 1024)),
    "panorama 1024x512": lambda: (Equirectangular(width=1024, height=512), (512, 1024)),
}


def _time(fn: Callable[..., object], *args: object) -> float:
    t = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    images = {}
    for name, make in CAMERAS.items():
        camera, size = make()
        images[name] = render_scene(size, camera)[0]
    times: dict[str, dict[str, list[float]]] = {n: {"cold": [], "cached": [], "predict": [], "again": []}
                                                for n in CAMERAS}
    patches: dict[str, str] = {}
    for _ in range(args.repeats):
        for name, make in CAMERAS.items():
            camera, size = make()
            wrapper = PatchWrapper(DistanceOracle())
            times[name]["cold"].append(_time(wrapper.plan, size, camera))
            times[name]["cached"].append(_time(wrapper.plan, size, camera))
            times[name]["predict"].append(_time(wrapper.predict, images[name], camera))
            times[name]["again"].append(_time(wrapper.predict, images[name], camera))
            patches[name] = wrapper.plan(size, camera).describe()
    base = {k: statistics.median(times["pinhole KITTI 375x1242"][k]) for k in ("predict", "again")}
    print(f"median of {args.repeats} interleaved repeats, {torch.get_num_threads()} torch threads")
    print(f"{'camera':34s} {'cold plan':>10s} {'cached plan':>12s} {'1st predict':>12s} {'later predict':>14s} "
          f"{'vs pinhole':>11s}")
    for name in CAMERAS:
        t = {k: statistics.median(v) for k, v in times[name].items()}
        print(f"{name:34s} {t['cold']:9.3f}s {1000 * t['cached']:10.2f}ms {t['predict']:11.3f}s {t['again']:13.3f}s "
              f"{t['again'] / base['again']:10.1f}x")
    for name in CAMERAS:
        print(f"  {name}: {patches[name]}")


if __name__ == "__main__":
    main()
