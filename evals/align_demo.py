"""The README's alignment figure: one frame merged without and with per-patch scale alignment, its seam metric
under each (``figures.align_figure`` draws it). ``python -m patchwrap.evals.align_demo --source oracle``."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Optional

import cv2
import numpy as np

from .figures import Figure, align_figure

__all__ = ["align_demo", "main"]


def _world_pair(seed_index: int, align: str) -> tuple[np.ndarray, Any, Any, Optional[np.ndarray], str]:
    """A held-out wide street-world frame through the bundled model, warp 256x384, without and with ``align``."""
    from patchwrap import PatchWrapper

    from .demo import DEMO_PATCH_SIZE, DEMO_PRESET, load_demo_model
    from .world import TEST_SEEDS, render_frame

    item = render_frame(TEST_SEEDS[seed_index], DEMO_PRESET)
    adapter = load_demo_model()
    preds = [PatchWrapper(adapter, method="warp", patch_size=DEMO_PATCH_SIZE, align=a).predict(item["image"], item["K"])
             for a in ("none", align)]
    note = f"bundled street-world model on held-out {DEMO_PRESET} frame {seed_index}"
    return item["image"], preds[0], preds[1], item["depth"], note


def _oracle_pair(align: str, seed: int = 0) -> tuple[np.ndarray, Any, Any, Optional[np.ndarray], str]:
    """The analytic oracle on the synthetic KITTI-sized scene, each warp patch's depth times a random factor in
    [0.85, 1.15], merged without and with ``align`` (the anchor: the exact depth)."""
    from types import SimpleNamespace

    import torch

    from patchwrap import InputConstraints, extract_patches
    from patchwrap.merging.merge import merge_patches
    from patchwrap.planning.plan import _plan_layout
    from patchwrap.synthetic import DistanceOracle, render_scene

    size = (375, 1242)
    K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
    layout = _plan_layout(size, K, constraints=InputConstraints(), method="warp")
    image, z = render_scene(size, K)
    exact = DistanceOracle()(extract_patches(image, layout), layout.K_patches())
    factors = np.random.default_rng(seed).uniform(0.85, 1.15, len(layout))
    scaled = exact * torch.as_tensor(factors, dtype=torch.float32).view(-1, 1, 1)
    kw = {"anchor": z} if align == "anchor" else {}
    merged = [merge_patches(scaled, layout), merge_patches(scaled, layout, align=align, **kw)]
    preds = [SimpleNamespace(depth=m.depth.numpy(), valid=m.valid.numpy(), layout=layout) for m in merged]
    rgb = (image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    note = "analytic oracle, patch scales off by x " + ", ".join(f"{f:.3f}" for f in factors)
    return rgb, preds[0], preds[1], z.numpy(), note


def align_demo(out: str, *, source: str = "world", align: str = "overlap", seed_index: int = 0,
               shrink: float = 1.0) -> Figure:
    """Draw ``align_figure`` for a ``source`` frame ("world": the bundled model; "oracle": the analytic oracle
    with a per-patch scale error) and write it to ``out`` (PNG or JPEG by its suffix), ``shrink`` times its size."""
    from patchwrap.merging.geometry import dominant_patch

    from .metrics import seam_score

    if source == "world":
        rgb, before, after, gt, note = _world_pair(seed_index, align)
    elif source == "oracle":
        rgb, before, after, gt, note = _oracle_pair(align)
    else:
        raise ValueError(f"source must be 'world' or 'oracle', got {source!r}")
    dominant = dominant_patch(before.layout).numpy()
    seams = [seam_score(np.asarray(p.depth), np.asarray(p.valid), dominant) for p in (before, after)]
    seam_gt = None if gt is None else seam_score(gt, gt > 0, dominant)
    name = f"{source} {seed_index}" if source == "world" else "oracle"
    fig = align_figure(rgb, before, after, dominant, seam_before=seams[0], seam_after=seams[1], seam_gt=seam_gt,
                       name=name, note=note, align=align)
    bgr = cv2.cvtColor(fig.image, cv2.COLOR_RGB2BGR)
    if shrink != 1.0:
        bgr = cv2.resize(bgr, None, fx=shrink, fy=shrink, interpolation=cv2.INTER_AREA)
    params = [cv2.IMWRITE_JPEG_QUALITY, 85] if str(out).lower().endswith((".jpg", ".jpeg")) else \
        [cv2.IMWRITE_PNG_COMPRESSION, 9]
    if not cv2.imwrite(str(out), bgr, params):
        raise OSError(f"could not write {out}")
    return fig


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m patchwrap.evals.align_demo [--source world|oracle] [--out docs/align_figure.png]``."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m patchwrap.evals.align_demo",
                                description="Draw the README's alignment figure: one frame merged without and with alignment.")
    p.add_argument("--source", choices=["world", "oracle"], default="world")
    p.add_argument("--align", choices=["overlap", "anchor"], default="overlap")
    p.add_argument("--seed-index", type=int, default=0)
    p.add_argument("--shrink", type=float, default=1.0, help="scale the written image by this factor")
    p.add_argument("--out", default="docs/align_figure.png")
    args = p.parse_args(argv)
    fig = align_demo(args.out, source=args.source, align=args.align, seed_index=args.seed_index, shrink=args.shrink)
    size = f"{round(fig.image.shape[1] * args.shrink)}x{round(fig.image.shape[0] * args.shrink)}"
    print(f"wrote {args.out}: {size}; {fig.title}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
