"""Speed and accuracy of the camera models' per-pixel solve and of project / unproject (patchwrap/cameras/).

For three distorted cameras, the KITTI-360 image_02 MEI camera (1400x1400, from
../shared/data/kitti360_fisheye/manifest.json; its calibration written here when the data is absent), a
190-degree Kannala-Brandt fisheye (1024x1024) and an OpenCV camera (1920x1080, k1=-0.3, k2=0.1, p1=1e-3,
p2=-5e-4), prints the median over ``--repeats`` of:

  - ``valid_mask()`` then ``pixel_rays()`` on a fresh camera each repeat (no cached solve), wall and CPU
    seconds (the machine may be shared: CPU seconds are the steadier figure);
  - ``unproject`` of ``--points`` random pixel positions inside the image and ``project`` of the rays it
    returns (numpy float64);

and the largest re-projection error (pixels) over the valid pixels of the image (``project`` of
``pixel_rays()`` against the pixel centres) and over the valid unprojected points, against the contract
of 1e-6 px in float64. No timing is asserted anywhere. Run: ``python evals/bench_cameras.py [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from patchwrap.cameras import Camera, Fisheye, Mei, OpenCV, camera_from_dict

MANIFEST = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti360_fisheye" / "manifest.json"
# KITTI-360 image_02.yaml (the manifest's camera block), used only when the data is absent
KITTI360 = dict(fx=1336.3220825849971, fy=1335.7883350012958, cx=716.9432351012632, cy=705.7649830822158,
                xi=2.213404750785489, k1=0.01679823566011368, k2=1.6548773243373522,
                p1=0.00042223943394772046, p2=0.00042462134260997584)


def kitti360() -> Camera:
    if MANIFEST.is_file():
        return camera_from_dict(json.loads(MANIFEST.read_text())[0]["camera"])
    return Mei(**KITTI360, width=1400, height=1400, max_angle=math.radians(100))


def fisheye190() -> Camera:
    return Fisheye(300.0, 301.0, 511.3, 512.6, 0.02, -0.005, 0.001, -2e-4, width=1024, height=1024,
                   max_angle=math.radians(95))


def opencv1080() -> Camera:
    return OpenCV(1000.0, 1002.0, 959.7, 539.6, k1=-0.3, k2=0.1, p1=1e-3, p2=-5e-4, width=1920, height=1080)


CAMERAS: dict[str, Callable[[], Camera]] = {
    "mei kitti360 1400x1400": kitti360,
    "kannala-brandt 190deg 1024x1024": fisheye190,
    "opencv 1920x1080": opencv1080,
}


def timed(fn: Callable[[], object]) -> tuple[float, float, object]:
    """(wall seconds, CPU seconds of this process, result) of fn()."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - wall, time.process_time() - cpu, out


def grid_error(camera: Camera) -> float:
    """Largest re-projection error (px) over the valid pixels: project(pixel_rays) against the pixel centres."""
    rays, valid = camera.pixel_rays()
    xy, ok = camera.project(rays.numpy())
    ys, xs = np.mgrid[0 : camera.height, 0 : camera.width]
    err = np.hypot(xy[..., 0] - xs, xy[..., 1] - ys)
    valid = valid.numpy()
    assert ok[valid].all(), "a valid pixel's ray does not project"
    return float(err[valid].max()) if valid.any() else 0.0


def bench(name: str, make: Callable[[], Camera], repeats: int, points: int, rng: np.random.Generator) -> None:
    mask_wall, mask_cpu, rays_wall, rays_cpu = [], [], [], []
    for _ in range(repeats):
        camera = make()  # fresh: nothing cached
        w, c, valid = timed(camera.valid_mask)
        mask_wall.append(w)
        mask_cpu.append(c)
        w, c, _ = timed(camera.pixel_rays)
        rays_wall.append(w)
        rays_cpu.append(c)
    both_wall = [a + b for a, b in zip(mask_wall, rays_wall)]
    both_cpu = [a + b for a, b in zip(mask_cpu, rays_cpu)]
    xy = np.stack((rng.uniform(-0.5, camera.width - 0.5, points), rng.uniform(-0.5, camera.height - 0.5, points)), axis=-1)
    un_wall, un_cpu, pr_wall, pr_cpu = [], [], [], []
    for _ in range(repeats):
        w, c, (rays, ok) = timed(lambda: camera.unproject(xy))
        un_wall.append(w)
        un_cpu.append(c)
        w, c, (back, _) = timed(lambda rays=rays: camera.project(rays))
        pr_wall.append(w)
        pr_cpu.append(c)
    point_err = float(np.hypot(*(back - xy)[ok].T).max()) if ok.any() else 0.0
    med = statistics.median
    print(f"{name}  ({camera.width * camera.height / 1e6:.2f} M pixels, {float(np.mean(valid)):.1%} valid)")
    print(f"  valid_mask + pixel_rays   wall {med(both_wall):6.3f} s   cpu {med(both_cpu):6.3f} s"
          f"   (valid_mask {med(mask_cpu):.3f} s cpu, then pixel_rays {med(rays_cpu):.3f} s cpu)")
    print(f"  unproject {points / 1e6:.1f} M points      wall {med(un_wall):6.3f} s   cpu {med(un_cpu):6.3f} s"
          f"   ({ok.mean():.1%} valid)")
    print(f"  project {points / 1e6:.1f} M points        wall {med(pr_wall):6.3f} s   cpu {med(pr_cpu):6.3f} s")
    print(f"  max re-projection error   valid pixels {grid_error(make()):.2e} px   valid points {point_err:.2e} px"
          "   (contract: < 1e-6 px)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="repeats per figure (median reported)")
    parser.add_argument("--points", type=int, default=2_000_000, help="points for project / unproject")
    args = parser.parse_args()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load average {load:.2f}; "
          f"numpy {np.__version__}, torch {torch.__version__}; median of {args.repeats} repeats")
    rng = np.random.default_rng(0)
    for name, make in CAMERAS.items():
        bench(name, make, args.repeats, args.points, rng)


if __name__ == "__main__":
    main()
