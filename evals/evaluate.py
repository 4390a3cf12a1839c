"""Full vs Crop vs Warp: run several PatchWrapper configurations of one model over a data set and score them.

Each method is scored on the common pixels every configuration predicts (the paper's protocol) and on
its own valid pixels, over the whole image and per third (left, centre, right: the paper's table 2).
Per-image results are appended to ``per_image.jsonl`` as they are computed, so an interrupted run
continues where it stopped; the report (``report.md``, ``summary.json``, ``per_image.csv``) is made from
that file.
"""

from __future__ import annotations

import csv
import io
import json
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Optional

import numpy as np

from patchwrap.io import atomic_write, colorize_depth, draw_layout, write_image, write_json
from patchwrap.validation import check_image
from patchwrap.wrapper import PatchWrapper

from .metrics import METRIC_KEYS, aggregate, depth_metrics, region_masks

__all__ = ["evaluate", "render_report", "REGIONS"]

REGIONS = ("all", "left", "centre", "right")
TABLE_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "silog", "d1", "d2", "d3")


def _score(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray, **opts: Any) -> dict[str, dict[str, float]]:
    regions = {"all": None, **region_masks(gt.shape)}
    return {name: depth_metrics(pred, gt, mask, region=r, **opts) for name, r in regions.items()}


def _done(path: Path) -> dict[str, dict]:
    """Per-image results already computed (a half-written last line from a crash is ignored)."""
    done: dict[str, dict] = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            done[row["name"]] = row
    return done


def evaluate(
    wrappers: Mapping[str, PatchWrapper],
    dataset: Iterable[Mapping[str, Any]],
    out_dir: os.PathLike | str,
    *,
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
    crop: Optional[str] = None,
    figures: int = 2,
    progress: bool = True,
) -> dict[str, Any]:
    """Score every configuration in ``wrappers`` (name -> PatchWrapper) on ``dataset``; returns the summary.

    ``crop`` is a standard evaluation crop (``patchwrap.evals.metrics.crop_mask``); ``figures`` how many images get a
    qualitative figure. Results land in ``out_dir`` (see the module docstring).
    """
    if not wrappers:
        raise ValueError("wrappers must name at least one PatchWrapper configuration")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "per_image.jsonl"
    done = _done(log_path)
    opts = dict(min_depth=min_depth, max_depth=max_depth, crop=crop)
    items = list(dataset) if not hasattr(dataset, "__len__") else dataset
    from tqdm import tqdm

    t0 = time.perf_counter()
    with open(log_path, "a") as log:
        for i, item in enumerate(tqdm(items, desc="evaluate", unit="image", disable=not progress)):
            name = item["name"]
            if name in done:
                continue
            gt = np.asarray(item["depth"], np.float32)
            preds, seconds = {}, {}
            for method, wrapper in wrappers.items():
                s = time.perf_counter()
                preds[method] = wrapper.predict(item["image"], item["K"])
                seconds[method] = time.perf_counter() - s
            common = np.logical_and.reduce([np.asarray(p.valid) for p in preds.values()])
            row = {"name": name, "common": {}, "own": {}, "seconds": seconds,
                   "layout": {m: p.layout.describe() for m, p in preds.items()}}
            for method, p in preds.items():
                depth = np.asarray(p.depth)
                row["common"][method] = _score(depth, gt, common, **opts)
                row["own"][method] = _score(depth, gt, np.asarray(p.valid), **opts)
            log.write(json.dumps(row) + "\n")
            log.flush()
            os.fsync(log.fileno())
            done[name] = row
            if i < figures:
                _figure(out / f"figure_{i:03d}.png", item, preds, gt, max_depth)
    summary = render_report(list(done.values()), out, list(wrappers))
    summary["seconds"] = time.perf_counter() - t0
    return summary


def render_report(rows: Sequence[Mapping[str, Any]], out: Path, methods: Sequence[str]) -> dict[str, Any]:
    """Write ``report.md``, ``summary.json`` and ``per_image.csv`` from per-image rows; returns the summary."""
    rows = sorted(rows, key=lambda r: r["name"])
    summary: dict[str, Any] = {"images": len(rows), "methods": list(methods), "common": {}, "own": {}}
    for pixels in ("common", "own"):
        for m in methods:
            summary[pixels][m] = {reg: aggregate([r[pixels][m][reg] for r in rows]) for reg in REGIONS}
    write_json(out / "summary.json", summary)
    lines = [f"# Evaluation on {len(rows)} images", "",
             "Common pixels (every method predicts them), whole image:", "",
             "| method | " + " | ".join(TABLE_KEYS) + " | pixels |", "|---" * (len(TABLE_KEYS) + 2) + "|"]
    for m in methods:
        a = summary["common"][m]["all"]
        lines.append(f"| {m} | " + " | ".join(f"{a[k]:.4f}" for k in TABLE_KEYS) + f" | {a['pixels']} |")
    lines += ["", "By image thirds, common pixels (abs_rel / d1):", "",
              "| method | left | centre | right |", "|---|---|---|---|"]
    for m in methods:
        c = summary["common"][m]
        lines.append(f"| {m} | " + " | ".join(f"{c[r]['abs_rel']:.4f} / {c[r]['d1']:.4f}" for r in REGIONS[1:]) + " |")
    lines += ["", "Each method on its own valid pixels, whole image:", "",
              "| method | abs_rel | rmse | d1 | pixels |", "|---|---|---|---|---|"]
    for m in methods:
        a = summary["own"][m]["all"]
        lines.append(f"| {m} | {a['abs_rel']:.4f} | {a['rmse']:.4f} | {a['d1']:.4f} | {a['pixels']} |")
    text = "\n".join(lines) + "\n"
    atomic_write(out / "report.md", lambda tmp: Path(tmp).write_text(text))
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["image", "method", "pixels_set", *METRIC_KEYS, "pixels"])
    for r in rows:
        for m in methods:
            for pixels in ("common", "own"):
                a = r[pixels][m]["all"]
                writer.writerow([r["name"], m, pixels, *(a[k] for k in METRIC_KEYS), a["pixels"]])
    atomic_write(out / "per_image.csv", lambda tmp: Path(tmp).write_text(buf.getvalue()))
    summary["report"] = text
    return summary


def _figure(path: Path, item: Mapping[str, Any], preds: Mapping[str, Any], gt: np.ndarray, max_depth: float) -> None:
    """Image and ground truth, then per method: its patch layout drawn on the image, its depth (the ground
    truth's colour scale) and its abs-rel error map (bright = large)."""
    import cv2

    batch, _, _ = check_image(item["image"], "image")
    rgb = (batch[0].permute(1, 2, 0).cpu().numpy() * 255).round().astype(np.uint8)
    valid_gt = gt > 0
    inv_gt = np.zeros_like(gt)
    inv_gt[valid_gt] = 1.0 / gt[valid_gt]
    lo, hi = (np.percentile(inv_gt[valid_gt], [2, 98]) if valid_gt.any() else (1 / max_depth, 1.0))

    def shared(depth: np.ndarray, valid: np.ndarray) -> np.ndarray:
        inv = np.zeros_like(depth)
        inv[valid] = 1.0 / np.maximum(depth[valid], 1e-6)
        norm = np.clip((inv - lo) / max(hi - lo, 1e-12), 0, 1)
        colored = cv2.cvtColor(cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_MAGMA), cv2.COLOR_BGR2RGB)
        return np.where(valid[..., None], colored, 0).astype(np.uint8)

    panels = [rgb, shared(gt, valid_gt)]
    for p in preds.values():
        depth, valid = np.asarray(p.depth), np.asarray(p.valid)
        panels.append(draw_layout(rgb, [c.footprint() for c in p.layout.patches], color=(255, 255, 0)))
        panels.append(shared(depth, valid))
        err = np.zeros_like(gt)
        both = valid & valid_gt
        err[both] = np.abs(depth[both] - gt[both]) / gt[both]
        panels.append(colorize_depth(1.0 / np.clip(err, 1e-4, None), both) if both.any() else np.zeros_like(rgb))
    write_image(path, np.concatenate(panels, axis=0))
