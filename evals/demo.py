"""``patchwrap demo``: the bundled street-world Warp model on an unseen world frame, Full vs Crop vs Warp.

With ``camera="fisheye"`` (the 190-degree Kannala-Brandt preset) or ``"panorama"`` (a full sphere), the same
model, trained on pinhole warp patches only, sees a camera it never saw: warp (patches over the field of view)
against full (the raw image as the pinhole of its on-axis resolution, what users do today) and undistort (one
rectified 120-degree view), scored on each method's own pixels, on the common ones and by off-axis angle.

The bundled model (``evals/demo_model/``) is the reproduction's Warp run on the wide preset (120 degrees
horizontal), stored in float16; ``RECIPE.md`` beside it says how it was made. The demo renders a held-out
world frame with exact depth, predicts it with the three methods through ``PatchWrapper`` and scores them
with ``patchwrap.evals.evaluate`` (common pixels, by image thirds), writing ``report.md``, ``summary.json``,
``per_image.csv`` and ``figure_000_<frame>.png`` (``patchwrap.evals.figures.eval_figure``: image, ground truth,
each method's layout, depth on one colour scale and AbsRel error map, each titled, with colour bars and a legend).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Optional

import torch

from patchwrap.adapters.baseline import BaselineAdapter

from .street_net import DEMO_MODEL, small_net

__all__ = ["DEMO_MODEL", "DEMO_PRESET", "DEMO_PATCH_SIZE", "DEMO_CAMERAS", "load_demo_model", "run_demo"]

DEMO_PRESET = "wide"
DEMO_PATCH_SIZE = (256, 384)
#: ``run_demo(camera=...)``: the world preset and the methods compared for each demo camera.
DEMO_CAMERAS: dict[str, tuple[str, tuple[str, ...]]] = {
    "pinhole": (DEMO_PRESET, ("full", "crop", "warp")),
    "fisheye": ("fisheye190", ("full", "undistort", "warp")),
    "panorama": ("panorama", ("full", "undistort", "warp")),
}


def load_demo_model(path: Optional[Path] = None) -> BaselineAdapter:
    """The bundled model in its adapter (float32, eval mode; its training focal comes with the weights)."""
    path = DEMO_MODEL if path is None else Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"the bundled demo model is missing: {path} (see evals/demo_model/RECIPE.md)")
    adapter = BaselineAdapter(small_net())
    adapter.load_checkpoint(path)
    return adapter.eval()


def run_demo(out: Path, *, seed_index: int = 0, model: Optional[Path] = None, threads: Optional[int] = None,
             progress: bool = False, camera: str = "pinhole") -> dict[str, Any]:
    """Render held-out frame ``TEST_SEEDS[seed_index]`` through the demo ``camera`` (``DEMO_CAMERAS``), score its
    methods, write the report and figure to ``out``; returns the evaluation summary (with ``seconds``)."""
    from patchwrap import PatchWrapper

    from .evaluate import evaluate
    from .world import TEST_SEEDS, render_frame

    if camera not in DEMO_CAMERAS:
        raise ValueError(f"camera must be one of {', '.join(DEMO_CAMERAS)}, got {camera!r}")
    if threads is not None:
        torch.set_num_threads(threads)
    t0 = time.perf_counter()
    model_path = DEMO_MODEL if model is None else Path(model)
    adapter = load_demo_model(model_path)
    preset, methods = DEMO_CAMERAS[camera]
    item = render_frame(TEST_SEEDS[seed_index], preset)
    wrappers = {m: PatchWrapper(adapter, method=m, **({} if m in ("full", "undistort") else
                                                      {"patch_size": DEMO_PATCH_SIZE})) for m in methods}
    out = Path(out)
    log = out / "per_image.jsonl"
    if log.exists():
        log.unlink()  # a demo always scores afresh
    st = model_path.stat()
    stamp = {"path": str(model_path.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
    extra = {"model_factory": f"{small_net.__module__}:{small_net.__name__}", "adapter": "baseline",
             "checkpoints": {m: stamp for m in wrappers}}
    summary = evaluate(wrappers, [item], out, figures=1, progress=progress, fingerprint_extra=extra)
    summary["seconds"] = time.perf_counter() - t0
    summary["frame"] = item["name"]
    return summary
