"""patchwrap: camera-consistent patch-based inference for monocular metric depth models.

``PatchWrapper(model).predict(image, K)`` plans patch cameras rotated toward each patch centre
(fixed intrinsics), runs the model on each warped patch, re-projects the patch z-depths into the
image camera and merges them with Gaussian weights (Coscia et al., seed paper; conventions in
the README and docs/).

One import name: the family adapters, the evaluation harness and the trainer install as
``patchwrap.adapters``, ``patchwrap.evals`` and ``patchwrap.finetune``. The core (this package's own
modules) never imports them; it owns the adapter contract (``patchwrap.adapter``).
"""

from pathlib import Path as _Path

from . import _checkout

_checkout.install(_Path(__file__).resolve().parent)

from .adapter import CallableAdapter, DepthAdapter, TrainOutput  # noqa: E402
from .camera import Intrinsics  # noqa: E402
from .constraints import InputConstraints  # noqa: E402
from .extract import DepthPatches, extract_depth, extract_patches, patch_valid_mask  # noqa: E402
from .layout import PatchCamera, PatchLayout, coverage_mask, make_patch, plan_layout  # noqa: E402
from .merge import MergedDepth, merge_patches  # noqa: E402
from .wrapper import DepthPrediction, PatchWrapper, predict_patches  # noqa: E402

__all__ = [
    "Intrinsics",
    "InputConstraints",
    "PatchCamera",
    "PatchLayout",
    "plan_layout",
    "make_patch",
    "coverage_mask",
    "extract_patches",
    "extract_depth",
    "patch_valid_mask",
    "DepthPatches",
    "merge_patches",
    "MergedDepth",
    "PatchWrapper",
    "DepthPrediction",
    "predict_patches",
    "DepthAdapter",
    "TrainOutput",
    "CallableAdapter",
]

__version__ = "0.1.0"
