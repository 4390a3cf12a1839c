"""``patchwrap demo``: the bundled street-world Warp model on an unseen world frame, Full vs Crop vs Warp.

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

__all__ = ["DEMO_MODEL", "DEMO_PRESET", "DEMO_PATCH_SIZE", "load_demo_model", "run_demo"]

DEMO_PRESET = "wide"
DEMO_PATCH_SIZE = (256, 384)


def load_demo_model(path: Optional[Path] = None) -> BaselineAdapter:
    """The bundled model in its adapter (float32, eval mode; its training focal comes with the weights)."""
    path = DEMO_MODEL if path is None else Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"the bundled demo model is missing: {path} (see evals/demo_model/RECIPE.md)")
    adapter = BaselineAdapter(small_net())
    adapter.load_checkpoint(path)
    return adapter.eval()


def run_demo(out: Path, *, seed_index: int = 0, model: Optional[Path] = None, threads: Optional[int] = None,
             progress: bool = False) -> dict[str, Any]:
    """Render held-out frame ``TEST_SEEDS[seed_index]`` of the demo preset, score full / crop / warp, write the
    report and figure to ``out``; returns the evaluation summary (with ``seconds``)."""
    from patchwrap import PatchWrapper

    from .evaluate import evaluate
    from .world import TEST_SEEDS, render_frame

    if threads is not None:
        torch.set_num_threads(threads)
    t0 = time.perf_counter()
    model_path = DEMO_MODEL if model is None else Path(model)
    adapter = load_demo_model(model_path)
    item = render_frame(TEST_SEEDS[seed_index], DEMO_PRESET)
    wrappers = {
        "full": PatchWrapper(adapter, method="full"),
        "crop": PatchWrapper(adapter, method="crop", patch_size=DEMO_PATCH_SIZE),
        "warp": PatchWrapper(adapter, method="warp", patch_size=DEMO_PATCH_SIZE),
    }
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
