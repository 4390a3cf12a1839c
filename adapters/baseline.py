"""``baseline``: the seed paper's baseline network (section 5.1), a timm ResNet encoder-decoder for log-depth.

``BaselineDepthNet(encoder="resnet18" | "resnet34" | "resnet50")``, the paper's encoders (any timm model whose
``features_only`` levels reduce by 2, 4, 8, 16, 32 works, e.g. ``resnet10t`` for the small bundled demo): a timm
encoder (random init here: nothing is downloaded), a U-Net decoder (upsample x2, concatenate the skip, two 3x3 convs with
ELU, no normalisation layers), a 3x3 head predicting log z clamped to [log min_depth, log max_depth]
(1e-3 and 80 m, KITTI) and exponentiated. It takes no camera: its metric scale belongs to the focal it
was trained at, so the adapter renders patches at that focal (``focal``, or the net's ``focal``
attribute, saved with it by ``finetune``). Input sides are multiples of 32 (the encoder's reduction).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, Optional

import torch
import torch.nn.functional as F
from torch import nn

from patchwrap.model.adapter import DepthAdapter, TrainOutput
from patchwrap.model.constraints import InputConstraints

from ._common import IMAGENET_MEAN, IMAGENET_STD, check_focal, depth_map, normalised

__all__ = ["BaselineDepthNet", "BaselineAdapter", "ENCODERS"]

#: The seed paper's encoders (section 5.1).
ENCODERS = ("resnet18", "resnet34", "resnet50")


class _UpBlock(nn.Module):
    def __init__(self, c_in: int, c_skip: int, c_out: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in + c_skip, c_out, 3, padding=1)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)

    def forward(self, x: torch.Tensor, skip: Optional[torch.Tensor], size: tuple[int, int]) -> torch.Tensor:
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
        if skip is not None:
            x = torch.cat([x, skip], 1)
        return F.elu(self.conv2(F.elu(self.conv1(x))))


class BaselineDepthNet(nn.Module):
    """``net(x)`` with x (b, 3, h, w) ImageNet-normalised RGB -> (b, 1, h, w) metric z-depth.

    ``decoder_channels`` per decoder stage (deepest first); ``focal`` the patch focal (px) the net is
    trained at, kept as a buffer so it travels with the weights (None = unknown).
    """

    def __init__(self, encoder: str = "resnet18", *, decoder_channels: tuple[int, ...] = (256, 128, 64, 32, 16),
                 min_depth: float = 1e-3, max_depth: float = 80.0, focal: Optional[float] = None,
                 init_depth: float = 10.0) -> None:
        super().__init__()
        if not isinstance(encoder, str) or not encoder:
            raise TypeError(f"encoder must be a timm model name (the paper's: {', '.join(ENCODERS)}), got {encoder!r}")
        if not 0 < min_depth < init_depth < max_depth:
            raise ValueError(f"need 0 < min_depth < init_depth < max_depth, got {min_depth}, {init_depth}, {max_depth}")
        if len(decoder_channels) != 5:
            raise ValueError(f"decoder_channels must give 5 stages (deepest first), got {decoder_channels}")
        import timm

        try:
            self.encoder = timm.create_model(encoder, pretrained=False, features_only=True)
        except RuntimeError as exc:
            raise ValueError(f"encoder {encoder!r}: timm cannot build it with features_only ({exc})") from None
        if list(self.encoder.feature_info.reduction()) != [2, 4, 8, 16, 32]:
            raise ValueError(f"encoder {encoder!r} gives features at strides {self.encoder.feature_info.reduction()}; "
                             "the decoder needs 2, 4, 8, 16, 32 (the paper's: " + ", ".join(ENCODERS) + ")")
        chans = list(self.encoder.feature_info.channels())
        skips = chans[:-1][::-1] + [0]
        blocks, c = [], chans[-1]
        for c_skip, c_out in zip(skips, decoder_channels):
            blocks.append(_UpBlock(c, c_skip, c_out))
            c = c_out
        self.decoder = nn.ModuleList(blocks)
        self.head = nn.Conv2d(c, 1, 3, padding=1)
        with torch.no_grad():
            self.head.weight.mul_(0.1)  # start near a constant depth, with gradients for every layer
        nn.init.constant_(self.head.bias, math.log(init_depth))
        self.encoder_name, self.min_depth, self.max_depth = encoder, float(min_depth), float(max_depth)
        self.register_buffer("focal", torch.tensor(float("nan") if focal is None else float(check_focal(focal))))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats = self.encoder(x)
        y = feats[-1]
        skips = feats[:-1][::-1]
        for i, block in enumerate(self.decoder):
            skip = skips[i] if i < len(skips) else None
            size = skip.shape[-2:] if skip is not None else x.shape[-2:]
            y = block(y, skip, tuple(size))
        log_depth = self.head(y).float().clamp(math.log(self.min_depth), math.log(self.max_depth))
        return log_depth.exp()


class BaselineAdapter(DepthAdapter):
    """The seed paper's baseline network (``BaselineDepthNet``) in the core contract.

    Camera-less: patches are rendered at ``focal`` (default: the net's saved ``focal``; if neither is
    known, any f' is allowed and the user must keep the training focal). Sides multiples of 32, pad
    value the ImageNet mean (0 after normalisation).
    """

    encoder_prefixes: ClassVar[tuple[str, ...]] = ("encoder.",)
    checkpoint_wrappers: ClassVar[tuple[str, ...]] = ("model", "state_dict")
    stride: ClassVar[int] = 32

    def __init__(self, model: Any, constraints: Optional[InputConstraints] = None, *, focal: Optional[float] = None) -> None:
        super().__init__(model, constraints)
        self._focal = check_focal(focal)

    @property
    def render_focal(self) -> Optional[float]:
        if self._focal is not None:
            return self._focal
        saved = getattr(self.model, "focal", None)
        if isinstance(saved, torch.Tensor) and saved.numel() == 1 and math.isfinite(float(saved)) and float(saved) > 0:
            return float(saved)
        return None

    def default_constraints(self) -> InputConstraints:
        return InputConstraints(stride=self.stride, render_focal=self.render_focal, pad_value=IMAGENET_MEAN,
                                camera_input=False)

    def forward_train(self, images: torch.Tensor, K: torch.Tensor) -> TrainOutput:
        x = normalised(images, self.model, IMAGENET_MEAN, IMAGENET_STD, self.stride, self.name)
        return TrainOutput(depth_map(self.model(x), x, self.name, "(b, 1, h, w)").to(images.device))

    def extra_repr(self) -> str:
        return f"render_focal={self.render_focal}"
