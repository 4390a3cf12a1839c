"""``dpt``: DPT (Ranftl et al., ICCV 2021) metric models (hybrid KITTI / NYU), camera-less.

Conventions read from isl-org/DPT at commit cd3fe90bb4c48577535cc4d51b602acca688a2ee (2024-12-18):

- call (``dpt/models.py``, ``DPTDepthModel.forward(x)``): ``depth = model(x)``, x (B, 3, H, W); the head
  gives a non-negative map y (B, H, W) (``squeeze(dim=1)``); a model built with
  ``scale, shift, invert=True`` returns z = 1 / max(scale * y + shift, 1e-8). ``run_monodepth.py``:
  KITTI ``dpt_hybrid_kitti`` scale 0.00006016, shift 0.00579 (so z <= 1 / 0.00579 = 172.7 m), fed
  352 x 1216 (KB crop, ``--kitti_crop``); NYU ``dpt_hybrid_nyu`` scale 0.000305, shift 0.1378, fed
  480 x 640. Built without ``invert`` the model returns y itself (relative inverse depth).
- input (``run_monodepth.py``, ``dpt/transforms.py``): RGB / 255, mean 0.5, std 0.5; the resize to the
  network size keeps aspect with sides ``ensure_multiple_of=32``, which is the identity at 352 x 1216.
- camera: none; the KITTI model's scale belongs to the KITTI camera (about 721.5 px), the NYU model's
  to NYU's (518.8579 px).
- checkpoint (``dpt/base_model.py``, ``BaseModel.load``): a plain state dict, or ``['model']`` when the
  file also holds ``'optimizer'``; strict. Encoder ``pretrained.*`` (ViT-hybrid), decoder ``scratch.*``.
- quirk (``dpt/vit.py``): forward hooks write the backbone activations into one module-level dict
  (``activations``) shared by every DPT instance of the process, read back in ``forward_vit``: two
  forwards at once read each other's features. This adapter holds one lock, shared by every
  ``DPTAdapter`` (a class attribute), around the model call, so calls through adapters run one at a
  time; calls that bypass the adapter are not guarded.

Checked in CI against a stand-in built from real layers with the same API, the same module-level
activations dict and the same output formula.
"""

from __future__ import annotations

import threading
import warnings
from typing import Any, ClassVar, Literal, Optional

import torch

from patchwrap.model.adapter import DepthAdapter, TrainOutput
from patchwrap.model.constraints import InputConstraints

from ._common import DomainPresets, depth_map, normalised

__all__ = ["DPTAdapter", "DPT_DOMAINS"]

#: domain -> (training focal in px, scale, shift) of the released metric models (run_monodepth.py).
DPT_DOMAINS: dict[str, tuple[float, float, float]] = {
    "kitti": (721.5, 0.00006016, 0.00579),
    "nyu": (518.8579, 0.000305, 0.1378),
}
DPT_MEAN = (0.5, 0.5, 0.5)
DPT_STD = (0.5, 0.5, 0.5)


class DPTAdapter(DomainPresets, DepthAdapter):
    """DPT's ``DPTDepthModel`` (or any model with its API) in the core contract.

    ``domain``: ``"kitti"`` (render focal 721.5 px, scale 0.00006016, shift 0.00579) or ``"nyu"``
    (518.8579 px, 0.000305, 0.1378); ``focal`` overrides the render focal
    (``PatchWrapper.from_adapter(..., focal=...)`` hands it here; the wrapper renders at it).
    ``output="depth"`` (default): the model was built with ``invert=True`` and returns metres;
    ``output="inverse_depth"``: the model returns the head's map y and the adapter computes
    z = 1 / max(scale y + shift, 1e-8) with ``scale`` / ``shift`` (default: the domain's).

    One forward at a time through all DPT adapters of the process (``_forward_lock``), because of
    upstream's process-global activations dict.
    """

    domains = DPT_DOMAINS
    mean = DPT_MEAN
    std = DPT_STD
    encoder_prefixes: ClassVar[tuple[str, ...]] = ("pretrained.",)
    #: Pixels per planned patch, near what the model was trained at: the KITTI model's 352x1216.
    pixel_budget: ClassVar[int] = 352 * 1216
    stride: ClassVar[int] = 32
    #: Shared by every DPTAdapter: upstream's activations dict is shared by every DPT model.
    _forward_lock: ClassVar[threading.Lock] = threading.Lock()

    def __init__(self, model: Any, constraints: Optional[InputConstraints] = None, *,
                 domain: Literal["kitti", "nyu"] = "kitti", focal: Optional[float] = None,
                 output: Literal["depth", "inverse_depth"] = "depth",
                 scale: Optional[float] = None, shift: Optional[float] = None) -> None:
        super().__init__(model, constraints, domain=domain, focal=focal)
        if output not in ("depth", "inverse_depth"):
            raise ValueError(f"dpt: output must be 'depth' or 'inverse_depth', got {output!r}")
        preset_focal, preset_scale, preset_shift = self.domains[domain]
        self.output = output
        self.scale = float(preset_scale if scale is None else scale)
        self.shift = float(preset_shift if shift is None else shift)
        if output == "inverse_depth" and not (self.scale > 0 and self.shift >= 0):
            raise ValueError(f"dpt: scale must be > 0 and shift >= 0, got {self.scale}, {self.shift}")
        invert = getattr(model, "invert", None)
        if invert is False and output == "depth":
            raise ValueError("dpt: the model was built with invert=False and returns relative inverse depth, not metres: "
                             "build it with scale, shift and invert=True, or pass output='inverse_depth' (with scale and "
                             "shift) so that the adapter converts it")
        if invert is True and output == "inverse_depth":
            raise ValueError("dpt: the model was built with invert=True and returns metres already: use output='depth'")
        if invert is True and focal is None:
            built = (float(getattr(model, "scale", self.scale)), float(getattr(model, "shift", self.shift)))
            other = self.other_domain(lambda preset: preset[1:] == built)
            if other:
                warnings.warn(f"dpt: the model's scale/shift {built} are the {other} model's, but domain={domain!r} "
                              f"renders at {preset_focal} px; pass domain={other!r} if it is the {other} model",
                              UserWarning, stacklevel=2)

    def forward_train(self, images: torch.Tensor, K: torch.Tensor) -> TrainOutput:
        x = normalised(images, self.model, self.mean, self.std, self.constraints.stride, self.name)
        with self._forward_lock:
            out = self.model(x)
        out = depth_map(out, x, self.name, "(b, h, w)")
        if self.output == "inverse_depth":
            out = 1.0 / torch.clamp(self.scale * out + self.shift, min=1e-8)
        return TrainOutput(out.to(images.device))

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, output={self.output!r}"
