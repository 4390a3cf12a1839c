"""``newcrfs``: NeWCRFs (Yuan et al., CVPR 2022), a camera-less model whose metric scale is its training camera's.

Conventions read from aliyun/NeWCRFs at commit d327bf7ca8fb43959734bb02ddc7b56cf283c8d9 (2023-02-08):

- call (``newcrfs/networks/NewCRFDepth.py``, ``NewCRFDepth.forward(imgs)``): ``depth = model(x)``,
  x (B, 3, H, W) float; the result is (B, 1, H, W), ``sigmoid(...) * max_depth``, so in (0, max_depth)
  (80 m for the KITTI Eigen model, 10 m for NYU: ``configs/arguments_eval_*.txt``).
- input (``newcrfs/dataloaders/dataloader.py``, ``ToTensor``): RGB / 255, then ImageNet mean
  (0.485, 0.456, 0.406) and std (0.229, 0.224, 0.225); no resize: KITTI is fed at its native size
  (KB crop 352 x 1216, ``test.py`` / ``--do_kb_crop``), NYU at 480 x 640; the Swin backbone reduces
  by 32.
- camera: none. The metric scale belongs to the training camera: KITTI about 715 px (the Eigen split
  mixes the 2011_09_26/28/29/30/10_03 calibrations, fx 707-721), NYU 518.8579 (the dataloader's
  constant). Patches must therefore be rendered at that focal; a resize would scale every depth.
- checkpoint (``eval.py``, ``test.py``, ``train.py``): ``torch.load(path)['model']``, saved from a
  ``DataParallel`` / ``DistributedDataParallel`` model, so every key starts with ``module.``; the
  encoder is ``backbone.*`` (Swin), the rest (``decoder``, ``crf0-3``, ``disp_head1``, ...) the decoder.
- not done here: the upstream evaluation's flip test-time augmentation (``post_process_depth``),
  which is a choice of the evaluation, not of the model.

Checked in CI against a stand-in built from real layers that reproduces this API (the official class
needs mmcv and is not installed there).
"""

from __future__ import annotations

import warnings
from typing import Any, ClassVar, Literal, Optional

import torch

from patchwrap.model.adapter import DepthAdapter, TrainOutput
from patchwrap.model.constraints import InputConstraints

from ._common import DomainPresets, depth_map, normalised

__all__ = ["NeWCRFsAdapter", "NEWCRFS_DOMAINS"]

#: domain -> (training focal in px, max_depth in m) of the released models.
NEWCRFS_DOMAINS: dict[str, tuple[float, float]] = {"kitti": (715.0, 80.0), "nyu": (518.8579, 10.0)}


class NeWCRFsAdapter(DomainPresets, DepthAdapter):
    """NeWCRFs' ``NewCRFDepth`` (or any model with its API) in the core contract.

    ``domain`` picks the released model's training camera: ``"kitti"`` (render focal 715 px,
    max_depth 80) or ``"nyu"`` (518.8579 px, max_depth 10); ``focal`` overrides the render focal
    (a model fine-tuned on another camera); ``PatchWrapper.from_adapter(..., focal=...)`` hands it
    here, and the wrapper renders patches at it.

    Output: (b, h, w) metric z-depth of the patch camera. No resize, no padding here: the core
    renders patches at the render focal and at multiples of 32 (pad value = the ImageNet mean,
    which the normalisation maps to 0).
    """

    domains = NEWCRFS_DOMAINS
    encoder_prefixes: ClassVar[tuple[str, ...]] = ("backbone.",)
    #: Pixels per planned patch, near what the model was trained at: KITTI's KB crop 352x1216 (train crops 352x1120).
    pixel_budget: ClassVar[int] = 352 * 1216
    stride: ClassVar[int] = 32

    def __init__(self, model: Any, constraints: Optional[InputConstraints] = None, *,
                 domain: Literal["kitti", "nyu"] = "kitti", focal: Optional[float] = None) -> None:
        super().__init__(model, constraints, domain=domain, focal=focal)
        preset_focal, preset_max = self.domains[domain]
        self.max_depth = float(getattr(model, "max_depth", preset_max))
        other = self.other_domain(lambda preset: preset[1] == self.max_depth)
        if focal is None and other:
            warnings.warn(f"newcrfs: the model's max_depth {self.max_depth:g} is the {other} model's, but domain="
                          f"{domain!r} renders at {preset_focal} px; pass domain={other!r} if it is the {other} "
                          "model", UserWarning, stacklevel=2)

    def forward_train(self, images: torch.Tensor, K: torch.Tensor) -> TrainOutput:
        x = normalised(images, self.model, self.mean, self.std, self.constraints.stride, self.name)
        out = depth_map(self.model(x), x, self.name, "(b, 1, h, w)")
        return TrainOutput(out.to(images.device))

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, max_depth={self.max_depth:g}"
