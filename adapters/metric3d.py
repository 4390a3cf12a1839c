"""``metric3d``: Metric3D v2 (ViT + RAFT decoder) and v1 (ConvNeXt + hourglass decoder).

Checked against YvanYin/Metric3D at commit eb5b6fac0dc155e4e52f576e304fbf11655ff339 (2025-03-13):
``hubconf.py`` (the official single-image recipe), ``mono/model/monodepth_model.py`` and
``mono/model/model_pipelines/`` (the call convention), ``mono/model/decode_heads/RAFTDepthNormalDPTDecoder5.py``
(v2) and ``HourGlassDecoder.py`` (v1) (depth bins, clamp, outputs), ``mono/utils/do_test.py`` (label scale),
``mono/configs/HourglassDecoder/*.py`` (depth ranges and input sizes). Run outside CI on that commit's
``metric3d_vit_small(pretrain=False)`` (random weights, CPU, torch 2.14, mmengine 0.10.7, mmcv-lite 2.2.0, no
xformers): ``method="full"`` with ``official_constraints("v2")`` equals the hubconf recipe at 616x1064 (largest
relative difference 1.2e-7); crop and warp ran with batches of 2 then 3; ``forward_train`` gave the 5-step GRU
sequence with gradients; its ``model_state_dict`` reloaded strictly. v1 was checked on the code only. No
upstream code is used here; the facts it relies on:

- Call: ``pred, confidence, out = model.inference({'input': x})`` (``no_grad`` inside), ``pred`` and
  ``confidence`` (B, 1, H, W), ``out`` a dict with ``prediction``, ``confidence`` and for v2
  ``predictions_list`` (the GRU sequence), ``confidence_list``, ``prediction_normal``. ``model(data)``
  (the hub ``DepthModel``) returns the same triple with gradients; the dict form is accepted too.
- Input: RGB 0-255 float, ``(x - [123.675, 116.28, 103.53]) / [58.395, 57.12, 57.375]``, padded with the
  mean colour (0 after normalisation), keep-aspect resized to 616x1064 (v2) / 544x1216 (v1) by the recipe.
- Output: depth in a canonical camera of focal 1000 px; metric = pred * f_in / 1000 with f_in the x focal
  of the image the network saw (``do_test.py`` uses (fx + fy) / 2, equal for square pixels). v2 clamps it
  to the bin range [0.1, 200]; v1's bins span [0.3, 150], but its residual refinement is not clamped.
- The decoders build their depth bins ``depth_expectation_anchor`` (a non-persistent buffer,
  exp(linspace(log min, log max, n)), n = 256 for v2, 512 for v1) with ``device="cuda"`` hard-coded, on
  the first call, repeated to that call's batch size and sliced ``[:B]`` later: CPU inference fails, and
  a larger batch after a smaller one fails to broadcast. v1 also builds a pixel mesh grid on "cuda" at
  every call (``create_mesh_grid(H, W, B)`` with its ``device="cuda"`` default).
- Sides must be multiples of 28 (v2) / 32 (v1) for an output of the input's size.

What this adapter does about it, without editing the user's code: before each call it registers the bins
buffer on every decoder that has (or is about to build) one, with batch dimension 1 (broadcasts to any
batch) and on the decoder's device, and binds the decoder's ``create_mesh_grid`` on that instance so that
it builds on the decoder's device. xformers, if installed, is called by the ViT without a device check and
breaks CPU runs: uninstall it for CPU use (nothing an adapter can change).

Depth rescaling: ``forward`` and ``forward_train`` both return **canonical-space** depth; the core multiplies
it by f_in / ``constraints.canonical_focal`` exactly once, at inference (``PatchWrapper``) and in training
(``patchwrap.finetune.TrainForward``) alike (``patchwrap.model.model_input``), so the constraints must keep
``canonical_focal``.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Mapping, Sequence
from typing import Any, Literal, Optional

import torch

from patchwrap.model.adapter import DepthAdapter, TrainOutput, model_device
from patchwrap.model.constraints import InputConstraints

__all__ = ["Metric3DAdapter", "MEAN", "STD", "TRAINING_SIZE", "STRIDE", "CANONICAL_FOCAL"]

#: Normalisation of the upstream recipe, on RGB 0-255.
MEAN = (123.675, 116.28, 103.53)
STD = (58.395, 57.12, 57.375)
#: Focal (px) of Metric3D's canonical camera.
CANONICAL_FOCAL = 1000.0
#: Input sides must be multiples of these for an output of the input's size.
STRIDE = {"v2": 28, "v1": 32}
#: The size the upstream recipe resizes (keep aspect) and pads every image to.
TRAINING_SIZE = {"v2": (616, 1064), "v1": (544, 1216)}
#: Pixels per planned patch: the training size's (the planner keeps default patches at or under it).
PIXEL_BUDGET = {v: h * w for v, (h, w) in TRAINING_SIZE.items()}
#: Depth-bin ranges (canonical metres) of the upstream configs, used when a decoder does not say.
DEPTH_RANGE = {"v2": (0.1, 200.0), "v1": (0.3, 150.0)}
#: Bin counts of the upstream decoders, used when a decoder does not say.
NUM_BINS = {"v2": 256, "v1": 512}
#: Floor of the confidence handed to the merge: the raw head is unbounded (trained toward 1 - |rel. error|),
#: and a merge weight <= 0 would drop the pixel instead of down-weighting it.
CONFIDENCE_FLOOR = 1e-3

_ANCHOR = "depth_expectation_anchor"


class _MeshGridOnDecoderDevice:
    """``decoder.create_mesh_grid(...)`` with ``device`` set to the decoder's device.

    A plain class holding the decoder (not a closure), so that the model still pickles and deep-copies.
    """

    def __init__(self, decoder: torch.nn.Module) -> None:
        self.decoder = decoder

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        fn = type(self.decoder).create_mesh_grid
        bound = inspect.signature(fn).bind(self.decoder, *args, **kwargs)
        bound.arguments["device"] = model_device(self.decoder)
        return fn(*bound.args, **bound.kwargs)


def _squeeze(t: Any, what: str) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"Metric3D model returned {what} of type {type(t).__name__}, expected a tensor")
    if t.ndim == 4 and t.shape[1] == 1:
        return t[:, 0]
    if t.ndim != 3:
        raise ValueError(f"Metric3D {what} must be (B, 1, H, W) or (B, H, W), got {tuple(t.shape)}")
    return t


def _as_output_dict(out: Any) -> Mapping[str, Any]:
    """The model's outputs as a dict with ``prediction`` (and what else it gives).

    Accepts the hub triple ``(pred, confidence, dict)``, a pair ``(pred, confidence)`` and a dict.
    """
    if isinstance(out, Mapping):
        if "prediction" not in out:
            raise ValueError(f"Metric3D model returned a dict without 'prediction' (keys: {sorted(out)})")
        return out
    if isinstance(out, Sequence) and not isinstance(out, (str, bytes)):
        for item in out:
            if isinstance(item, Mapping) and "prediction" in item:
                merged = dict(item)
                if merged.get("confidence") is None and len(out) > 1 and isinstance(out[1], torch.Tensor):
                    merged["confidence"] = out[1]
                return merged
        if len(out) >= 1 and isinstance(out[0], torch.Tensor):
            conf = out[1] if len(out) > 1 and isinstance(out[1], torch.Tensor) else None
            return {"prediction": out[0], "confidence": conf}
    if isinstance(out, torch.Tensor):
        return {"prediction": out}
    raise TypeError("Metric3D model must return (pred, confidence, output_dict), (pred, confidence) or a dict with "
                    f"'prediction', got {type(out).__name__}")


class Metric3DAdapter(DepthAdapter):
    """Metric3D v2 (ViT) and v1 (ConvNeXt): canonical focal 1000, stride 28 / 32, mean-colour padding.

    Wraps the user's model object (``hubconf.metric3d_vit_*`` / ``metric3d_convnext_*``, weights from a local
    file) in the core contract.
    ``version``: ``"v2"`` (ViT, stride 28, bins [0.1, 200]) or ``"v1"`` (ConvNeXt, stride 32, bins
    [0.3, 150]). ``constraints`` overrides the defaults (stride, canonical focal 1000, free render focal,
    mean-colour padding, camera input); it must keep ``canonical_focal``, since ``forward`` returns
    canonical-space depth that PatchWrapper rescales by f_in / canonical_focal. ``use_confidence``: hand the
    model's confidence to the merge as a weight (floored at ``CONFIDENCE_FLOOR``, capped at 1).

    Checkpoints: ``ckpt['model_state_dict']`` with keys ``depth_model.*`` (``module.`` stripped), strict by
    default (upstream loads with strict=False and hides mismatches). The bins buffer is non-persistent, so
    it is never in a checkpoint. Encoder parameters: ``depth_model.encoder.*``.
    """

    encoder_prefixes = ("depth_model.encoder.",)
    checkpoint_wrappers = ("model_state_dict", "state_dict", "model")
    checkpoint_strip = ("module.",)

    def __init__(self, model: Any, version: Literal["v2", "v1"] = "v2", constraints: Optional[InputConstraints] = None,
                 use_confidence: bool = True) -> None:
        if version not in STRIDE:
            raise ValueError(f"version must be 'v2' (ViT) or 'v1' (ConvNeXt), got {version!r}")
        if constraints is not None and isinstance(constraints, InputConstraints) and constraints.canonical_focal is None:
            raise ValueError("Metric3D predicts depth in a canonical camera: constraints.canonical_focal must be set "
                             f"(upstream: {CANONICAL_FOCAL}), or the depth would never be rescaled to metres")
        super().__init__(model, constraints)
        if not (callable(getattr(model, "inference", None)) or isinstance(model, torch.nn.Module)):
            raise TypeError("model must be a Metric3D model object with .inference({'input': x}) (hubconf.metric3d_*)")
        self.version = version
        self.use_confidence = bool(use_confidence)

    # ---------------------------------------------------------------------------------------- constraints

    def default_constraints(self) -> InputConstraints:
        return InputConstraints(
            stride=STRIDE[self.version], canonical_focal=CANONICAL_FOCAL, render_focal=None,
            pad_value=tuple(m / 255.0 for m in MEAN), camera_input=True, pixel_budget=PIXEL_BUDGET[self.version],
        )

    @staticmethod
    def official_constraints(version: Literal["v2", "v1"] = "v2") -> InputConstraints:
        """The upstream single-image recipe (``hubconf.py``) as constraints, for ``method="full"``: keep-aspect
        resize to ``TRAINING_SIZE`` and centred mean-colour padding."""
        return InputConstraints(stride=STRIDE[version], canonical_focal=CANONICAL_FOCAL, input_size=TRAINING_SIZE[version],
                                pad_value=tuple(m / 255.0 for m in MEAN), camera_input=True)

    # ---------------------------------------------------------------------------------------- quirks

    def _decoders(self) -> list[torch.nn.Module]:
        """Modules that own (or build on first call) the depth-bins buffer."""
        if not isinstance(self.model, torch.nn.Module):
            return []
        return [m for m in self.model.modules()
                if _ANCHOR in m._buffers or hasattr(m, "num_depth_regressor_anchor")
                or callable(getattr(m, "register_depth_expectation_anchor", None))]

    def prepare_model(self) -> None:
        """Make the upstream decoders device- and batch-safe (idempotent; called before every forward).

        The bins buffer is (re-)registered with batch dimension 1 on the decoder's device: an existing one
        keeps its values (row 0: all rows are equal upstream); a missing one is built as upstream does,
        exp(linspace(log min_val, log max_val, num_depth_regressor_anchor)) in float32, non-persistent.
        """
        fallback = model_device(self.model, default=None)
        for dec in self._decoders():
            device = model_device(dec, default=None) or fallback or torch.device("cpu")
            anchor = dec._buffers.get(_ANCHOR)
            if anchor is not None:
                if anchor.ndim == 2 and anchor.shape[0] == 1 and anchor.device == device:
                    pass
                else:
                    row = anchor.reshape(-1, anchor.shape[-1])[:1].to(device)
                    dec.register_buffer(_ANCHOR, row, persistent=False)
            else:
                lo, hi = DEPTH_RANGE[self.version]
                lo, hi = float(getattr(dec, "min_val", lo)), float(getattr(dec, "max_val", hi))
                n = int(getattr(dec, "num_depth_regressor_anchor", NUM_BINS[self.version]))
                bins = torch.exp(torch.linspace(math.log(lo), math.log(hi), n, device=device, dtype=torch.float32))
                dec.register_buffer(_ANCHOR, bins.unsqueeze(0), persistent=False)
            self._device_safe_mesh_grid(dec)

    @staticmethod
    def _device_safe_mesh_grid(dec: torch.nn.Module) -> None:
        """Give this decoder instance a ``create_mesh_grid`` that builds on the decoder's device (v1).

        Only the instance changes (its class and the user's code stay as they are), and only where the
        class's method takes a ``device`` argument and the instance has no override of its own.
        """
        if "create_mesh_grid" in vars(dec) or not callable(getattr(type(dec), "create_mesh_grid", None)):
            return
        try:
            params = inspect.signature(type(dec).create_mesh_grid).parameters
        except (TypeError, ValueError):
            return
        if "device" in params:
            object.__setattr__(dec, "create_mesh_grid", _MeshGridOnDecoderDevice(dec))

    # ---------------------------------------------------------------------------------------- calls

    def normalise(self, images: torch.Tensor) -> torch.Tensor:
        """RGB [0, 1] (b, 3, h, w) -> the network's input: x 255, minus MEAN, over STD."""
        mean = torch.tensor(MEAN, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
        std = torch.tensor(STD, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
        return (images * 255.0 - mean) / std

    def _check_input(self, images: torch.Tensor) -> None:
        if not isinstance(images, torch.Tensor) or images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (b, 3, h, w), got {getattr(images, 'shape', type(images).__name__)}")
        s = STRIDE[self.version]
        h, w = images.shape[-2:]
        if h % s or w % s:
            raise ValueError(f"Metric3D {self.version} needs sides that are multiples of {s} for an output of the "
                             f"input's size, got {h}x{w} (PatchWrapper pads to constraints.stride)")

    def _check_output(self, t: torch.Tensor, images: torch.Tensor, what: str) -> torch.Tensor:
        t = _squeeze(t, what)
        if tuple(t.shape) != (images.shape[0], *images.shape[-2:]):
            raise ValueError(f"Metric3D {what} is {tuple(t.shape)} for an input of {tuple(images.shape)}")
        return t

    def forward(self, images: torch.Tensor, K: torch.Tensor) -> Any:
        """Canonical-space depth (b, h, w) for images (b, 3, h, w) RGB in [0, 1] (plus ``confidence``).

        Not metric: PatchWrapper multiplies it by K[:, 0, 0] / constraints.canonical_focal (once). K is
        not read here.
        """
        self._check_input(images)
        self.prepare_model()
        data = {"input": self.normalise(images)}
        infer = getattr(self.model, "inference", None)
        if callable(infer):
            out = infer(data)
        else:
            with torch.no_grad():
                out = self.model(data)
        d = _as_output_dict(out)
        depth = self._check_output(d["prediction"], images, "depth")
        conf = d.get("confidence")
        if not self.use_confidence or conf is None:
            return depth
        conf = self._check_output(conf, images, "confidence")
        return {"depth": depth, "confidence": conf.float().clamp(CONFIDENCE_FLOOR, 1.0)}

    def forward_train(self, images: torch.Tensor, K: torch.Tensor) -> TrainOutput:
        """The training call ``model({'input': x})``, with gradients.

        ``depth``: canonical-space depth (b, h, w), turned metric by the core (x f_in / canonical_focal);
        ``confidence`` the raw head (what the upstream confidence loss compares with 1 - |rel. error|);
        ``extras``, where the model gives them: ``predictions_list`` (v2 GRU sequence, canonical, each
        (b, h, w)), ``confidence_list``, ``normal`` (b, 4, h, w: normal and its concentration, v2). K is not
        read here.
        """
        self._check_input(images)
        self.prepare_model()
        d = _as_output_dict(self.model({"input": self.normalise(images)}))
        canonical = self._check_output(d["prediction"], images, "depth")
        extras: dict[str, Any] = {}
        if d.get("predictions_list") is not None:
            extras["predictions_list"] = [self._check_output(p, images, "predictions_list item")
                                          for p in d["predictions_list"]]
        if d.get("confidence_list") is not None:
            extras["confidence_list"] = [_squeeze(c, "confidence_list item") for c in d["confidence_list"]]
        if d.get("prediction_normal") is not None:
            extras["normal"] = d["prediction_normal"]
        conf = d.get("confidence")
        conf = None if conf is None else self._check_output(conf, images, "confidence")
        return TrainOutput(canonical, conf, extras)

    def extra_repr(self) -> str:
        return f"version={self.version!r}, use_confidence={self.use_confidence}, " + super().extra_repr()
