"""Overhead of patchwrap's patch pipeline against the model's own forward pass and a full-image pass.

For a 375x1242 KITTI frame (or a random image of that size when the data is absent) and three warp
layouts, times with ``time.perf_counter`` (median of ``--repeats`` after one warm-up):

  (a) the model's forward over the layout's patches alone (patches extracted once, same batch size
      as the wrapper, under ``torch.no_grad()``);
  (b) the whole ``PatchWrapper.predict`` (numpy image in, numpy depth out; the layout is cached);
  (c) the model's forward on the full image padded to a multiple of 32 (384x1248);
  (d) ``PatchWrapper.predict`` with a model that returns at once (``torch.ones``): the pipeline's own cost;

and the ratios b/a, (a+d)/a, b/c, d/b. The model is a random-weight timm ResNet-50 encoder with a light
FPN-style decoder (nothing is downloaded). Run: ``python evals/bench_overhead.py [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import math
import os
import platform
import pstats
import statistics
import sys
import time
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

import patchwrap
from patchwrap import PatchLayout, PatchWrapper, extract_patches

KITTI_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti_raw"
KITTI_FRAME = "rgb/0000000005.png"
IMAGE_SIZE = (375, 1242)
KITTI_K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
REFERENCE = ("seed paper table 10: pipeline ran 14% slower than full-image "
             "(32.4 vs 28.4 FPS, ResNet-50, GPU), i.e. b/c ~ 1.14")
AMP = {"float32": None, "float16": torch.float16, "bfloat16": torch.bfloat16}


# ---------------------------------------------------------------------------------------------
# The model: timm ResNet-50 features + a light FPN decoder, random weights.


class ResNet50Depth(nn.Module):
    """``model(images (b, 3, h, w) in [0, 1], K (b, 3, 3)) -> (b, 1, h, w)`` positive depth.

    Random weights (``pretrained=False``); any input size (the top-down path resizes to each
    lateral map's size, the head back to the input size). K is accepted and ignored.
    """

    def __init__(self, channels: int = 64) -> None:
        super().__init__()
        import timm

        self.encoder = timm.create_model("resnet50", pretrained=False, features_only=True, out_indices=(1, 2, 3, 4))
        self.lateral = nn.ModuleList(nn.Conv2d(c, channels, 1) for c in self.encoder.feature_info.channels())
        self.head = nn.Conv2d(channels, 1, 3, padding=1)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def forward(self, images: torch.Tensor, K: torch.Tensor | None = None) -> torch.Tensor:
        feats = self.encoder((images - self.mean) / self.std)
        lats = [conv(f) for conv, f in zip(self.lateral, feats)]
        p = lats[-1]
        for lat in reversed(lats[:-1]):
            p = lat + F.interpolate(p, size=lat.shape[-2:], mode="bilinear", align_corners=False)
        y = self.head(p)
        y = F.interpolate(y, size=images.shape[-2:], mode="bilinear", align_corners=False)
        return F.softplus(y.float()) + 0.1


def instant_model(images: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """A model that returns at once: depth 1 everywhere."""
    return torch.ones((images.shape[0], images.shape[2], images.shape[3]), dtype=torch.float32, device=images.device)


# ---------------------------------------------------------------------------------------------


def load_image() -> tuple[np.ndarray, np.ndarray, str]:
    """(H, W, 3) uint8 RGB, K (3, 3) and where they came from."""
    path = KITTI_DIR / KITTI_FRAME
    if path.is_file():
        K = KITTI_K
        manifest = KITTI_DIR / "manifest.json"
        if manifest.is_file():
            for entry in json.loads(manifest.read_text()):
                if entry.get("image") == KITTI_FRAME:
                    K = np.asarray(entry["K"], dtype=np.float64)
                    break
        image = _read_rgb(path)
        if image is not None and image.shape[:2] == IMAGE_SIZE:
            return image, K, f"KITTI frame {path}"
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (*IMAGE_SIZE, 3), dtype=np.uint8), KITTI_K, "random uint8 image (KITTI frame absent)"


def _read_rgb(path: Path) -> np.ndarray | None:
    try:
        import cv2

        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is not None:
            return np.ascontiguousarray(bgr[..., ::-1])
    except ImportError:
        pass
    try:
        from PIL import Image

        return np.asarray(Image.open(path).convert("RGB"))
    except (ImportError, OSError, ValueError):
        return None


class Timer:
    def __init__(self, device: torch.device) -> None:
        self.cuda = device.type == "cuda"

    def sync(self) -> None:
        if self.cuda:
            torch.cuda.synchronize()

    def once(self, fn: Callable[[], object]) -> float:
        self.sync()
        t0 = time.perf_counter()
        fn()
        self.sync()
        return time.perf_counter() - t0


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return f"{device} ({torch.cuda.get_device_name(device)})"
    return f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} logical cores)"


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=5, help="timed repetitions per measurement, median reported (default 5)")
    p.add_argument("--threads", type=int, default=os.cpu_count(), help="torch.set_num_threads (default os.cpu_count())")
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda[:i] when available")
    p.add_argument("--batch-size", type=int, default=16, help="patches per model call, wrapper and (a) alike (default 16)")
    p.add_argument("--dtype", choices=sorted(AMP), default="float32",
                   help="autocast dtype for the model (float32 = no autocast; float16 needs cuda)")
    p.add_argument("--budget-s", type=float, default=240.0,
                   help="wall-clock budget of the whole run; repeats are reduced to fit it (default 240)")
    p.add_argument("--profile", action="store_true",
                   help="also cProfile PatchWrapper.predict with the instant model on each layout")
    p.add_argument("--profile-top", type=int, default=10, help="entries printed per profile (default 10)")
    args = p.parse_args(argv)
    if args.repeats < 1 or args.threads < 1 or args.batch_size < 1:
        p.error("--repeats, --threads and --batch-size must be >= 1")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        p.error(f"--device {args.device}: CUDA is not available")
    if not args.device.startswith(("cpu", "cuda")):
        p.error(f"--device must be cpu or cuda[:i], got {args.device!r}")
    if args.dtype == "float16" and not args.device.startswith("cuda"):
        p.error("--dtype float16 needs --device cuda")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    t_start = time.perf_counter()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    amp_dtype = AMP[args.dtype]
    timer = Timer(device)

    image, K, source = load_image()
    H, W = image.shape[:2]
    model = ResNet50Depth().to(device).eval()
    wrapper_kw = {"batch_size": args.batch_size, "dtype": None if amp_dtype is None else args.dtype}

    def autocast():
        return torch.autocast(device.type, dtype=amp_dtype) if amp_dtype is not None else nullcontext()

    # layouts: (label, wrapper kwargs, note)
    specs: list[tuple[str, dict, str]] = [("(1) default warp", {}, "PatchWrapper(model).plan(...)")]
    try:
        PatchWrapper(instant_model, patch_size=(352, 352)).plan((H, W), K)
        specs.append(("(2) warp 352x352", {"patch_size": (352, 352)}, "patch_size=(352, 352), padding=0"))
    except ValueError as exc:
        specs.append(("(2) warp 352x352", {"patch_size": (352, 352), "padding": 0.1},
                      (f"patch_size=(352, 352): no admissible layout at padding=0 ({exc.args[0][:60]}...), "
                       "so padding=0.1")))
    specs.append(("(3) 9 x 300x300", {"patch_size": (300, 300), "num_patches": 9},
                  "patch_size=(300, 300), num_patches=9"))

    cases = []
    for label, kw, note in specs:
        wrapper = PatchWrapper(model, **kw, **wrapper_kw)
        t0 = time.perf_counter()
        layout: PatchLayout = wrapper.plan((H, W), K)
        plan_s = time.perf_counter() - t0
        instant = PatchWrapper(instant_model, **kw, **wrapper_kw)
        instant.plan((H, W), K)
        cases.append({"label": label, "note": note, "wrapper": wrapper, "instant": instant, "layout": layout,
                      "plan_s": plan_s})

    img_t = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div(255.0).to(device)

    def model_on_patches(layout: PatchLayout) -> Callable[[], None]:
        patches = extract_patches(img_t, layout)
        K_p = layout.K_patches(dtype=torch.float32, device=device)

        def run() -> None:
            with torch.no_grad(), autocast():
                for s in range(0, len(patches), args.batch_size):
                    model(patches[s : s + args.batch_size], K_p[s : s + args.batch_size])

        return run

    H32, W32 = math.ceil(H / 32) * 32, math.ceil(W / 32) * 32
    full_in = F.pad(img_t[None], (0, W32 - W, 0, H32 - H))
    full_K = torch.as_tensor(K, dtype=torch.float32, device=device)[None]

    def full_image() -> None:
        with torch.no_grad(), autocast():
            model(full_in, full_K)

    measures: list[tuple[str, Callable[[], object]]] = [("c", full_image)]
    for i, case in enumerate(cases):
        measures += [(f"a{i}", model_on_patches(case["layout"])),
                     (f"b{i}", lambda w=case["wrapper"]: w.predict(image, K)),
                     (f"d{i}", lambda w=case["instant"]: w.predict(image, K))]

    # warm-up (one call each), then rounds of every measurement in turn (round-robin, so that a drift
    # of the machine's speed hits all of them alike) while the budget allows
    for _, fn in measures:
        timer.once(fn)
    deadline = t_start + args.budget_s - (20.0 if args.profile else 0.0)
    samples: dict[str, list[float]] = {name: [] for name, _ in measures}
    wall0, cpu0 = time.perf_counter(), time.process_time()
    last_round = 0.0
    for r in range(args.repeats):
        if r >= 1 and time.perf_counter() + last_round > deadline:
            break
        t0 = time.perf_counter()
        for name, fn in measures:
            samples[name].append(timer.once(fn))
        last_round = time.perf_counter() - t0
    timed_wall, timed_cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    repeats = len(samples["c"])
    times = {name: statistics.median(v) for name, v in samples.items()}
    spread = {name: (max(v) - min(v)) / statistics.median(v) for name, v in samples.items()}

    # sanity: the wrapper's output is a full-size depth map
    pred = cases[0]["wrapper"].predict(image, K)
    assert pred.depth.shape == (H, W), pred.depth.shape

    # ------------------------------------------------------------------------------- report
    print("patchwrap overhead benchmark")
    print(f"reference: {REFERENCE}")
    print(f"device: {device_name(device)}; torch {torch.__version__}; timm {_timm_version()}; "
          f"patchwrap {patchwrap.__version__}; python {platform.python_version()}")
    print(f"threads: {torch.get_num_threads()}; batch size: {args.batch_size}; dtype: {args.dtype}"
          f"{'' if amp_dtype is None else ' (autocast)'}; repeats: {repeats} (median, after 1 warm-up, round-robin)"
          + (f" -- reduced from {args.repeats} to fit --budget-s {args.budget_s:g}" if repeats < args.repeats else ""))
    print(f"image: {source}, {H}x{W}; K fx={K[0, 0]:.4f} fy={K[1, 1]:.4f} cx={K[0, 2]:.4f} cy={K[1, 2]:.4f}")
    print("model: timm resnet50 (pretrained=False, features_only, out_indices=(1,2,3,4)) + 1x1 laterals to 64 ch, "
          "FPN upsample-add to stride 4, 3x3 head, bilinear to input, softplus+0.1; random weights, eval mode")
    print("(a) model forward on the layout's patches (extracted once, same batches as the wrapper)")
    print("(b) PatchWrapper.predict, whole (numpy in/out; layout cached)")
    print(f"(c) model forward on the full image padded to {H32}x{W32} (batch 1)")
    print("(d) PatchWrapper.predict with an instant model (torch.ones): the pipeline's own cost")
    print()
    print("layouts:")
    for case in cases:
        print(f"  {case['label']}: {case['layout'].describe()}")
        print(f"      {case['note']}; planned in {1000 * case['plan_s']:.0f} ms (first call, then cached)")
    print()
    head = (f"{'layout':<18} {'patches':>7} {'patch px':>9} {'(a) ms':>9} {'(b) ms':>9} {'(c) ms':>9} {'(d) ms':>8} "
            f"{'b/a':>6} {'(a+d)/a':>8} {'b/c':>6} {'d/b':>6}")
    print(head)
    print("-" * len(head))
    c = times["c"]
    for i, case in enumerate(cases):
        lay = case["layout"]
        a, b, d = times[f"a{i}"], times[f"b{i}"], times[f"d{i}"]
        px = len(lay) * lay.patch_size[0] * lay.patch_size[1]
        print(f"{case['label']:<18} {len(lay):>7} {px:>9} {1000 * a:>9.1f} {1000 * b:>9.1f} {1000 * c:>9.1f} "
              f"{1000 * d:>8.1f} {b / a:>6.2f} {(a + d) / a:>8.2f} {b / c:>6.2f} {d / b:>6.2f}")
    print(f"{'full image':<18} {1:>7} {H32 * W32:>9} {'':>9} {'':>9} {1000 * c:>9.1f}")
    print()
    print("b/a: wrapper vs the model alone on the same patches; (a+d)/a: the same from the pipeline's own cost, "
          "steadier on a loaded machine; b/c: pipeline vs one full-image pass (paper: ~1.14); "
          "d/b: share of (b) spent outside the model.")
    worst = max(spread, key=spread.get)
    print(f"timed rounds: wall {timed_wall:.1f} s, process CPU {timed_cpu:.1f} s "
          f"({100 * timed_cpu / (timed_wall * torch.get_num_threads()):.0f}% of {torch.get_num_threads()} threads x wall); "
          f"largest (max-min)/median over repeats: {100 * spread[worst]:.0f}% ({_pretty(worst, cases)}); "
          f"total run {time.perf_counter() - t_start:.0f} s")

    if args.profile:
        for case in cases:
            prof = cProfile.Profile()
            w = case["instant"]
            prof.enable()
            for _ in range(3):
                w.predict(image, K)
            prof.disable()
            out = io.StringIO()
            pstats.Stats(prof, stream=out).sort_stats("cumulative").print_stats(args.profile_top)
            print()
            print(f"cProfile, 3 x PatchWrapper.predict with the instant model, {case['label']}, "
                  f"top {args.profile_top} by cumulative time:")
            print(_trim_pstats(out.getvalue()))
    return 0


def _pretty(name: str, cases: list[dict]) -> str:
    """'b1' -> '(b) of (2) warp 352x352'; 'c' -> '(c)'."""
    return f"({name[0]})" if len(name) == 1 else f"({name[0]}) of {cases[int(name[1:])]['label']}"


def _timm_version() -> str:
    import timm

    return timm.__version__


def _trim_pstats(text: str) -> str:
    lines = text.strip("\n").splitlines()
    for i, line in enumerate(lines):
        if line.lstrip().startswith("ncalls"):
            return "\n".join(lines[i:])
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
