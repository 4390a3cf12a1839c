"""``hf``: Hugging Face ``transformers`` ``*ForDepthEstimation`` models, loaded from a local folder.

Supported classes (``model.config.model_type``): ``DPTForDepthEstimation`` (``dpt``),
``DepthAnythingForDepthEstimation`` (``depth_anything``, metric head), ``ZoeDepthForDepthEstimation``
(``zoedepth``) and ``DepthProForDepthEstimation`` (``depth_pro``). transformers is optional
(``pip install 'patchwrap[hf]'``): this module never imports it at import time.

Checked against transformers 5.27.1 (torch 2.14) by reading the installed modelling and image
processor sources and running each class built from a tiny config with random weights:

- Normalisation (the image processors' defaults; a ``preprocessor_config.json`` in the folder wins,
  the ``mean``/``std`` options win over both): DPT, ZoeDepth, Depth Pro mean 0.5 std 0.5
  (``IMAGENET_STANDARD_*``); Depth Anything the ImageNet mean/std (its hub processor configs and
  upstream; transformers has no Depth Anything processor class). Done in torch on the model's device.
- Sizes. DPT with its own ViT (``dpt-large`` style, no ``backbone_config``) reshapes tokens to a
  *square* grid (``sqrt(sequence length)``), so only square inputs run: aspect 1, sides multiples of
  2 x patch (32); the core pads a wider patch or image to a square. DPT-hybrid (``is_hybrid``)
  refuses any size but ``config.image_size`` squared: a fixed ``input_size``, to which the core
  resizes every patch, so the network sees ``render_focal`` only for patches of exactly that size
  (pass ``patch_size=(S, S)`` with S = image_size). DPT with a ``backbone_config`` (Dinov2, BEiT) takes any aspect, sides
  multiples of 2 x the backbone patch; with a 14-pixel patch its output is 16/14 of the input and is
  interpolated back (bicubic, align_corners=False: DPT's own ``post_process_depth_estimation``).
  Depth Anything: multiples of ``config.patch_size`` (14), output 1:1. ZoeDepth: multiples of
  2 x the BEiT patch (32), output 1:1 (its processor's reflect padding of the input is not done:
  the core pads, this adapter never does). Depth Pro: a fixed square input of
  ``patch_size / min(scaled_images_ratios)`` (1536); an output of another size is interpolated to the
  input's (bilinear, its processor's ``resample``, as its post-processing does). These
  interpolations are declared as ``constraints.output_resize`` and done by the core, on the network
  output only, before any conversion (they cover the same field of view, so no focal changes); for
  any other family an output that is not the input's size is an error.
- Output. DPT's head gives inverse depth (ReLU); ``output="inverse"`` (DPT's default) converts
  ``depth = 1 / max(scale x + shift, 1e-8)`` with DPT KITTI's scale 0.00006016 and shift 0.00579 (at
  most 172.7 m), as the official KITTI model does; ``output="metric"`` takes ``predicted_depth`` as
  metres (Depth Anything metric, ZoeDepth). Depth Pro predicts canonical inverse depth; its metric
  depth is ``1 / clamp(x W / f, 1e-4, 1e4)`` with f the patch focal K'[0, 0] (``camera_input``), or
  the focal of its predicted field of view with ``use_predicted_fov=True``. The adapter returns
  ``predicted_depth`` as it is; the conversions are declared in its constraints (``output="inverse"``
  with ``inverse_scale``/``inverse_shift``; Depth Pro: inverse scale W, ``canonical_focal=1`` so the
  core multiplies by f_in, ``depth_clamp=(1e-4, 1e4)``) and done by the core.
- Render focal (camera-less models: their metric scale belongs to the training camera).
  ``render_focal="auto"``: DPT 721.5 (KITTI); Depth Anything metric 1001.5 when ``max_depth >= 50``
  (outdoor, VKITTI2 at short side 518) and 598 when ``max_depth <= 20`` (indoor, Hypersim);
  ZoeDepth none (warning: pass the focal of its training camera); Depth Pro none needed. Pass a
  number to override, None for "any focal".
- Encoder parameters (learning-rate groups): ``dpt.`` (own ViT) or ``backbone.``; Depth Anything and
  ZoeDepth ``backbone.``; Depth Pro ``depth_pro.encoder.`` and ``fov_model.fov_encoder.``.
- Checkpoints: ``load_checkpoint`` reads a local ``model.safetensors`` / ``pytorch_model.bin`` (one
  file; sharded checkpoints are not merged). transformers' DPT has no process-global activation
  dict (that quirk is the official DPT code's).
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path
from typing import Any, Literal, Optional, Union

import torch

from patchwrap.model.adapter import DepthAdapter, TrainOutput, model_device, model_dtype
from patchwrap.model.checkpoint import looks_like_hub_name
from patchwrap.model.constraints import InputConstraints

from ._common import IMAGENET_MEAN, IMAGENET_STD

__all__ = ["HFDepthAdapter", "SUPPORTED_MODEL_TYPES", "DPT_KITTI_SCALE", "DPT_KITTI_SHIFT"]

SUPPORTED_MODEL_TYPES = ("dpt", "depth_anything", "zoedepth", "depth_pro")
DPT_KITTI_SCALE = 0.00006016
DPT_KITTI_SHIFT = 0.00579
HALF = (0.5, 0.5, 0.5)
#: Image-processor defaults of transformers 5.27.1 (DPTImageProcessor, ZoeDepthImageProcessor,
#: DepthProImageProcessor: IMAGENET_STANDARD_*), Depth Anything: ImageNet (hub configs, upstream).
DEFAULT_NORMALISATION = {
    "dpt": (HALF, HALF),
    "depth_anything": (IMAGENET_MEAN, IMAGENET_STD),
    "zoedepth": (HALF, HALF),
    "depth_pro": (HALF, HALF),
}
KITTI_FOCAL = 721.5
DEPTH_ANYTHING_OUTDOOR_FOCAL = 1001.5
DEPTH_ANYTHING_INDOOR_FOCAL = 598.0

Output = Literal["metric", "inverse"]


def _require_transformers() -> Any:
    try:
        import transformers
    except ImportError as exc:
        raise ImportError("the 'hf' adapter needs Hugging Face transformers, which is not installed: "
                          "pip install 'patchwrap[hf]'") from exc
    return transformers


def _side(v: Any) -> int:
    """An int or (h, w) size as one side (the configs here use square patches)."""
    if isinstance(v, (list, tuple)):
        if len(set(v)) != 1:
            raise ValueError(f"non-square patch or image size {tuple(v)} is not supported")
        v = v[0]
    return int(v)


def _rgb(v: Any, what: str) -> tuple[float, float, float]:
    if isinstance(v, (int, float)):
        v = (v, v, v)
    t = tuple(float(c) for c in v)
    if len(t) != 3 or not all(math.isfinite(c) for c in t):
        raise ValueError(f"{what} must be 3 finite numbers (RGB), got {v!r}")
    return t  # type: ignore[return-value]


def _reassemble_stride(patch: int, factors: Any) -> int:
    """DPT-style necks downsample the patch grid by 1 / min(factor) (a stride-2 conv for 0.5) and
    fuse by upsampling x2: the grid must divide by that, so sides are multiples of patch / min(factor)."""
    low = min(float(f) for f in factors) if factors else 1.0
    return patch * max(1, round(1 / low)) if low < 1 else patch


class HFDepthAdapter(DepthAdapter):
    """A transformers ``*ForDepthEstimation`` model in the core contract (see the module docstring).

    ``output``: "metric" (``predicted_depth`` in metres) or "inverse" (``1 / (scale x + shift)``);
    default "inverse" for DPT, "metric" otherwise; Depth Pro has its own conversion. ``render_focal``:
    "auto" (the model type's training focal, above), a number, or None. ``mean``/``std``: RGB in
    [0, 1] units, default the model type's processor convention. ``use_predicted_fov``: Depth Pro
    only, take the focal from its field-of-view head instead of the patch K.
    """

    def __init__(
        self,
        model: Any,
        constraints: Optional[InputConstraints] = None,
        *,
        output: Optional[Output] = None,
        scale: float = DPT_KITTI_SCALE,
        shift: float = DPT_KITTI_SHIFT,
        render_focal: Union[float, Literal["auto"], None] = "auto",
        mean: Optional[Any] = None,
        std: Optional[Any] = None,
        use_predicted_fov: bool = False,
    ) -> None:
        super().__init__(model, constraints)
        config = getattr(model, "config", None)
        model_type = getattr(config, "model_type", None)
        if not isinstance(model, torch.nn.Module) or model_type not in SUPPORTED_MODEL_TYPES:
            raise TypeError(f"the 'hf' adapter wraps a transformers *ForDepthEstimation model of type "
                            f"{', '.join(SUPPORTED_MODEL_TYPES)}; got {type(model).__name__}"
                            f"{f' (model_type {model_type!r})' if model_type else ''}")
        self.model_type: str = model_type
        if output is not None and output not in ("metric", "inverse"):
            raise ValueError(f"output must be 'metric' or 'inverse', got {output!r}")
        if model_type == "depth_pro":
            if output == "inverse":
                raise ValueError("Depth Pro converts its canonical inverse depth with the focal itself: "
                                 "output='inverse' does not apply (leave output unset)")
            output = "metric"
        elif model_type == "depth_anything" and getattr(config, "depth_estimation_type", "relative") != "metric":
            if output != "inverse":
                raise ValueError("this Depth Anything model is a relative one (depth_estimation_type="
                                 f"{config.depth_estimation_type!r}): it predicts affine-invariant inverse depth, "
                                 "not metres. Use a metric model, or pass output='inverse' with a calibrated "
                                 "scale and shift")
        if output is None:
            output = "inverse" if model_type == "dpt" else "metric"
        self.output: Output = output
        if output == "inverse":
            scale, shift = float(scale), float(shift)
            if not (math.isfinite(scale) and scale > 0 and math.isfinite(shift) and shift >= 0):
                raise ValueError(f"inverse output needs scale > 0 and shift >= 0, got scale={scale}, shift={shift}")
        self.scale, self.shift = float(scale), float(shift)
        if use_predicted_fov and (model_type != "depth_pro" or getattr(model, "fov_model", None) is None):
            raise ValueError("use_predicted_fov needs a Depth Pro model built with its field-of-view head "
                             "(use_fov_model=True)")
        self.use_predicted_fov = bool(use_predicted_fov)
        default_mean, default_std = DEFAULT_NORMALISATION[model_type]
        self.mean = _rgb(default_mean if mean is None else mean, "mean")
        self.std = _rgb(default_std if std is None else std, "std")
        if not all(s > 0 for s in self.std):
            raise ValueError(f"std must be positive, got {self.std}")
        self._render_focal = self._resolve_render_focal(render_focal)
        self.encoder_prefixes = self._encoder_prefixes()  # type: ignore[misc]
        # an output of another size than the input: interpolated the way the family's own
        # post-processing does, or refused
        self._output_resize = {"dpt": "bicubic", "depth_pro": "bilinear"}.get(model_type)

    # ---- what the planner reads -------------------------------------------------------------
    def _resolve_render_focal(self, render_focal: Any) -> Optional[float]:
        if render_focal is None:
            return None
        if isinstance(render_focal, str):
            if render_focal != "auto":
                raise ValueError(f"render_focal must be a number, 'auto' or None, got {render_focal!r}")
            config = self.model.config
            if self.model_type == "dpt":
                return KITTI_FOCAL
            if self.model_type == "depth_anything":
                max_depth = float(getattr(config, "max_depth", 0) or 0)
                if max_depth >= 50:
                    return DEPTH_ANYTHING_OUTDOOR_FOCAL
                if 0 < max_depth <= 20:
                    return DEPTH_ANYTHING_INDOOR_FOCAL
                warnings.warn(f"Depth Anything with max_depth {max_depth}: no known training focal; patches are "
                              "rendered at any focal, so pass render_focal for a metric scale", UserWarning, stacklevel=3)
                return None
            if self.model_type == "zoedepth":
                warnings.warn("ZoeDepth takes no camera: its metric scale belongs to its training camera; pass "
                              "render_focal (the focal of that camera at the input scale it was trained at), or "
                              "patches are rendered at the image focal", UserWarning, stacklevel=3)
                return None
            return None  # depth_pro: the patch K is used
        f = float(render_focal)
        if not (math.isfinite(f) and f > 0):
            raise ValueError(f"render_focal must be a positive focal in pixels, got {render_focal!r}")
        return f

    def _geometry(self) -> dict[str, Any]:
        c = self.model.config
        t = self.model_type
        if t == "dpt":
            if getattr(c, "is_hybrid", False):
                side = _side(c.image_size)
                return {"stride": 1, "input_size": (side, side)}
            backbone = getattr(c, "backbone_config", None)
            if backbone is not None:
                if getattr(backbone, "model_type", None) == "swinv2":  # hierarchical: strides 4..32 (unverified)
                    return {"stride": 32}
                return {"stride": _reassemble_stride(_side(backbone.patch_size), c.reassemble_factors)}
            # own ViT: tokens reshaped to a square grid, so square inputs only
            return {"stride": _reassemble_stride(_side(c.patch_size), c.reassemble_factors), "aspect_range": (1.0, 1.0)}
        if t == "depth_anything":
            own, bb = _side(c.patch_size), _side(getattr(c.backbone_config, "patch_size", c.patch_size))
            return {"stride": math.lcm(own, bb)}
        if t == "zoedepth":
            return {"stride": _reassemble_stride(_side(c.backbone_config.patch_size), c.reassemble_factors)}
        side = round(_side(c.patch_size) / min(float(r) for r in c.scaled_images_ratios))
        return {"stride": 1, "input_size": (side, side)}

    def _output_conversion(self) -> dict[str, Any]:
        """How the core turns ``predicted_depth`` into metres (``InputConstraints``' output fields)."""
        resize = {"output_resize": self._output_resize} if self._output_resize else {}
        if self.model_type == "depth_pro":
            # metres = 1 / clamp(x W / f, 1e-4, 1e4) (its post-processing): inverse with scale W, canonical focal 1
            side = self._geometry()["input_size"][1]
            canonical = {} if self.use_predicted_fov else {"canonical_focal": 1.0}
            return {**resize, "output": "inverse", "inverse_scale": float(side), "depth_clamp": (1e-4, 1e4), **canonical}
        if self.output == "inverse":
            return {**resize, "output": "inverse", "inverse_scale": self.scale, "inverse_shift": self.shift}
        return resize

    def default_constraints(self) -> InputConstraints:
        pad = tuple(min(max(m, 0.0), 1.0) for m in self.mean)  # the mean colour: zero after normalisation
        return InputConstraints(render_focal=self._render_focal, pad_value=pad,
                                camera_input=self.model_type == "depth_pro",
                                **self._geometry(), **self._output_conversion())

    def _encoder_prefixes(self) -> tuple[str, ...]:
        if self.model_type == "dpt":
            return ("backbone.",) if getattr(self.model, "backbone", None) is not None else ("dpt.",)
        if self.model_type == "depth_pro":
            return ("depth_pro.encoder.", "fov_model.fov_encoder.")
        return ("backbone.",)

    # ---- the call ---------------------------------------------------------------------------
    def _device_dtype(self) -> tuple[torch.device, torch.dtype]:
        return model_device(self.model), model_dtype(self.model)

    def normalise(self, images: torch.Tensor) -> torch.Tensor:
        """RGB in [0, 1] -> the model's ``pixel_values`` (on its device and in its dtype)."""
        device, dtype = self._device_dtype()
        x = images.to(device=device, dtype=torch.float32)
        mean = torch.tensor(self.mean, dtype=torch.float32, device=device).view(1, 3, 1, 1)
        std = torch.tensor(self.std, dtype=torch.float32, device=device).view(1, 3, 1, 1)
        return ((x - mean) / std).to(dtype)

    def forward_train(self, images: torch.Tensor, K: torch.Tensor) -> TrainOutput:
        """``predicted_depth`` (b, h', w') as the network gives it, with gradients; the core fits it to the
        input size and converts it to metres as ``constraints`` say (inverse, canonical focal, clamp).

        Depth Pro with ``use_predicted_fov``: divided by the focal of its predicted field of view (a
        per-image factor of the network's own, so the core's inverse gives f_pred / (W x)).
        """
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (b, 3, h, w), got {tuple(images.shape)}")
        c = self.constraints
        h, w = images.shape[-2:]
        if c.input_size is None and (h % c.stride or w % c.stride):
            raise ValueError(f"{type(self.model).__name__}: input sides must be multiples of {c.stride}, got {h}x{w} "
                             "(PatchWrapper plans such sizes from the adapter's constraints)")
        out = self.model(pixel_values=self.normalise(images), return_dict=True)
        raw = out.predicted_depth
        if raw.ndim == 4 and raw.shape[1] == 1:
            raw = raw[:, 0]
        raw = raw.float()
        extras: dict[str, Any] = {"raw": raw, "output": self.output}
        depth = raw
        if self.model_type == "depth_pro" and self.use_predicted_fov:
            fov = out.field_of_view.float().reshape(-1)
            focal = 0.5 * images.shape[-1] / torch.tan(0.5 * torch.deg2rad(fov))
            depth = raw / focal.view(-1, 1, 1)
            extras["focal"] = focal
        if getattr(out, "field_of_view", None) is not None:
            extras["field_of_view"] = out.field_of_view
        if getattr(out, "domain_logits", None) is not None:
            extras["domain_logits"] = out.domain_logits
        return TrainOutput(depth.to(images.device), None, extras)

    # ---- loading ----------------------------------------------------------------------------
    @classmethod
    def from_pretrained_local(cls, folder: Any, *, strict: bool = True, **options: Any) -> HFDepthAdapter:
        """Load a model saved with ``save_pretrained`` from a LOCAL folder (nothing is downloaded).

        ``preprocessor_config.json`` in the folder, when present, gives the normalisation
        (``image_mean``, ``image_std``; options ``mean``/``std`` win). ``options`` are the adapter's.
        ``strict`` (default): weights missing from the folder, unexpected or of another shape raise
        (transformers would only warn and leave those layers random); False warns with the list.
        """
        if not isinstance(folder, (str, Path)):
            raise TypeError(f"folder must be a path to a local folder, got {type(folder).__name__}")
        path = Path(folder)
        if not path.is_dir():
            text = str(folder)
            if not path.exists() and looks_like_hub_name(text):
                raise ValueError(f"{text!r} looks like a hub name or URL; nothing is downloaded here: pass a local "
                                 "folder (one written by save_pretrained, holding config.json and the weights)")
            raise ValueError(f"model folder {text!r} does not exist or is not a folder: pass a local folder "
                             "written by save_pretrained")
        if not (path / "config.json").is_file():
            raise ValueError(f"{path} holds no config.json: pass a folder written by save_pretrained")
        transformers = _require_transformers()
        config = transformers.AutoConfig.from_pretrained(str(path), local_files_only=True)
        if config.model_type not in SUPPORTED_MODEL_TYPES:
            raise ValueError(f"{path}: model_type {config.model_type!r} is not supported by the 'hf' adapter "
                             f"(supported: {', '.join(SUPPORTED_MODEL_TYPES)})")
        model, info = transformers.AutoModelForDepthEstimation.from_pretrained(
            str(path), local_files_only=True, output_loading_info=True)
        problems = [f"{len(info[k])} {k.replace('_', ' ')}: {', '.join(sorted(map(str, info[k]))[:8])}"
                    for k in ("missing_keys", "unexpected_keys", "mismatched_keys", "error_msgs") if info.get(k)]
        if problems:
            message = f"weights in {path} do not match {type(model).__name__}: " + "; ".join(problems)
            if strict:
                raise ValueError(message + " (pass strict=False to load anyway)")
            warnings.warn(message, RuntimeWarning, stacklevel=2)
        model.eval()
        processor = path / "preprocessor_config.json"
        if processor.is_file():
            mean, std = _processor_normalisation(json.loads(processor.read_text()))
            if mean is not None:
                options.setdefault("mean", mean)
                options.setdefault("std", std)
        return cls(model, **options)

    def extra_repr(self) -> str:
        conv = f", scale={self.scale}, shift={self.shift}" if self.output == "inverse" else ""
        return f"model_type={self.model_type!r}, output={self.output!r}{conv}, constraints={self.constraints!r}"


def _processor_normalisation(cfg: dict) -> tuple[Optional[tuple], Optional[tuple]]:
    """mean/std in [0, 1] units from an image processor config: pixel = (x255 r - mean) / std, with
    r = rescale_factor when do_rescale (else 1) and no normalisation when do_normalize is false."""
    r = float(cfg.get("rescale_factor", 1 / 255)) if cfg.get("do_rescale", True) else 1.0
    k = 255.0 * r  # pixel = (x01 k - mean) / std = (x01 - mean / k) / (std / k)
    if not cfg.get("do_normalize", True):
        return (0.0, 0.0, 0.0), (1.0 / k,) * 3
    if "image_mean" not in cfg or "image_std" not in cfg:
        return None, None
    mean, std = _rgb(cfg["image_mean"], "image_mean"), _rgb(cfg["image_std"], "image_std")
    return tuple(m / k for m in mean), tuple(s / k for s in std)
