"""patchwrap: camera-consistent patch-based inference for monocular metric depth models.

``PatchWrapper(model).predict(image, camera)`` plans patch cameras rotated toward each patch centre
(fixed intrinsics), runs the model on each warped patch, re-projects the patch depths into the
source camera and merges them with Gaussian weights (Coscia et al., seed paper; conventions in
the README and docs/). The camera is a pinhole K or any model of ``patchwrap.cameras`` (OpenCV,
Kannala-Brandt fisheye, MEI, equirectangular panorama).

One import name: the family adapters, the evaluation harness and the trainer install as
``patchwrap.adapters``, ``patchwrap.evals`` and ``patchwrap.finetune``. The core (this package's own
modules) never imports them; it owns the adapter contract (``patchwrap.model.adapter``).
"""

import importlib as _importlib
from pathlib import Path as _Path
from typing import TYPE_CHECKING

from . import _checkout

_checkout.install(_Path(__file__).resolve().parent)

__version__ = "0.1.0"

#: Public name -> the module that defines it. Imported on first access (PEP 562), so that ``import
#: patchwrap`` and ``patchwrap --help`` do not pay for torch.
_EXPORTS = {
    "Intrinsics": "cameras.intrinsics",
    "Camera": "cameras.base",
    "Pinhole": "cameras.pinhole",
    "OpenCV": "cameras.opencv",
    "Fisheye": "cameras.fisheye",
    "Mei": "cameras.mei",
    "Equirectangular": "cameras.equirectangular",
    "camera_from_dict": "cameras.dict_form",
    "read_camera_file": "cameras.files",
    "InputConstraints": "model.constraints",
    "PatchCamera": "planning.patch",
    "PatchLayout": "planning.patch",
    "plan_layout": "planning.plan",
    "make_patch": "planning.patch",
    "coverage_mask": "planning.patch",
    "extract_patches": "sampling.extract",
    "extract_depth": "sampling.extract",
    "patch_valid_mask": "sampling.extract",
    "DepthPatches": "sampling.extract",
    "merge_patches": "merging.merge",
    "MergedDepth": "merging.merge",
    "PatchWrapper": "wrapper",
    "DepthPrediction": "wrapper",
    "predict_patches": "run",
    "DepthAdapter": "model.adapter",
    "TrainOutput": "model.adapter",
    "CallableAdapter": "model.adapter",
}

__all__ = [
    "Intrinsics",
    "Camera",
    "Pinhole",
    "OpenCV",
    "Fisheye",
    "Mei",
    "Equirectangular",
    "camera_from_dict",
    "read_camera_file",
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


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        try:  # a submodule not imported yet (patchwrap.planning.geometry after a bare ``import patchwrap``)
            return _importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{name}":
                raise
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(_importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])


if TYPE_CHECKING:
    from .cameras import Camera, Equirectangular, Fisheye, Mei, OpenCV, Pinhole, camera_from_dict
    from .cameras.files import read_camera_file
    from .cameras.intrinsics import Intrinsics
    from .merging.merge import MergedDepth, merge_patches
    from .model.adapter import CallableAdapter, DepthAdapter, TrainOutput
    from .model.constraints import InputConstraints
    from .planning.patch import PatchCamera, PatchLayout, coverage_mask, make_patch
    from .planning.plan import plan_layout
    from .run import predict_patches
    from .sampling.extract import DepthPatches, extract_depth, extract_patches, patch_valid_mask
    from .wrapper import DepthPrediction, PatchWrapper
