"""``unidepth``: UniDepth V2 (camera-conditioned, any patch camera) and V1 (fixed 462x616 canvas).

Written against lpiccinelli-eth/UniDepth at commit 8d8cfe4c7ee15297099983607febf0d4f32eb3d6
(2025-05-18): ``unidepth/models/unidepthv2/unidepthv2.py`` (``infer``, ``encode_decode``,
``get_paddings``, ``get_resize_factor``, ``load_pretrained``), ``unidepth/utils/camera.py``
(``Camera``, ``Pinhole``, ``BatchCamera``), ``unidepth/models/unidepthv1/unidepthv1.py`` (``infer``,
``encode_decode``) and ``configs/config_v2_vits14.json`` / ``config_v1_vitl14.json``. None of that
code is copied here; the facts this adapter relies on, as read there:

V2
- ``infer(rgb, camera=None | K | Camera)`` takes RGB 0-255 (it divides by 255 and ImageNet-normalises
  inside), pads W/H into ``shape_constraints["ratio_bounds"]`` ([0.5, 2.5]) with 0 in normalised space
  (the ImageNet mean colour), resizes into [pixels_min, pixels_max] (0.2-0.6 Mpx, narrowed to a tenth of
  that range when ``model.resolution_level`` is set) and rounds the sides up to multiples of 14.
- A K tensor is wrapped as ``Pinhole(K=K)`` sharing the caller's storage, and the camera's ``crop`` /
  ``resize`` then edit that storage in place: the caller's K is mutated. This adapter passes clones.
- A batched (B, 3, 3) K becomes one camera whose ray computation fails for B > 1; a batch of cameras
  is ``torch.cat([Pinhole(K=K_i[None]), ...])`` (``Camera.__torch_function__`` makes a BatchCamera).
- The given camera's rays condition the decoder (``rays_gt``); the returned ``intrinsics`` are always
  the predicted ones. ``depth`` = z of ``points`` = unit rays x ``radius``: (B, 1, H, W) z-depth, and a
  ``confidence`` (B, 1, H, W) that is in fact an error estimate: the ``Confidence`` loss
  (``unidepth/ops/losses/confidence.py``, called with ``outputs["confidence"].log()``) regresses its log
  onto the absolute error of the median-rescaled depth, and ``assets/docs/V2_README.md`` calls it "the
  estimated scale-invariant log error ... a ranking and relative within one input". Higher means worse,
  and values of two inputs (two patches) are not comparable, so it must not multiply merge weights:
  inference returns depth only; ``forward_train`` hands the raw tensor on for the family's loss.
- ``encode_decode({"image": x, "camera": cam}, [])`` runs the network with gradients on an
  already ImageNet-normalised, already sized input (``infer`` is ``torch.no_grad``); ``cam`` must be a
  Camera object (it calls ``cam.get_rays``) or None (the network predicts the camera).
- ``get_paddings`` computes the padded width as ``int(H * (W / H))``, which float rounding makes W - 1
  for some sizes that satisfy every rule (for example 434x952, 308x686, 420x1022: 69 of the x14 sizes
  within 0.2-0.6 Mpx and W/H in [0.5, 2.5]); ``infer`` then crops one column, resamples and returns a
  (B, 1, H, 1) map. For such sizes this adapter runs ``encode_decode`` itself (same normalisation, same
  camera, no resample: exactly what ``infer`` runs for the sizes it passes through unchanged).
- Checkpoints: a plain state dict with ``pixel_encoder.*`` / ``pixel_decoder.*`` keys, or a training
  checkpoint under ``["model"]`` with ``module.`` prefixes (``load_pretrained`` loads with strict=False;
  here strict is the default and mismatches are reported).

V1
- ``infer(rgbs, intrinsics=None)``: a batched (B, 3, 3) K is fine and cloned inside. Range is guessed:
  divided by 255 if max > 5 or uint8, ImageNet-normalised only if then within [0, 1], so this adapter
  passes [0, 1] floats (a dark 0-255 patch with max <= 5 would otherwise skip normalisation).
  It resizes keeping aspect into ``model.image_shape`` (462x616 in the released configs) and pads with
  0 in normalised space (the mean colour); an input of exactly that size passes through unchanged.
- V1's ``encode_decode`` conditions the decoder on its own predicted camera; a given camera only
  supplies target rays for the camera loss. So V1 ``forward_train`` depth is the predicted-camera
  depth, while V1 inference (``infer`` with K) conditions on K'.

The core does all resizing and padding (``constraints``: V2 sides x14, pixel and aspect bounds read
from the model's ``shape_constraints`` / ``resolution_level`` when present; V1 a fixed canvas); this
adapter only converts ranges, builds cameras and calls the model. Pixel-centre convention: UniDepth
builds rays at pixel coordinates + 0.5 but its own demos pass dataset K (integer-centre, as in
patchwrap) unchanged; so does this adapter, to stay equal to the official recipe.

Checked (outside CI) against the official ``UniDepthV2`` class built from ``config_v2_vits14.json`` with
random weights on a CPU, on a real KITTI frame: ``method="full"`` at 434x1078 equal to
``model.infer(rgb, K)`` (difference 0.0); a batch of ``Pinhole`` cameras equal to per-sample ``infer``;
the in-place K change, the batched-K failure and the one-column output at 434x952 all seen as described;
warp (2 x 392x784, f' 901.9) and crop run. V1 was not run (its decoder needs NystromAttention).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Literal, Optional

import torch

from patchwrap.model.adapter import DepthAdapter, TrainOutput, model_device
from patchwrap.model.constraints import InputConstraints

from ._common import IMAGENET_MEAN, IMAGENET_STD  # UniDepth's normalisation (unidepth.utils.constants)

__all__ = ["UniDepthAdapter", "IMAGENET_MEAN", "IMAGENET_STD", "V1_CANVAS"]

#: ``data.image_shape`` of the released V1 configs (h, w).
V1_CANVAS = (462, 616)
_V2_RATIO = (0.5, 2.5)
_V2_PIXELS = (200_000, 600_000)
_V2_MULTIPLE = 14  # infer's get_resize_factor rounds to 14 whatever the config says


def _import_pinhole() -> Optional[Callable[..., Any]]:
    try:
        from unidepth.utils.camera import Pinhole  # the user's UniDepth install
    except ImportError:
        return None
    return Pinhole


class UniDepthAdapter(DepthAdapter):
    """A UniDepth V2 or V1 model object in the core contract.

    ``version``: ``"v2"`` (default) or ``"v1"``. ``use_camera``: pass the patch K' as the camera
    (default); False lets the model predict its camera (the metric scale then rests on that guess).
    ``pinhole``: the ``Pinhole`` camera class of the user's UniDepth install, imported lazily from
    ``unidepth.utils.camera`` when not given. Without it V2 batches are run one sample per ``infer``
    call (a (1, 3, 3) K tensor each), and what needs a Camera object (``forward_train`` with a
    camera, the sizes ``infer`` would mangle) raises with a message.
    """

    encoder_prefixes = ("pixel_encoder.",)
    checkpoint_wrappers = ("model",)
    checkpoint_strip = ("module.",)

    def __init__(self, model: Any, version: Literal["v2", "v1"] = "v2", use_camera: bool = True,
                 constraints: Optional[InputConstraints] = None, pinhole: Optional[Callable[..., Any]] = None) -> None:
        if version not in ("v2", "v1"):
            raise ValueError(f"version must be 'v2' or 'v1', got {version!r}")
        for method in ("infer", "encode_decode"):
            if not callable(getattr(model, method, None)):
                raise TypeError(f"a UniDepth {version} model has a {method}() method; "
                                f"{type(model).__name__} has none")
        super().__init__(model, constraints)
        self.version = version
        self.use_camera = bool(use_camera)
        self._pinhole = pinhole
        self._pinhole_looked_up = pinhole is not None

    # ----------------------------------------------------------------------------------------- constraints
    def default_constraints(self) -> InputConstraints:
        if self.version == "v1":
            h, w = (int(v) for v in getattr(self.model, "image_shape", V1_CANVAS))
            stride = _V2_MULTIPLE if h % _V2_MULTIPLE == 0 and w % _V2_MULTIPLE == 0 else 1
            return InputConstraints(stride=stride, input_size=(h, w), pad_value=IMAGENET_MEAN,
                                    camera_input=self.use_camera)
        ratio, (lo, hi) = self._v2_bounds()
        return InputConstraints(stride=_V2_MULTIPLE, aspect_range=ratio, pixel_range=(math.ceil(lo), math.floor(hi)),
                                pad_value=IMAGENET_MEAN, camera_input=self.use_camera)

    def _v2_bounds(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """(ratio bounds, pixel bounds) that the model's ``infer`` applies, as it computes them."""
        sc = getattr(self.model, "shape_constraints", None)
        sc = sc if isinstance(sc, dict) else {}
        ratio = tuple(float(v) for v in sc.get("ratio_bounds", _V2_RATIO))
        lo, hi = float(sc.get("pixels_min", _V2_PIXELS[0])), float(sc.get("pixels_max", _V2_PIXELS[1]))
        level = getattr(self.model, "resolution_level", None)
        if level is not None:
            step = (hi - lo) / 10
            lo, hi = lo + level * step, lo + (level + 1) * step
        return ratio, (lo, hi)  # type: ignore[return-value]

    def infer_alters(self, size: tuple[int, int]) -> bool:
        """Whether V2 ``infer`` would pad or resample an (h, w) input (upstream's own arithmetic,
        float truncation included); False means it passes through unchanged."""
        h, w = size
        (r_lo, r_hi), (p_lo, p_hi) = self._v2_bounds()
        target = min(r_hi, max(r_lo, w / h))
        hp, wp = (int(w / target), w) if w / h > target else (h, int(h * target))
        n = hp * wp
        s = (min(p_hi, max(p_lo, n)) / n) ** 0.5
        nh = math.ceil(int(hp * s) / _V2_MULTIPLE) * _V2_MULTIPLE
        nw = math.ceil(int(wp * s) / _V2_MULTIPLE) * _V2_MULTIPLE
        return (hp, wp, nh, nw) != (h, w, h, w)

    # ------------------------------------------------------------------------------------------- helpers
    def _device(self) -> torch.device:
        return model_device(self.model)

    @property
    def pinhole(self) -> Optional[Callable[..., Any]]:
        """UniDepth's ``Pinhole`` class (given, or imported from ``unidepth.utils.camera``), or None."""
        if not self._pinhole_looked_up:
            self._pinhole = _import_pinhole()
            self._pinhole_looked_up = True
        return self._pinhole

    def _cameras(self, K: torch.Tensor, why: str) -> Any:
        """A UniDepth camera batch for K (b, 3, 3): one Pinhole per sample, concatenated, each on a clone."""
        cls = self.pinhole
        if cls is None:
            raise RuntimeError(f"unidepth adapter: {why} needs a UniDepth camera object, but unidepth.utils.camera "
                               "cannot be imported; install UniDepth or pass pinhole=<its Pinhole class>")
        cams = [cls(K=K[i : i + 1].clone()) for i in range(K.shape[0])]
        return cams[0] if len(cams) == 1 else torch.cat(cams)

    @staticmethod
    def _normalise(images: torch.Tensor) -> torch.Tensor:
        mean = torch.tensor(IMAGENET_MEAN, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
        return (images - mean) / std

    @staticmethod
    def _map(t: Optional[torch.Tensor]) -> Optional[torch.Tensor]:
        return None if t is None else (t[:, 0] if t.ndim == 4 else t)

    def _depth(self, out: dict[str, Any]) -> torch.Tensor:
        # V2's "confidence" is a per-input error ranking (see the module docstring): not a merge weight
        return self._map(out["depth"])

    # ------------------------------------------------------------------------------------------- inference
    def forward(self, images: torch.Tensor, K: torch.Tensor) -> Any:
        """Patches (b, 3, h, w) RGB in [0, 1] and their K (b, 3, 3) -> z-depth (b, h, w) of the patch camera."""
        device = self._device()
        images = images.to(device=device, dtype=torch.float32)
        K = K.to(device=device, dtype=torch.float32)
        if self.version == "v1":
            return self._depth(self.model.infer(images, K.clone() if self.use_camera else None))
        b, _, h, w = images.shape
        if self.infer_alters((h, w)) and not self.constraints.size_violations((h, w)):
            # the core sized this input for the network, but infer's float truncation would mangle it
            cam = self._cameras(K, f"a {h}x{w} input (a size V2 infer crops by a column)") if self.use_camera else None
            # as infer: no gradients, float16 autocast on CUDA
            with torch.no_grad(), torch.autocast("cuda", dtype=torch.float16, enabled=device.type == "cuda"):
                _, out = self.model.encode_decode({"image": self._normalise(images), "camera": cam}, [])
            return self._depth(out)
        rgb = images * 255.0
        if not self.use_camera:
            return self._depth(self.model.infer(rgb, None))
        if b == 1:
            return self._depth(self.model.infer(rgb, K.clone()))
        if self.pinhole is not None:
            return self._depth(self.model.infer(rgb, self._cameras(K, "a batch")))
        return torch.cat([self._depth(self.model.infer(rgb[i : i + 1], K[i : i + 1].clone())) for i in range(b)])

    # -------------------------------------------------------------------------------------------- training
    def forward_train(self, images: torch.Tensor, K: torch.Tensor) -> TrainOutput:
        """``encode_decode`` with gradients on ImageNet-normalised patches and the patch cameras.

        ``depth`` (b, h, w) z-depth; ``confidence`` (V2): upstream's raw output, an error estimate
        (higher = worse) for its ``Confidence`` loss, not a certainty; ``extras``: ``radius`` (distance along the
        ray), ``intrinsics`` (predicted), ``rays`` (b, 3, h, w), ``points``, and for V1 with a camera
        ``camera_rays`` (the given camera's rays, V1's camera-loss target).
        """
        device = self._device()
        images = images.to(device=device, dtype=torch.float32)
        K = K.to(device=device, dtype=torch.float32)
        cam = None
        if self.use_camera:
            if self.version == "v2":
                cam = self._cameras(K, "forward_train with use_camera=True")
            elif self.pinhole is not None:  # V1: the camera only gives target rays for its loss
                cam = self._cameras(K, "V1 camera rays")
        inputs, out = self.model.encode_decode({"image": self._normalise(images), "camera": cam}, [])
        extras: dict[str, Any] = {k: out[k] for k in ("intrinsics", "rays", "points") if out.get(k) is not None}
        if out.get("radius") is not None:
            extras["radius"] = self._map(out["radius"])
        elif out.get("points") is not None:
            extras["radius"] = out["points"].norm(dim=1)
        if self.version == "v1" and isinstance(inputs, dict) and inputs.get("rays") is not None:
            extras["camera_rays"] = inputs["rays"]
        return TrainOutput(self._map(out["depth"]), self._map(out.get("confidence")), extras)

    def extra_repr(self) -> str:
        return f"version={self.version!r}, use_camera={self.use_camera}, constraints={self.constraints!r}"
