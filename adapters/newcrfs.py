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

import math
import warnings
from typing import Any, ClassVar, Literal, Optional

import torch

from patchwrap.constraints import InputConstraints
from patchwrap.registry import register_adapter

from .base import DepthAdapter, TrainOutput

__all__ = ["NeWCRFsAdapter", "NEWCRFS_DOMAINS"]

#: domain -> (training focal in px, max_depth in m) of the released models.
NEWCRFS_DOMAINS: dict[str, tuple[float, float]] = {"kitti": (715.0, 80.0), "nyu": (518.8579, 10.0)}
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _check_focal(focal: Optional[float]) -> Optional[float]:
    if focal is None:
        return None
    if isinstance(focal, bool) or not isinstance(focal, (int, float)) or not math.isfinite(focal) or focal <= 0:
        raise ValueError(f"focal must be a finite number of pixels > 0, got {focal!r}")
    return float(focal)


def _first_tensor(model: Any) -> Optional[torch.Tensor]:
    if isinstance(model, torch.nn.Module):
        for t in model.parameters():
            return t
        for t in model.buffers():
            return t
    return None


def _normalised(images: torch.Tensor, model: Any, mean: tuple[float, ...], std: tuple[float, ...],
                stride: int, family: str) -> torch.Tensor:
    """RGB in [0, 1] (b, 3, h, w) -> the family's normalised input, on the model's device and dtype."""
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"{family}: images must be (b, 3, h, w) RGB in [0, 1], got {tuple(images.shape)}")
    h, w = images.shape[-2:]
    if h % stride or w % stride:
        raise ValueError(f"{family}: input sides must be multiples of {stride}, got {h}x{w} "
                         "(PatchWrapper plans such sizes from the adapter's constraints)")
    ref = _first_tensor(model)
    device = ref.device if ref is not None else images.device
    dtype = ref.dtype if ref is not None and ref.is_floating_point() else torch.float32
    x = images.to(device=device, dtype=torch.float32)
    m = torch.tensor(mean, dtype=torch.float32, device=device).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=torch.float32, device=device).view(1, 3, 1, 1)
    return ((x - m) / s).to(dtype)


@register_adapter("newcrfs")
class NeWCRFsAdapter(DepthAdapter):
    """NeWCRFs' ``NewCRFDepth`` (or any model with its API) in the core contract.

    ``domain`` picks the released model's training camera: ``"kitti"`` (render focal 715 px,
    max_depth 80) or ``"nyu"`` (518.8579 px, max_depth 10); ``focal`` overrides the render focal
    (a model fine-tuned on another camera). Through ``PatchWrapper.from_adapter`` an option named
    ``focal`` goes to the wrapper (the patch focal f'), not here: build the adapter directly to
    change its render focal for ``method="full"``.

    Output: (b, h, w) metric z-depth of the patch camera. No resize, no padding here: the core
    renders patches at the render focal and at multiples of 32 (pad value = the ImageNet mean,
    which the normalisation maps to 0).
    """

    name = "newcrfs"
    encoder_prefixes: ClassVar[tuple[str, ...]] = ("backbone.",)
    checkpoint_wrappers: ClassVar[tuple[str, ...]] = ("model",)
    checkpoint_strip: ClassVar[tuple[str, ...]] = ("module.",)
    stride: ClassVar[int] = 32

    def __init__(self, model: Any, constraints: Optional[InputConstraints] = None, *,
                 domain: Literal["kitti", "nyu"] = "kitti", focal: Optional[float] = None) -> None:
        super().__init__(model, constraints)
        if domain not in NEWCRFS_DOMAINS:
            raise ValueError(f"newcrfs: domain must be one of {', '.join(NEWCRFS_DOMAINS)}, got {domain!r}")
        preset_focal, preset_max = NEWCRFS_DOMAINS[domain]
        self.domain = domain
        self.render_focal = _check_focal(focal) or preset_focal
        self.max_depth = float(getattr(model, "max_depth", preset_max))
        other = [d for d, (_, m) in NEWCRFS_DOMAINS.items() if d != domain and m == self.max_depth]
        if focal is None and other:
            warnings.warn(f"newcrfs: the model's max_depth {self.max_depth:g} is the {other[0]} model's, but domain="
                          f"{domain!r} renders at {preset_focal} px; pass domain={other[0]!r} if it is the {other[0]} "
                          "model", UserWarning, stacklevel=2)

    def default_constraints(self) -> InputConstraints:
        return InputConstraints(stride=self.stride, render_focal=self.render_focal, pad_value=IMAGENET_MEAN,
                                camera_input=False)

    def forward_train(self, images: torch.Tensor, K: torch.Tensor) -> TrainOutput:
        x = _normalised(images, self.model, IMAGENET_MEAN, IMAGENET_STD, self.constraints.stride, self.name)
        out = self.model(x)
        if not isinstance(out, torch.Tensor):
            raise TypeError(f"newcrfs: the model must return a (b, 1, h, w) tensor, got {type(out).__name__}")
        if out.ndim == 4 and out.shape[1] == 1:
            out = out[:, 0]
        if tuple(out.shape) != (x.shape[0], *x.shape[-2:]):
            raise ValueError(f"newcrfs: the model returned {tuple(out.shape)} for an input {tuple(x.shape)}; "
                             "expected (b, 1, h, w) depth")
        return TrainOutput(out.to(images.device).float())

    def extra_repr(self) -> str:
        return f"domain={self.domain!r}, render_focal={self.render_focal}, max_depth={self.max_depth:g}"
