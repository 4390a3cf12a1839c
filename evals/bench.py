"""Side-by-side benchmark of patchwrap's pipeline against MONAI's ``sliding_window_inference`` (issue 13, point 5).

What it measures (each section selectable with ``--sections``; 1 torch thread unless ``--threads``):

- ``pipeline``: the pipeline's own cost, with a zero-cost model (it returns a constant depth tensor at once):
  patchwrap ``crop``, patchwrap ``warp`` and MONAI ``sliding_window_inference(mode="gaussian")`` on the same
  torch float (3, H, W) input, at 375x1242 (a KITTI frame when /work/shared/data/kitti_raw has one, else
  random) and at 2160x3840 (random, f = W/2, principal point at the centre). Crop and MONAI use the same
  windows (KITTI: 4 of 375x448; 4K: the crop planner's grid of 288x448, MONAI's overlap chosen to give the
  same grid; the offsets of both are printed). Warp uses 288x448 patches at f' = the image focal, as many as
  its planner picks (rows as needed to cover the height).
- ``network``: ``PatchWrapper(ResNet50Depth).predict`` over the model alone on the same patches
  (``evals/bench_overhead.py``'s random-weight timm ResNet-50 + light decoder; KITTI, default warp layout).
- ``align``: the cost of per-patch scale alignment (issue 14): ``PatchWrapper(ResNet50Depth).predict`` on the
  KITTI frame's default warp layout with ``align`` none / overlap / anchor, interleaved, and ``align_patches``
  alone on the depths predict held (without and with the anchor); the overhead as a fraction of predict (goal:
  overlap <= 5%; anchor adds one model call on the whole image), then the same with the zero-cost model. About
  45 s on 2 cores.
- ``sizes``: 375x1242, 1080x1920, 2160x3840, 4320x7680 with 288x448 patches at f' = f = W/2 (90 degrees
  horizontal FOV), rows as needed, zero-cost model: ms per megapixel for warp, crop and MONAI (288x448 roi,
  the crop's grid), the first (cold, planning included) call, and the peak RSS increase of one call, measured
  in a fresh child process per (size, variant) (``--child``).
- ``planning``: ms per uncached plan (a new K / camera per repeat, focal perturbed by 1e-6 relative, planner
  memo ``patchwrap.planning.intervals._INTERVALS`` cleared): default pinhole (KITTI K), UniDepth- and Metric3D-like
  constraints (their adapters' defaults), two rows, fisheyes (Kannala-Brandt 190 deg, KITTI-360 MEI) and a
  full equirectangular panorama.
- ``cuda`` (only with a GPU): predict over the model alone for a ViT-S-sized model (timm
  ``vit_small_patch16_224``, dynamic image size, random weights, linear depth head) on KITTI warp patches,
  the pipeline-only MONAI comparison on the GPU (``torch.cuda.synchronize`` around every timing), and
  float16 / bfloat16 autocast (``PatchWrapper(dtype=...)``). ``--sections cuda`` is estimated at 1-2 minutes on an
  H100 (CUDA start-up, timm model build, 13 rounds per dtype, the 4K layout planned on the CPU in about a second);
  it has been exercised on a CPU device only (``gpu_comparison(args, swi, torch.device("cpu"))``).

Run::

    pip install -e '.[bench]'          # MONAI, for its columns; without it they are skipped with a note
    python -m patchwrap.evals.bench    # all CPU sections (cuda too when a GPU is there); ~10 min on 2 cores
    python -m patchwrap.evals.bench --sections pipeline,planning --repeats 9 --out outputs/bench.json
    python -m patchwrap.evals.bench --quick   # tiny sizes, 1 repeat: a smoke test

Reading the ratios: every timing is the median of interleaved repeats (A B C A B C ..., after a warm-up, with
layouts cached as on a user's second call), with its IQR. ``crop / MONAI`` divides the times of the same
windows. Warp patches cannot take a 375-high image's full height, so ``warp / MONAI`` divides the costs per
model-input pixel (ms per megapixel of patch / window pixels). A ratio below its goal (crop 1.5, warp 3,
predict/model 1.10 on CPU and 1.03 on CUDA, flatness over sizes 1.5) meets it. On a loaded machine take the
ratios more seriously than the times: the load average at start and end is printed with the machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

SECTIONS = ("pipeline", "network", "align", "sizes", "planning", "cuda")
CPU_SECTIONS = ("pipeline", "network", "align", "sizes", "planning")
KITTI_SIZE = (375, 1242)
PATCH = (288, 448)
KITTI_CROP_WIDTH = 448
KITTI_CROPS = 4
ISSUE_OVERLAP = (0.0, 0.4085)
SIZES = ((375, 1242), (1080, 1920), (2160, 3840), (4320, 7680))
ROW_OVERLAP = 0.1
#: Warp rows per size where ``rows_for`` is not the best (planner coverage at 288x448, f' = f = W/2): at 375x1242 two
#: rows of warp patches cover 0.71 of the image, less than one row (0.82); three cover 0.91.
WARP_ROWS = {(375, 1242): 3}
QUICK_PATCH = (32, 48)
QUICK_SIZES = ((64, 160), (96, 240))
GOALS = {"crop": 1.5, "warp": 3.0, "network": 1.10, "cuda_network": 1.03, "flatness": 1.5,
         "plan_single_ms": 20.0, "plan_multi_ms": 100.0, "align_overlap": 0.05}
MONAI_MISSING = "MONAI is not installed (pip install -e '.[bench]'): its columns are skipped"
CHILD_TAG = "BENCH_CHILD_RESULT "


# ---------------------------------------------------------------------------------------------------- models


def zero_model(images: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Zero-cost depth model: depth 1 everywhere, (b, h, w), at once."""
    return torch.ones((images.shape[0], images.shape[2], images.shape[3]), dtype=torch.float32, device=images.device)


def zero_predictor(windows: torch.Tensor) -> torch.Tensor:
    """MONAI's zero-cost predictor: one channel of 1, (b, 1, h, w)."""
    return torch.ones((windows.shape[0], 1, windows.shape[2], windows.shape[3]), dtype=torch.float32,
                      device=windows.device)


class ViTSDepth(torch.nn.Module):
    """ViT-S/16 (timm ``vit_small_patch16_224``, dynamic image size, random weights) + a linear head giving
    16x16 depth values per token: ``model(images (b, 3, h, w), K) -> (b, 1, h, w)``, h and w multiples of 16."""

    def __init__(self) -> None:
        super().__init__()
        import timm

        self.encoder = timm.create_model("vit_small_patch16_224", pretrained=False, num_classes=0,
                                         dynamic_img_size=True)
        self.head = torch.nn.Linear(self.encoder.embed_dim, 16 * 16)
        self.prefix = int(getattr(self.encoder, "num_prefix_tokens", 1))

    def forward(self, images: torch.Tensor, K: Optional[torch.Tensor] = None) -> torch.Tensor:
        b, _, h, w = images.shape
        tokens = self.encoder.forward_features(images)[:, self.prefix:]
        y = self.head(tokens).transpose(1, 2).reshape(b, 256, h // 16, w // 16)
        return torch.nn.functional.softplus(torch.nn.functional.pixel_shuffle(y, 16).float()) + 0.1


# ---------------------------------------------------------------------------------------------------- machine


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo, else platform.processor()."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_average() -> Optional[list[float]]:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except (OSError, AttributeError):
        return None


def machine_info(monai_version: Optional[str]) -> dict[str, Any]:
    info = {"platform": platform.platform(), "python": platform.python_version(), "cpu": cpu_model(),
            "cores": os.cpu_count(), "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "monai": monai_version, "load_start": load_average(), "gpu": None}
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def load_monai() -> tuple[Optional[Callable[..., Any]], Optional[str]]:
    """(sliding_window_inference, version), or (None, None) when MONAI is not installed."""
    try:
        import monai
        from monai.inferers import sliding_window_inference
    except ImportError:
        return None, None
    return sliding_window_inference, str(monai.__version__)


# ---------------------------------------------------------------------------------------------------- timing


def sync_for(device: torch.device) -> Callable[[], None]:
    return torch.cuda.synchronize if device.type == "cuda" else (lambda: None)


def time_once(fn: Callable[[], object], sync: Callable[[], None]) -> float:
    sync()
    t0 = time.perf_counter()
    fn()
    sync()
    return time.perf_counter() - t0


def interleaved(fns: dict[str, Callable[[], object]], repeats: int, sync: Callable[[], None],
                warmup: int = 1) -> dict[str, list[float]]:
    """Seconds per call of each function, ``repeats`` rounds of A B C ... after ``warmup`` rounds."""
    for _ in range(warmup):
        for fn in fns.values():
            time_once(fn, sync)
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            samples[name].append(time_once(fn, sync))
    return samples


def summary(seconds: Sequence[float]) -> dict[str, float]:
    """Median, quartiles, min and max in ms."""
    ms = sorted(1000.0 * s for s in seconds)
    q1, q3 = (statistics.quantiles(ms, n=4, method="inclusive")[::2] if len(ms) > 1 else (ms[0], ms[0]))
    return {"median_ms": statistics.median(ms), "q1_ms": q1, "q3_ms": q3, "min_ms": ms[0], "max_ms": ms[-1],
            "n": len(ms)}


def spread(s: dict[str, float]) -> str:
    return f"{s['q1_ms']:.1f}-{s['q3_ms']:.1f}"


# ---------------------------------------------------------------------------------------------------- cases


def centred_K(size: tuple[int, int], focal: Optional[float] = None) -> np.ndarray:
    """Pinhole K with f = W/2 (90 degrees horizontal FOV) unless given, principal point at the centre."""
    H, W = size
    f = W / 2 if focal is None else focal
    return np.array([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]])


def rows_for(height: int, patch_height: int, overlap: float = ROW_OVERLAP) -> int:
    """Fewest rows of ``patch_height`` that cover ``height`` with adjacent rows overlapping by ``overlap``."""
    if height <= patch_height:
        return 1
    return 1 + math.ceil((height - patch_height) / (patch_height * (1.0 - overlap)))


def matched_overlap(extent: int, roi: int, starts: Sequence[int]) -> float:
    """MONAI overlap along one axis giving ``len(starts)`` windows of ``roi`` over ``extent`` (MONAI's interval is
    ``int(roi * (1 - overlap))``; half a pixel of margin keeps the truncation on the intended integer)."""
    n = len(set(starts))
    if n <= 1 or roi >= extent:
        return 0.0
    interval = math.ceil((extent - roi) / (n - 1))
    return max(0.0, 1.0 - (interval + 0.5) / roi)


def random_image(size: tuple[int, int], seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand((3, *size), generator=g)


def kitti_image(quick: bool) -> tuple[torch.Tensor, np.ndarray, str]:
    """Float (3, H, W) in [0, 1], K and its source: the KITTI frame of bench_overhead, else random."""
    from .bench_overhead import KITTI_K, load_image

    if quick:
        size = QUICK_SIZES[0]
        return random_image(size), centred_K(size, size[1] / 2.0), f"random {size[0]}x{size[1]} (quick)"
    image, K, source = load_image()
    img = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div(255.0).contiguous()
    return img, np.asarray(K if K is not None else KITTI_K, dtype=np.float64), source


@dataclass
class Case:
    """One image and the three variants' settings: crop (and MONAI on the same windows) and warp."""

    name: str
    image: torch.Tensor
    K: np.ndarray
    source: str
    crop_kw: dict[str, Any]
    warp_kw: dict[str, Any]
    roi: tuple[int, int]
    notes: list[str] = field(default_factory=list)

    @property
    def size(self) -> tuple[int, int]:
        return int(self.image.shape[-2]), int(self.image.shape[-1])


def kitti_case(quick: bool) -> Case:
    img, K, source = kitti_image(quick)
    H, W = img.shape[-2:]
    patch = QUICK_PATCH if quick else PATCH
    crop_w = QUICK_PATCH[1] * 2 if quick else KITTI_CROP_WIDTH
    return Case("kitti", img, K, source,
                crop_kw={"method": "crop", "patch_size": (H, crop_w), "num_patches": KITTI_CROPS},
                warp_kw={"method": "warp", "patch_size": patch, "focal": float(K[0, 0]), "rows": 1},
                roi=(H, crop_w))


def grid_case(size: tuple[int, int], quick: bool) -> Case:
    """Random image, f = W/2; crop and warp with 288x448 patches (f' = f), rows as needed (``rows_for``; warp:
    ``WARP_ROWS`` where set)."""
    patch = QUICK_PATCH if quick else PATCH
    K = centred_K(size)
    rows = rows_for(size[0], patch[0])
    warp_rows = rows if quick else WARP_ROWS.get(tuple(size), rows)
    return Case(f"{size[0]}x{size[1]}", random_image(size), K, "random",
                crop_kw={"method": "crop", "patch_size": patch, "rows": rows},
                warp_kw={"method": "warp", "patch_size": patch, "focal": float(K[0, 0]), "rows": warp_rows},
                roi=patch)


def clear_planner_memo() -> None:
    """Forget what a first call would not know: the planner's interval memo and the per-layout geometry."""
    from patchwrap.planning import intervals
    from patchwrap.sampling.geometry_cache import GEOMETRY_CACHE

    memo = getattr(intervals, "_INTERVALS", None)
    if memo is not None and hasattr(memo, "clear"):
        memo.clear()
    GEOMETRY_CACHE.clear()


def batch_for(patch: tuple[int, int]) -> int:
    from patchwrap.run import batch_patches

    return batch_patches("auto", patch)


def window_grid(layout: Any) -> tuple[list[int], list[int]]:
    """The crop layout's distinct (y offsets, x offsets)."""
    offs = [p.crop_offset for p in layout.patches]
    return sorted({int(o[1]) for o in offs}), sorted({int(o[0]) for o in offs})


def monai_windows(swi: Callable[..., Any], image: torch.Tensor, roi: tuple[int, int], overlap: tuple[float, float]
                  ) -> tuple[list[int], list[int], int]:
    """(distinct y starts, distinct x starts, window count) where MONAI places its windows."""
    seen: list[tuple[int, int]] = []

    def record(windows: torch.Tensor, where: list) -> torch.Tensor:
        seen.extend((int(s[2].start), int(s[3].start)) for s in where)
        return zero_predictor(windows)

    with torch.no_grad():
        swi(image[None], roi, 64, record, overlap=overlap, mode="gaussian", with_coord=True)
    return sorted({y for y, _ in seen}), sorted({x for _, x in seen}), len(seen)


@dataclass
class Runners:
    """Ready-to-call variants of one case, layouts planned (the first call, timed, is ``first_s``)."""

    fns: dict[str, Callable[[], object]]
    windows: dict[str, int]
    window_px: dict[str, int]
    first_s: dict[str, float]
    info: dict[str, Any]


def build_runners(case: Case, swi: Optional[Callable[..., Any]], device: torch.device,
                  variants: Sequence[str] = ("crop", "warp", "monai"), model: Callable = zero_model,
                  predictor: Callable = zero_predictor, dtype: Optional[str] = None) -> Runners:
    """Wrappers for crop and warp (first call timed, planning included) and MONAI on the crop's windows."""
    from patchwrap import PatchWrapper

    image = case.image.to(device)
    sync = sync_for(device)
    fns: dict[str, Callable[[], object]] = {}
    windows: dict[str, int] = {}
    window_px: dict[str, int] = {}
    first: dict[str, float] = {}
    info: dict[str, Any] = {"source": case.source, "size": list(case.size)}
    crop_layout = None
    for name, kw in (("crop", case.crop_kw), ("warp", case.warp_kw)):
        if name not in variants and not (name == "crop" and "monai" in variants):
            continue
        wrapper = PatchWrapper(model, batch_size=batch_for(kw["patch_size"]), device=device, dtype=dtype, **kw)
        clear_planner_memo()
        first[name] = time_once(lambda w=wrapper: w.predict(image, case.K), sync)
        layout = wrapper.plan(case.size, case.K)
        if name == "crop":
            crop_layout = layout
        info[name] = {"settings": {k: list(v) if isinstance(v, tuple) else v for k, v in kw.items()},
                      "patches": len(layout), "patch_size": list(layout.patch_size),
                      "coverage": float(layout.coverage)}
        if name in variants:
            fns[name] = lambda w=wrapper: w.predict(image, case.K)
            windows[name] = len(layout)
            window_px[name] = len(layout) * layout.patch_size[0] * layout.patch_size[1]
    if "monai" in variants:
        if swi is None:
            info["monai"] = {"skipped": MONAI_MISSING}
        else:
            ys, xs = window_grid(crop_layout)
            overlap = (matched_overlap(case.size[0], case.roi[0], ys), matched_overlap(case.size[1], case.roi[1], xs))
            my, mx, count = monai_windows(swi, image, case.roi, overlap)
            batch = batch_for(case.roi)
            monai_info = {"roi": list(case.roi), "overlap": [round(o, 6) for o in overlap], "windows": count,
                          "y_starts": my, "x_starts": mx, "crop_y_offsets": ys, "crop_x_offsets": xs,
                          "same_windows": (my, mx) == (ys, xs), "same_count": (len(my), len(mx)) == (len(ys), len(xs))}
            if case.name == "kitti":
                iy, ix, icount = monai_windows(swi, image, case.roi, ISSUE_OVERLAP)
                monai_info["issue_overlap"] = {"overlap": list(ISSUE_OVERLAP), "windows": icount, "x_starts": ix}

            def run_monai(ov: tuple[float, float] = overlap, b: int = batch) -> object:
                with torch.no_grad():
                    return swi(image[None], case.roi, b, predictor, overlap=ov, mode="gaussian")

            first["monai"] = time_once(run_monai, sync)
            fns["monai"] = run_monai
            windows["monai"] = count
            window_px["monai"] = count * case.roi[0] * case.roi[1]
            info["monai"] = monai_info
    return Runners(fns, windows, window_px, first, info)


def ratios(stats: dict[str, dict[str, float]], window_px: dict[str, int]) -> dict[str, Optional[float]]:
    """crop / MONAI (same windows) and warp / MONAI per model-input pixel."""
    out: dict[str, Optional[float]] = {"crop_over_monai": None, "warp_over_monai_per_input_px": None}
    if "monai" not in stats:
        return out
    m = stats["monai"]["median_ms"]
    if "crop" in stats:
        out["crop_over_monai"] = stats["crop"]["median_ms"] / m
    if "warp" in stats:
        per = {k: stats[k]["median_ms"] / window_px[k] for k in ("warp", "monai")}
        out["warp_over_monai_per_input_px"] = per["warp"] / per["monai"]
    return out


def compare(case: Case, swi: Optional[Callable[..., Any]], device: torch.device, repeats: int) -> dict[str, Any]:
    """Pipeline-only comparison of one case: interleaved timings, per-input-pixel costs and ratios."""
    run = build_runners(case, swi, device)
    samples = interleaved(run.fns, repeats, sync_for(device))
    stats = {k: summary(v) for k, v in samples.items()}
    for k, s in stats.items():
        s["windows"] = run.windows[k]
        s["input_mpx"] = run.window_px[k] / 1e6
        s["ms_per_input_mpx"] = s["median_ms"] / s["input_mpx"]
        s["ms_per_image_mpx"] = s["median_ms"] / (case.size[0] * case.size[1] / 1e6)
        s["first_call_ms"] = 1000.0 * run.first_s[k]
        s["coverage"] = run.info[k]["coverage"] if k in ("crop", "warp") else 1.0
    return {"case": case.name, "info": run.info, "stats": stats, "ratios": ratios(stats, run.window_px)}


# ---------------------------------------------------------------------------------------------------- report


def md_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    def cell(v: Any) -> str:
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 10 else f"{v:.1f}" if abs(v) < 1000 else f"{v:.0f}"
        return str(v)

    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def goal_text(value: Optional[float], goal: float) -> str:
    if value is None:
        return f"<= {goal:g} (n/a)"
    return f"<= {goal:g} ({'met' if value <= goal else 'missed'})"


def pipeline_table(results: Sequence[dict[str, Any]]) -> str:
    rows = []
    for res in results:
        st, r, info = res["stats"], res["ratios"], res["info"]
        for k in ("crop", "warp", "monai"):
            if k not in st:
                continue
            s = st[k]
            ratio, goal = {"crop": (r["crop_over_monai"], GOALS["crop"]),
                           "warp": (r["warp_over_monai_per_input_px"], GOALS["warp"])}.get(k, (None, None))
            window = info[k]["patch_size"] if k != "monai" else info["monai"]["roi"]
            rows.append([res["case"] if k == "crop" else "", k, s["windows"], f"{window[0]}x{window[1]}",
                         round(s["coverage"], 3), s["input_mpx"], s["median_ms"], spread(s), s["ms_per_input_mpx"],
                         ratio, "" if goal is None else goal_text(ratio, goal)])
    return md_table(["image", "variant", "windows", "window", "coverage", "input Mpx", "median ms", "IQR ms",
                     "ms / input Mpx", "ratio to MONAI", "goal"], rows)


def window_verdict(m: dict[str, Any]) -> str:
    if m["same_windows"]:
        return "the same windows"
    return "same grid, offsets differ" if m["same_count"] else "DIFFERENT grid"


def print_windows(res: dict[str, Any]) -> None:
    m = res["info"].get("monai", {})
    if "skipped" in m or not m:
        return
    print(f"- {res['case']}: crop x offsets {m['crop_x_offsets']}, y {m['crop_y_offsets']}; MONAI overlap "
          f"{tuple(m['overlap'])}: {m['windows']} windows, x starts {m['x_starts']}, y {m['y_starts']}"
          f" ({window_verdict(m)})")
    if "issue_overlap" in m:
        io = m["issue_overlap"]
        roi_w = m["roi"][1]
        print(f"  the issue's overlap {tuple(io['overlap'])} gives MONAI {io['windows']} windows at x {io['x_starts']} "
              f"(steps of int({roi_w} * (1 - {io['overlap'][1]})) = {int(roi_w * (1 - io['overlap'][1]))} px)")


# ---------------------------------------------------------------------------------------------------- sections


def section_pipeline(args: argparse.Namespace, swi: Optional[Callable[..., Any]]) -> dict[str, Any]:
    device = torch.device("cpu")
    big = QUICK_SIZES[1] if args.quick else (2160, 3840)
    results = [compare(kitti_case(args.quick), swi, device, args.repeats),
               compare(grid_case(big, args.quick), swi, device, args.repeats)]
    print("\n## Pipeline only (zero-cost model, CPU)\n")
    print(f"Input: the same torch float (3, H, W) tensor for all three; {args.threads} thread(s); median of "
          f"{args.repeats} interleaved repeats after a warm-up; layouts cached. crop/MONAI: same windows, time ratio; "
          "warp/MONAI: ratio of ms per model-input Mpx.\n")
    print(pipeline_table(results))
    print()
    for res in results:
        print_windows(res)
    if swi is None:
        print(f"\nNote: {MONAI_MISSING}.")
    return {"results": results, "monai_missing": swi is None}


def section_network(args: argparse.Namespace) -> dict[str, Any]:
    from patchwrap import PatchWrapper, extract_patches

    from .bench_overhead import ResNet50Depth

    torch.manual_seed(0)
    img, K, source = kitti_image(args.quick)
    model = ResNet50Depth().eval()
    wrapper = PatchWrapper(model)
    layout = wrapper.plan(tuple(img.shape[-2:]), K)
    batch = batch_for(layout.patch_size)
    wrapper = PatchWrapper(model, batch_size=batch)
    patches = extract_patches(img, wrapper.plan(tuple(img.shape[-2:]), K))
    K_p = layout.K_patches(dtype=torch.float32)

    def alone() -> None:
        with torch.no_grad():
            for s in range(0, len(patches), batch):
                model(patches[s : s + batch], K_p[s : s + batch])

    samples = interleaved({"predict": lambda: wrapper.predict(img, K), "model": alone}, args.repeats,
                          sync_for(torch.device("cpu")))
    stats = {k: summary(v) for k, v in samples.items()}
    ratio = stats["predict"]["median_ms"] / stats["model"]["median_ms"]
    print("\n## With a real network (ResNet-50 + light decoder, random weights, CPU)\n")
    print(f"Image: {source}; default warp layout: {len(layout)} x {layout.patch_size[0]}x{layout.patch_size[1]}, "
          f"batch {batch}; model alone on the same patches (extracted once, same batches).\n")
    print(md_table(["variant", "median ms", "IQR ms", "predict / model", "goal"],
                   [["predict", stats["predict"]["median_ms"], spread(stats["predict"]), ratio,
                     goal_text(ratio, GOALS["network"])],
                    ["model alone", stats["model"]["median_ms"], spread(stats["model"]), None, ""]]))
    return {"source": source, "patches": len(layout), "patch_size": list(layout.patch_size), "batch": batch,
            "stats": stats, "predict_over_model": ratio}


@contextmanager
def recorded_alignment() -> Iterator[list[tuple[Any, torch.Tensor, Optional[torch.Tensor]]]]:
    """Within it, every ``align_patches`` call of ``predict`` also records its (geometry, depths, anchor)."""
    from patchwrap import run as wrapper_module

    calls: list[tuple[Any, torch.Tensor, Optional[torch.Tensor]]] = []
    original = wrapper_module.align_patches

    def recording(geometry: Any, depths: torch.Tensor, anchor: Optional[torch.Tensor] = None, **kw: Any) -> Any:
        calls.append((geometry, depths.clone(), None if anchor is None else anchor.clone()))
        return original(geometry, depths, anchor, **kw)

    wrapper_module.align_patches = recording
    try:
        yield calls
    finally:
        wrapper_module.align_patches = original


def align_runs(model: Callable, img: torch.Tensor, K: np.ndarray, repeats: int
               ) -> tuple[dict[str, dict[str, float]], dict[str, Any]]:
    """Interleaved predict timings with align none / overlap / anchor (default warp layout), the alignment step
    alone (``align_patches`` on the depths predict held, with and without the anchor) and the layout's size."""
    from patchwrap import PatchWrapper
    from patchwrap.merging.align import align_patches

    size = tuple(img.shape[-2:])
    layout = PatchWrapper(model).plan(size, K)
    batch = batch_for(layout.patch_size)
    wrappers = {mode: PatchWrapper(model, batch_size=batch, align=mode) for mode in ("none", "overlap", "anchor")}
    with recorded_alignment() as calls:
        wrappers["anchor"].predict(img, K)
    geometry, depths, anchor = calls[-1]
    fns: dict[str, Callable[[], object]] = {f"predict {m}": (lambda w=w: w.predict(img, K)) for m, w in wrappers.items()}
    fns["align step"] = lambda: align_patches(geometry, depths)
    fns["align step (anchor)"] = lambda: align_patches(geometry, depths, anchor)
    stats = {k: summary(v) for k, v in interleaved(fns, repeats, sync_for(torch.device("cpu"))).items()}
    scales = wrappers["overlap"].predict(img, K).patch_scales
    info = {"patches": len(layout), "patch_size": list(layout.patch_size), "batch": batch,
            "pairs": int(len(scales.pairs)) if scales is not None else 0}
    return stats, info


def align_rows(stats: dict[str, dict[str, float]]) -> tuple[list[list[Any]], dict[str, float]]:
    """Table rows (ms, IQR, share of predict none) and the overhead fractions over predict with align none."""
    base = stats["predict none"]["median_ms"]
    rows = [[name, s["median_ms"], spread(s), s["median_ms"] / base] for name, s in stats.items()]
    overhead = {"overlap": stats["predict overlap"]["median_ms"] / base - 1.0,
                "anchor": stats["predict anchor"]["median_ms"] / base - 1.0,
                "step": stats["align step"]["median_ms"] / base,
                "step_anchor": stats["align step (anchor)"]["median_ms"] / base}
    return rows, overhead


def section_align(args: argparse.Namespace) -> dict[str, Any]:
    from .bench_overhead import ResNet50Depth

    torch.manual_seed(0)
    img, K, source = kitti_image(args.quick)
    network = ResNet50Depth().eval()
    out: dict[str, Any] = {"source": source, "goal_overlap": GOALS["align_overlap"]}
    print("\n## The cost of alignment (CPU)\n")
    for name, model in (("network", network), ("zero", zero_model)):
        stats, info = align_runs(model, img, K, args.repeats)
        rows, overhead = align_rows(stats)
        label = "ResNet-50 + light decoder (random weights)" if name == "network" else "zero-cost model"
        print(f"{label}; image: {source}; default warp layout: {info['patches']} x {info['patch_size'][0]}x"
              f"{info['patch_size'][1]}, batch {info['batch']}, {info['pairs']} overlapping pairs; median of "
              f"{args.repeats}, interleaved. ``align step``: ``align_patches`` alone on the depths predict held.\n")
        print(md_table(["variant", "median ms", "IQR ms", "/ predict none"], rows))
        goal = ""
        if name == "network":
            met = "met" if overhead["overlap"] <= GOALS["align_overlap"] else "missed"
            goal = f" (goal <= {100 * GOALS['align_overlap']:g}%: {met})"
        print(f"\noverlap adds {100 * overhead['overlap']:.1f}% to predict{goal}; anchor adds "
              f"{100 * overhead['anchor']:.1f}% (one more model call, on the whole image); the alignment step alone "
              f"is {100 * overhead['step']:.2f}% of predict ({100 * overhead['step_anchor']:.2f}% with the anchor)\n")
        out[name] = {**info, "stats": stats, "overhead": overhead}
    return out


def child_command(size: tuple[int, int], variant: str, args: argparse.Namespace) -> list[str]:
    spec = {"size": list(size), "variant": variant, "quick": bool(args.quick), "threads": args.threads}
    return [sys.executable, "-m", "patchwrap.evals.bench", "--child", json.dumps(spec)]


def run_child(size: tuple[int, int], variant: str, args: argparse.Namespace) -> dict[str, Any]:
    """Peak RSS of one cold and one warm call in a fresh process (``--child``)."""
    try:
        proc = subprocess.run(child_command(size, variant, args), capture_output=True, text=True, timeout=args.child_timeout,
                              env={**os.environ, "PYTHONWARNINGS": "ignore"})
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {args.child_timeout} s"}
    for line in proc.stdout.splitlines():
        if line.startswith(CHILD_TAG):
            return json.loads(line[len(CHILD_TAG):])
    return {"error": f"exit {proc.returncode}: {proc.stderr.strip().splitlines()[-1:] or ''}"}


def sizes_list(args: argparse.Namespace) -> list[tuple[int, int]]:
    return list(QUICK_SIZES if args.quick else SIZES)


def repeats_at(size: tuple[int, int], repeats: int) -> int:
    """Fewer repeats at 8K (one call of the current pipeline takes seconds there)."""
    return max(1, min(repeats, 2)) if size[0] * size[1] > 20e6 else repeats


def section_sizes(args: argparse.Namespace, swi: Optional[Callable[..., Any]]) -> dict[str, Any]:
    device = torch.device("cpu")
    variants = ("warp", "crop", "monai") if swi is not None else ("warp", "crop")
    rows_out = []
    results = []
    # --quick: no children (each pays the imports again) unless --children
    children = {s: variants for s in sizes_list(args)} if (args.children or not args.quick) else {}
    for size in sizes_list(args):
        case = grid_case(size, args.quick)
        res = compare(case, swi, device, repeats_at(size, args.repeats))
        res["rows"] = case.warp_kw["rows"]
        res["crop_rows"] = case.crop_kw["rows"]
        res["memory"] = {} if args.no_children else {v: run_child(size, v, args) for v in children.get(size, ())}
        results.append(res)
    flat = {}
    for k in ("warp", "crop", "monai"):
        vals = [r["stats"][k]["ms_per_input_mpx"] for r in results if k in r["stats"]]
        flat[k] = max(vals) / min(vals) if vals else None
    for r in results:
        st, mem = r["stats"], r["memory"]

        def mb(v: str, key: str, mem: dict = mem) -> Optional[float]:
            return mem.get(v, {}).get(key)

        rows_out.append([r["case"], f"{r['rows']} / {r['crop_rows']}",
                         *[st[k]["windows"] if k in st else None for k in ("warp", "crop", "monai")],
                         round(st["warp"]["coverage"], 3),
                         *[st[k]["ms_per_input_mpx"] if k in st else None for k in ("warp", "crop", "monai")],
                         *[st[k]["ms_per_image_mpx"] if k in st else None for k in ("warp", "crop", "monai")],
                         *[st[k]["first_call_ms"] / 1000 if k in st else None for k in ("warp", "crop")],
                         " / ".join("-" if mb(v, "cold_mb") is None else f"{mb(v, 'cold_mb'):.0f}" for v in variants),
                         " / ".join("-" if mb(v, "warm_mb") is None else f"{mb(v, 'warm_mb'):.0f}" for v in variants)])
    print("\n## Sizes (zero-cost model, CPU): scaling and memory\n")
    p = QUICK_PATCH if args.quick else PATCH
    print(f"{p[0]}x{p[1]} patches at f' = f = W/2 (90 deg HFOV), rows as needed (>= {ROW_OVERLAP:.0%} row overlap; "
          "warp: 3 rows at 375 px, where 2 cover less than 1); "
          f"MONAI: {p[0]}x{p[1]} roi on the crop's grid. Repeats: {args.repeats} (at most 2 at 8K). Peak RSS increase: fresh "
          f"process per (size, variant), VmHWM - VmRSS around one cold call (planning included) and one warm call "
          f"({' / '.join(variants)}).\n")
    print(md_table(["image", "rows warp / crop", "warp n", "crop n", "MONAI n", "warp coverage", "warp ms/input Mpx",
                    "crop ms/input Mpx", "MONAI ms/input Mpx", "warp ms/image Mpx", "crop ms/image Mpx", "MONAI ms/image Mpx",
                    "warp first call s", "crop first call s", "peak RSS cold MB", "peak RSS warm MB"], rows_out))
    print("\nFlatness, max/min of ms per input Mpx over sizes (goal <= 1.5): "
          + ", ".join(f"{k} {v:.2f}" for k, v in flat.items() if v is not None))
    for r in results:
        print_windows(r)
    errors = [f"{r['case']} {v}: {m['error']}" for r in results for v, m in r["memory"].items() if "error" in m]
    if errors:
        print("child errors: " + "; ".join(errors))
    if swi is None:
        print(f"\nNote: {MONAI_MISSING}.")
    return {"results": results, "flatness": flat, "monai_missing": swi is None}


def child_main(spec_json: str) -> int:
    """One (size, variant) in this fresh process: RSS before, peak after a cold call and after a warm call."""
    spec = json.loads(spec_json)
    torch.set_num_threads(int(spec.get("threads", 1)))
    size = tuple(spec["size"])
    variant = spec["variant"]
    case = grid_case(size, bool(spec.get("quick")))
    swi, _ = load_monai()
    if variant == "monai" and swi is None:
        print(CHILD_TAG + json.dumps({"error": MONAI_MISSING}))
        return 0
    fn = child_runner(case, variant, swi)
    rss0 = proc_status_mb("VmRSS")
    reset_peak()
    t0 = time.perf_counter()
    fn()
    cold_s = time.perf_counter() - t0
    peak_cold = peak_mb()
    rss1 = proc_status_mb("VmRSS")
    can_reset = reset_peak()
    t0 = time.perf_counter()
    fn()
    warm_s = time.perf_counter() - t0
    peak_warm = peak_mb()
    out = {"variant": variant, "size": list(size), "rss_before_mb": rss0, "cold_s": cold_s, "warm_s": warm_s,
           "cold_mb": None if rss0 is None else peak_cold - rss0,
           "warm_mb": None if (rss1 is None or not can_reset) else peak_warm - rss1}
    print(CHILD_TAG + json.dumps(out))
    return 0


def child_runner(case: Case, variant: str, swi: Optional[Callable[..., Any]]) -> Callable[[], object]:
    """The call the child measures; nothing planned yet (the first call plans)."""
    from patchwrap import PatchWrapper

    image = case.image
    if variant == "monai":
        from patchwrap import plan_layout

        lay = plan_layout(case.size, case.K, **case.crop_kw)
        ys, xs = window_grid(lay)
        overlap = (matched_overlap(case.size[0], case.roi[0], ys), matched_overlap(case.size[1], case.roi[1], xs))
        batch = batch_for(case.roi)
        del lay

        def run() -> object:
            with torch.no_grad():
                return swi(image[None], case.roi, batch, zero_predictor, overlap=overlap, mode="gaussian")

        return run
    kw = case.crop_kw if variant == "crop" else case.warp_kw
    wrapper = PatchWrapper(zero_model, batch_size=batch_for(kw["patch_size"]), **kw)
    return lambda: wrapper.predict(image, case.K)


def proc_status_mb(key: str) -> Optional[float]:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def peak_mb() -> float:
    hwm = proc_status_mb("VmHWM")
    if hwm is not None:
        return hwm
    import resource

    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024.0 * 1024.0) if sys.platform == "darwin" else rss / 1024.0


def reset_peak() -> bool:
    """Reset VmHWM to the current RSS (Linux: write 5 to /proc/self/clear_refs); False where impossible."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


# ---------------------------------------------------------------------------------------------------- planning


def adapter_constraints() -> dict[str, Any]:
    """UniDepth V2's and Metric3D v2's default constraints, from their adapters around checkpoint-less stand-ins."""
    from patchwrap.adapters.metric3d import Metric3DAdapter
    from patchwrap.adapters.unidepth import UniDepthAdapter

    class UniDepthShell(torch.nn.Module):
        def infer(self, *a: Any, **k: Any) -> None: ...

        def encode_decode(self, *a: Any, **k: Any) -> None: ...

    class Metric3DShell(torch.nn.Module):
        def inference(self, *a: Any, **k: Any) -> None: ...

    return {"unidepth": UniDepthAdapter(UniDepthShell()).constraints, "metric3d": Metric3DAdapter(Metric3DShell()).constraints}


def perturbed_camera(base: Any, i: int) -> Any:
    """A new K / camera object per repeat: focal times (1 + 1e-6 i); a panorama rotated by 1e-6 i rad."""
    import dataclasses

    from patchwrap.cameras import Equirectangular

    eps = 1e-6 * i
    if isinstance(base, np.ndarray):
        K = base.copy()
        K[0, 0] *= 1 + eps
        K[1, 1] *= 1 + eps
        return K
    if isinstance(base, Equirectangular):
        return dataclasses.replace(base, lon_min=base.lon_min + eps, lon_max=base.lon_max + eps)
    return dataclasses.replace(base, fx=base.fx * (1 + eps), fy=base.fy * (1 + eps))


def planning_cases(quick: bool) -> list[dict[str, Any]]:
    from patchwrap.cameras import Equirectangular

    from .bench_overhead import KITTI_K
    from .world import preset_source_camera

    c = adapter_constraints()
    cases = [{"name": "default pinhole (KITTI K)", "size": KITTI_SIZE, "camera": KITTI_K, "kw": {}, "goal": "single"},
             {"name": "UniDepth-like (x14, 0.2-0.6 Mpx, aspect 0.5-2.5)", "size": KITTI_SIZE, "camera": KITTI_K,
              "kw": {"constraints": c["unidepth"]}, "goal": "single"},
             {"name": "Metric3D-like (x28, canonical f 1000, budget 0.66 Mpx)", "size": KITTI_SIZE, "camera": KITTI_K,
              "kw": {"constraints": c["metric3d"]}, "goal": "single"},
             {"name": "two rows (KITTI K, rows=2)", "size": KITTI_SIZE, "camera": KITTI_K, "kw": {"rows": 2},
              "goal": "multi"},
             {"name": "fisheye 190 deg (Kannala-Brandt 1024x1024)", "camera": preset_source_camera("fisheye190"),
              "kw": {}, "goal": "multi"},
             {"name": "KITTI-360 MEI fisheye 1400x1400", "camera": preset_source_camera("kitti360"), "kw": {},
              "goal": "multi"},
             {"name": "panorama (equirectangular 1024x512)", "camera": Equirectangular(width=1024, height=512),
              "kw": {}, "goal": "multi"}]
    if quick:
        size = QUICK_SIZES[1]
        small = centred_K(size)
        cases = [{**cases[0], "name": f"default pinhole {size[0]}x{size[1]} (quick)", "size": size, "camera": small},
                 {**cases[4], "name": "fisheye 190 deg 128x128 (quick)", "camera": cases[4]["camera"].scaled(0.125)}]
    for case in cases:
        cam = case["camera"]
        if "size" not in case:
            case["size"] = (cam.height, cam.width)
    return cases


def section_planning(args: argparse.Namespace) -> dict[str, Any]:
    from patchwrap.planning.plan import _plan_layout

    cases = planning_cases(args.quick)
    samples: dict[str, list[float]] = {c["name"]: [] for c in cases}
    described: dict[str, str] = {}
    # warm-up round (imports, first-use tables) on a perturbation that is never timed (none with --quick), then
    # interleaved rounds
    for r in range(0 if args.quick else -1, args.repeats):
        for c in cases:
            cam = perturbed_camera(c["camera"], r + 2)
            clear_planner_memo()
            t0 = time.perf_counter()
            layout = _plan_layout(c["size"], cam, **c["kw"])
            dt = time.perf_counter() - t0
            if r >= 0:
                samples[c["name"]].append(dt)
            described[c["name"]] = f"{len(layout)} x {layout.patch_size[0]}x{layout.patch_size[1]}"
    rows, out = [], []
    for c in cases:
        s = summary(samples[c["name"]])
        goal = GOALS["plan_single_ms" if c["goal"] == "single" else "plan_multi_ms"]
        rows.append([c["name"], described[c["name"]], s["median_ms"], spread(s), goal_text(s["median_ms"], goal)])
        out.append({"name": c["name"], "layout": described[c["name"]], "goal_ms": goal, **s})
    print("\n## Planning (uncached, CPU)\n")
    print(f"ms per plan (median of {args.repeats}, interleaved): a new K / camera per repeat (focal x (1 + 1e-6 i); "
          "the panorama rotated by 1e-6 i rad), patchwrap.planning.intervals._INTERVALS cleared before each plan.\n")
    print(md_table(["layout", "patches", "median ms", "IQR ms", "goal ms"], rows))
    return {"cases": out}


# ---------------------------------------------------------------------------------------------------- cuda


def section_cuda(args: argparse.Namespace, swi: Optional[Callable[..., Any]]) -> dict[str, Any]:
    if not torch.cuda.is_available():
        print("\n## CUDA\n\nno GPU here: section skipped")
        return {"skipped": "no GPU here"}
    return gpu_comparison(args, swi, torch.device("cuda"))


def gpu_comparison(args: argparse.Namespace, swi: Optional[Callable[..., Any]], device: torch.device) -> dict[str, Any]:
    """The cuda section on ``device`` (a CPU device runs it too, for checking the script without a GPU)."""
    from patchwrap import PatchWrapper, extract_patches

    sync = sync_for(device)
    torch.manual_seed(0)
    model = ViTSDepth().to(device).eval()
    case = kitti_case(args.quick)
    kw = dict(case.warp_kw)
    if args.quick:
        kw["patch_size"] = (64, 96)
    img = case.image.to(device)
    rows = []
    out: dict[str, Any] = {"gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else str(device)}
    for dtype in (None, "float16", "bfloat16"):
        wrapper = PatchWrapper(model, batch_size=batch_for(kw["patch_size"]), device=device, dtype=dtype, **kw)
        layout = wrapper.plan(case.size, case.K)
        patches = extract_patches(img, layout)
        K_p = layout.K_patches(dtype=torch.float32, device=device)
        amp = {"float16": torch.float16, "bfloat16": torch.bfloat16}.get(dtype or "")
        batch = batch_for(layout.patch_size)

        def alone(p: torch.Tensor = patches, k: torch.Tensor = K_p, a: Optional[torch.dtype] = amp, b: int = batch) -> None:
            with torch.no_grad(), torch.autocast(device.type, dtype=a or torch.bfloat16, enabled=a is not None):
                for s in range(0, len(p), b):
                    model(p[s : s + b], k[s : s + b])

        samples = interleaved({"predict": lambda w=wrapper: w.predict(img, case.K), "model": alone},
                              max(args.repeats, 10), sync, warmup=3)
        st = {k: summary(v) for k, v in samples.items()}
        ratio = st["predict"]["median_ms"] / st["model"]["median_ms"]
        name = dtype or "float32"
        out[name] = {"stats": st, "predict_over_model": ratio, "patches": len(layout)}
        rows.append([name, len(layout), st["predict"]["median_ms"], spread(st["predict"]), st["model"]["median_ms"],
                     spread(st["model"]), ratio, goal_text(ratio, GOALS["cuda_network"])])
    print(f"\n## CUDA ({out['gpu']})\n")
    print(f"ViT-S/16 + linear depth head (random weights) on the KITTI warp patches ({kw['patch_size'][0]}x"
          f"{kw['patch_size'][1]} at f' = f); synchronised timings, median of {max(args.repeats, 10)}.\n")
    print(md_table(["dtype", "patches", "predict ms", "IQR", "model alone ms", "IQR", "predict / model", "goal"], rows))
    big = QUICK_SIZES[1] if args.quick else (2160, 3840)
    results = [compare(kitti_case(args.quick), swi, device, max(args.repeats, 10)),
               compare(grid_case(big, args.quick), swi, device, max(args.repeats, 10))]
    print("\nPipeline only on the GPU (zero-cost model):\n")
    print(pipeline_table(results))
    if swi is None:
        print(f"\nNote: {MONAI_MISSING}.")
    out["pipeline"] = results
    return out


# ---------------------------------------------------------------------------------------------------- main


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Atomically: a temporary file in the same folder, then os.replace."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(data, fh, indent=1, default=_json_default)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _json_default(v: Any) -> Any:
    if isinstance(v, (np.integer, np.floating)):
        return v.item()
    if isinstance(v, (tuple, set)):
        return list(v)
    return str(v)


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m patchwrap.evals.bench", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sections", default=None,
                   help=f"comma-separated, of {','.join(SECTIONS)} (default: all; cuda only with a GPU)")
    p.add_argument("--repeats", type=int, default=None, help="timed repeats per measurement (default 5; --quick 1)")
    p.add_argument("--quick", action="store_true", help="tiny sizes and 1 repeat: a smoke test")
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (default 1)")
    p.add_argument("--out", type=Path, default=Path("outputs/bench.json"), help="JSON of all figures (outputs/bench.json)")
    p.add_argument("--no-children", action="store_true", help="sizes: skip the peak-RSS child processes")
    p.add_argument("--children", action="store_true", help="sizes: run the peak-RSS children with --quick too")
    p.add_argument("--child-timeout", type=float, default=600.0, help="seconds per peak-RSS child (default 600)")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.repeats is None:
        args.repeats = 1 if args.quick else 5
    if args.repeats < 1 or args.threads < 1:
        p.error("--repeats and --threads must be >= 1")
    names = SECTIONS if args.sections is None else tuple(s.strip() for s in args.sections.split(",") if s.strip())
    unknown = sorted(set(names) - set(SECTIONS))
    if unknown:
        p.error(f"unknown section(s) {', '.join(unknown)}; sections: {', '.join(SECTIONS)}")
    args.section_list = [s for s in SECTIONS if s in names]
    return args


def print_machine(info: dict[str, Any], args: argparse.Namespace) -> None:
    print("# patchwrap vs MONAI benchmark\n")
    print(f"Machine: {info['platform']}; CPU {info['cpu']}, {info['cores']} logical cores; python {info['python']}; "
          f"torch {info['torch']} ({info['torch_threads']} thread(s)); MONAI {info['monai'] or 'not installed'}"
          + (f"; GPU {info['gpu']}" if info["gpu"] else "") + f"; load average at start {info['load_start']}")
    print(f"Sections: {', '.join(args.section_list)}; repeats {args.repeats}{' (quick)' if args.quick else ''}")


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.child is not None:
        return child_main(args.child)
    t_start = time.perf_counter()
    swi, monai_version = load_monai()
    info = machine_info(monai_version)
    print_machine(info, args)
    if swi is None:
        print(f"Note: {MONAI_MISSING}.")
    data: dict[str, Any] = {"machine": info, "args": {k: str(v) if isinstance(v, Path) else v
                                                       for k, v in vars(args).items() if k != "child"},
                            "goals": GOALS, "monai_missing": swi is None, "sections": {}}
    runners: dict[str, Callable[[], dict[str, Any]]] = {
        "pipeline": lambda: section_pipeline(args, swi), "network": lambda: section_network(args),
        "align": lambda: section_align(args),
        "sizes": lambda: section_sizes(args, swi), "planning": lambda: section_planning(args),
        "cuda": lambda: section_cuda(args, swi)}
    for name in args.section_list:
        t0 = time.perf_counter()
        data["sections"][name] = runners[name]()
        data["sections"][name]["wall_s"] = time.perf_counter() - t0
        sys.stdout.flush()
    info["load_end"] = load_average()
    data["wall_s"] = time.perf_counter() - t_start
    write_json(args.out, data)
    print(f"\nLoad average at end {info['load_end']}; total wall time {data['wall_s']:.0f} s; "
          f"figures in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
