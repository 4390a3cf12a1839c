"""patchwrap: camera-consistent patch-based inference for monocular metric depth models.

``PatchWrapper(model).predict(image, K)`` plans patch cameras rotated toward each patch centre
(fixed intrinsics), runs the model on each warped patch, re-projects the patch z-depths into the
image camera and merges them with Gaussian weights (Coscia et al., seed paper; conventions in
DESIGN.md).
"""

from .camera import Intrinsics
from .constraints import InputConstraints
from .extract import DepthPatches, extract_depth, extract_patches, patch_valid_mask
from .layout import PatchCamera, PatchLayout, coverage_mask, make_patch, plan_layout
from .merge import MergedDepth, merge_patches
from .wrapper import DepthPrediction, PatchWrapper, predict_patches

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
]

__version__ = "0.1.0"
