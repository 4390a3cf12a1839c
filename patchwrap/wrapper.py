"""``PatchWrapper(model).predict(image, K)``: plan, extract, predict per patch, re-project and merge.

``PatchWrapper`` is the facade: it validates its settings once (``patchwrap.run.WrapperSettings``), plans from the
model's current constraints, caches layouts per (image size, constraints, camera within a tolerance;
``patchwrap.cache``), runs the loop (``patchwrap.run.predict_patches``) and converts inputs and outputs (numpy in,
numpy out).
"""

from __future__ import annotations

import inspect
import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal, Optional, Union

import numpy as np
import torch

from .cache import ToleranceCache
from .cameras import Camera, camera_cache_key
from .merging.align import PatchScales
from .merging.depth_kinds import default_depth_kind, point_map
from .merging.merge import MergedDepth, Weight
from .model.adapter import CallableAdapter, as_patch_model, model_device
from .model.constraints import InputConstraints
from .options import DEFAULT_DOWN, DEFAULT_UNDISTORT_FOV, DEPTH_KINDS, Align, DepthKind, Method, Rotation
from .planning.options import PlanOptions
from .planning.patch import PatchLayout
from .planning.plan import plan_checked
from .run import WrapperSettings, predict_patches, warn_user
from .validation import check_cameras_batch, check_image

__all__ = ["PatchWrapper", "DepthPrediction"]


@dataclass
class DepthPrediction:
    """Merged prediction: ``depth`` (H, W) or (B, H, W) float32 metres of kind ``depth_kind`` ("z": z-depth,
    "distance": along each pixel's ray), 0 where not ``valid``; ``coverage`` patches per pixel; ``spread``
    weighted std of the overlapping estimates; ``layout`` a PatchLayout (a list for a batch); ``patch_scales``,
    with ``align``, the per-patch scales and overlap residuals (``patchwrap.merging.align.PatchScales``)."""

    depth: Any
    valid: Any
    coverage: Any
    spread: Any
    layout: Union[PatchLayout, list[PatchLayout]]
    depth_kind: DepthKind = "z"
    patch_scales: Union[PatchScales, list[PatchScales], None] = None

    def points(self) -> Any:
        """The point map in the source camera frame, (H, W, 3) or (B, H, W, 3) metres, 0 where not valid
        (x right, y down, z forward; numpy or torch like ``depth``)."""
        layouts = self.layout if isinstance(self.layout, list) else [self.layout]
        depth = torch.as_tensor(self.depth).reshape(len(layouts), *layouts[0].image_size)
        valid = torch.as_tensor(self.valid).reshape(depth.shape)
        out = torch.stack([point_map(d, v, lay.source_camera, self.depth_kind)
                           for d, v, lay in zip(depth.cpu(), valid.cpu(), layouts)])
        if not isinstance(self.layout, list):
            out = out[0]
        return out.numpy() if isinstance(self.depth, np.ndarray) else out.to(self.depth.device)


def _camera_name(camera: Any) -> str:
    """How errors name the camera argument: "camera" for patchwrap.cameras models, "K" for a pinhole matrix."""
    if isinstance(camera, (Camera, dict)):
        return "camera"
    if isinstance(camera, (list, tuple)) and any(isinstance(c, Camera) for c in camera):
        return "camera"
    return "K"


class PatchWrapper:
    """Make a monocular metric depth model predict on wide images patch by patch.

    The model is called as ``model(images, K_patches)`` with images (b, 3, h, w) float32 RGB in
    [0, 1] and K_patches (b, 3, 3) float32 on its device, and returns (b, h, w) / (b, 1, h, w) metric
    z-depth of the patch camera, or a dict with ``"depth"`` and optionally ``"confidence"``. A callable
    taking one argument gets images only. A model that is not an adapter (``patchwrap.DepthAdapter``)
    runs through the ``callable`` adapter with ``constraints``. ``method`` is ``"warp"`` (rotated patch cameras, the seed
    paper's method), ``"crop"`` or ``"full"`` (the whole image through the same path: the baseline).

    ``batch_size``: patches per model call, or ``"auto"`` (the default): as many as keep a call under
    ``DEFAULT_BATCH_PIXELS`` (2 Mpx) of network input. ``max_patch_pixels``: the planner's bound on the
    pixels of a patch when ``patch_size`` is None (``plan_layout``): ``"auto"`` = the constraints'
    ``pixel_budget``, else 0.5 Mpx with a warning when nothing else bounds the patch; None lifts it.
    Each kind of warning (a crop's focal, the default pixel bound, masked depth) is given once per wrapper.

    ``align``: ``"none"`` (the default); ``"overlap"``, one scale per patch solved where patches overlap, their
    weighted mean keeping the metric scale; ``"anchor"``, the same fixed by one more model call on the whole image
    (``method="full"`` for pinhole sources, the ``undistort`` view for fisheyes and panoramas). Alignment holds an
    image's patch predictions until all are in (N x h x w floats), the one mode that does.
    """

    _CACHE_SIZE = 32

    def __init__(
        self,
        model: Callable,
        *,
        constraints: Optional[InputConstraints] = None,
        method: Method = "warp",
        patch_size: Optional[tuple[int, int]] = None,
        num_patches: Optional[int] = None,
        focal: Optional[float] = None,
        rows: int = 1,
        padding: Optional[float] = None,
        rotation: Rotation = "upright",
        batch_size: Union[int, Literal["auto"]] = "auto",
        max_patch_pixels: Union[int, Literal["auto"], None] = "auto",
        device: Union[str, torch.device, None] = None,
        weight: Weight = "gaussian",
        dtype: Union[str, torch.dtype, None] = None,
        invalid_depth: Literal["raise", "mask"] = "raise",
        align: Align = "none",
        depth_kind: Optional[DepthKind] = None,
        down: Sequence[float] = DEFAULT_DOWN,
        undistort_fov: float = DEFAULT_UNDISTORT_FOV,
    ) -> None:
        if not callable(model):
            raise TypeError(f"model must be callable (a torch.nn.Module or a function), got {type(model).__name__}")
        if constraints is not None and not isinstance(constraints, InputConstraints):
            raise TypeError(f"constraints must be an InputConstraints or None, got {type(constraints).__name__}")
        if isinstance(dtype, torch.dtype):
            dtype = str(dtype).replace("torch.", "")
        if getattr(model, "constraints", None) is None or not callable(getattr(model, "forward_train", None)):
            # a bare callable runs through the `callable` adapter, with the constraints it carries or is given
            own = getattr(model, "constraints", None)
            model = CallableAdapter(model, constraints or (own if isinstance(own, InputConstraints) else None))
        self.model = model
        self._constraints = constraints
        self.settings = WrapperSettings.create(
            method=method, patch_size=patch_size, num_patches=num_patches, focal=focal, rows=rows, padding=padding,
            rotation=rotation, batch_size=batch_size, max_patch_pixels=max_patch_pixels, weight=weight, dtype=dtype,
            invalid_depth=invalid_depth, align=align, depth_kind=depth_kind, down=tuple(down),
            undistort_fov=undistort_fov,
        )
        self.settings.check_constraints(self.constraints)
        self.device = torch.device(device) if device is not None else model_device(model)
        self._call = as_patch_model(model)
        self._layouts: ToleranceCache[PatchLayout] = ToleranceCache(self._CACHE_SIZE)
        self._mode_lock = threading.Lock()
        self._active = 0
        self._restore_training = False
        self._warned: set[str] = set()
        #: Patch pixels masked so far (``invalid_depth="mask"``); only the first masking warns.
        self.masked_pixels = 0

    def _warn_once(self, key: str, message: str, category: type[Warning]) -> None:
        with self._mode_lock:
            if key in self._warned:
                return
            self._warned.add(key)
        warn_user(message, category)

    @property
    def constraints(self) -> InputConstraints:
        """What the next layout is planned with: the ``constraints`` given, else the adapter's, read now.

        An adapter may derive its constraints from its model's state (the baseline's training focal
        lives in a buffer a checkpoint sets), so they are read at every plan, never copied.
        """
        return self._constraints if self._constraints is not None else self.model.constraints

    @classmethod
    def from_adapter(cls, name: str, model: Any, **options: Any) -> PatchWrapper:
        """A wrapper around ``model`` through the adapter registered as ``name``.

        ``options`` holds the adapter's own options (those its constructor names, e.g. a domain
        preset) and PatchWrapper's (``method``, ``patch_size``, ``batch_size``, ...) in one call;
        the wrapper plans with the adapter's current constraints unless ``constraints`` is given.
        """
        from .model.registry import get_adapter

        adapter_cls = get_adapter(name)
        wrapper_names = set(inspect.signature(cls.__init__).parameters) - {"self", "model"}
        accepted = set(inspect.signature(adapter_cls.__init__).parameters) - {"self", "model"}
        # a name both take (``focal``: the training focal of a camera-less family, ``constraints``)
        # belongs to the adapter, and the wrapper plans with the adapter's constraints
        adapter_opts = {k: v for k, v in options.items() if k in accepted}
        wrapper_opts = {k: v for k, v in options.items() if k in wrapper_names and k not in accepted}
        unknown = sorted(set(options) - set(adapter_opts) - set(wrapper_opts))
        if unknown:
            raise TypeError(f"unknown option(s) {', '.join(unknown)} for adapter {name!r}: adapter options are "
                            f"{', '.join(sorted(accepted)) or 'none'}; wrapper options are "
                            f"{', '.join(sorted(wrapper_names))}")
        return cls(adapter_cls(model, **adapter_opts), **wrapper_opts)

    def plan(self, image_size: tuple[int, int], camera: Any, constraints: Optional[InputConstraints] = None
             ) -> PatchLayout:
        """The layout for an image of ``image_size`` = (H, W) seen by ``camera`` (a 3x3 K, ``Intrinsics`` or a
        ``patchwrap.cameras`` camera), under ``constraints`` (default: the current ones). Cached per (size,
        constraints, camera model) and the camera's parameters within a relative 1e-7 (``patchwrap.cache``)."""
        size = (int(image_size[0]), int(image_size[1]))
        (cam,) = check_cameras_batch(camera, 1, size, "camera" if isinstance(camera, (Camera, dict)) else "K")
        return self._layout(size, cam, self.constraints if constraints is None else constraints)

    def _layout(self, size: tuple[int, int], camera: Any, constraints: InputConstraints) -> PatchLayout:
        s = self.settings
        planned = []
        exact, arrays = camera_cache_key(camera)

        def build() -> PatchLayout:
            planned.append(True)
            return plan_checked(size, camera, constraints, s)

        layout = self._layouts.get((size, constraints, exact), arrays, build)
        if planned:
            for note in layout.notes:
                self._warn_once("pixel_bound", note + " (warned once per wrapper)", UserWarning)
        render = constraints.render_focal
        if planned and s.method == "crop" and render is not None and abs(layout.focal / render - 1) > 0.01:
            self._warn_once("crop_focal", f"crop patches keep the image focal f={layout.focal:.1f}, but the model "
                            f"expects render_focal={render:.1f}: its metric depth will be about "
                            f"{render / layout.focal:.2f} times off (use method='warp'; warned once per wrapper)",
                            RuntimeWarning)
        return layout

    def predict(self, image: Any, camera: Any = None, *, K: Any = None,
                depth_kind: Optional[DepthKind] = None) -> Union[DepthPrediction, list[DepthPrediction]]:
        """Merged metric depth of ``image`` seen by ``camera``.

        ``image``: numpy (H, W, 3) uint8 RGB (or float in [0, 1]), torch (3, H, W) / (B, 3, H, W)
        uint8 or float in [0, 1], or a list of single images of any sizes with a list of cameras (or one camera
        for all), which returns a list of DepthPrediction; a batch or a list goes through one pipeline, its
        images' patches sharing model calls. ``camera``: a pinhole 3x3 K (array/tensor, (B, 3, 3)), ``Intrinsics``, or
        any camera of ``patchwrap.cameras`` (``Fisheye``, ``Mei``, ``OpenCV``, ``Equirectangular``, or a list
        of B cameras); ``K=`` is the same argument under its pinhole name. ``depth_kind``: "z" or "distance"
        (default: the wrapper's, else the camera's: "z" for pinhole and OpenCV, "distance" for fisheyes and
        panoramas, where z is undefined past 90 degrees). numpy in -> numpy out; torch in -> torch out on the
        input's device.
        """
        if K is not None and camera is not None:
            raise TypeError("give the camera once: predict(image, camera) or predict(image, K=K)")
        camera = K if camera is None else camera
        if camera is None:
            raise TypeError("predict() needs the camera: predict(image, K) with a 3x3 K, or a patchwrap.cameras camera")
        if depth_kind is not None and depth_kind not in DEPTH_KINDS:
            raise ValueError(f"depth_kind must be 'z', 'distance' or None, got {depth_kind!r}")
        if isinstance(image, (list, tuple)):
            if not all(isinstance(im, (np.ndarray, torch.Tensor)) for im in image):
                kinds = sorted({type(im).__name__ for im in image})
                raise TypeError("image must be a numpy array (H, W, 3), a torch tensor (3, H, W) / (B, 3, H, W), or a "
                                f"list of single images; got a list of {', '.join(kinds) or 'nothing'}")
            return self._predict_list(image, camera, depth_kind)
        on_device = isinstance(image, torch.Tensor) and image.device.type != "cpu"
        batch, was_numpy, batched = check_image(image, "image", check_range=not on_device)
        image_range = torch.stack(torch.aminmax(batch)) if on_device and image.is_floating_point() else None
        H_img, W_img = batch.shape[-2:]
        cams = check_cameras_batch(camera, batch.shape[0], (H_img, W_img), _camera_name(camera))
        constraints = self.constraints
        layouts = [self._layout((H_img, W_img), k, constraints) for k in cams]
        merged, kinds = self._run(batch, layouts, constraints, depth_kind, image_range)
        return self._package(merged, layouts, image, was_numpy, batched, kinds[0])

    def _predict_list(self, images: Sequence[Any], camera: Any, depth_kind: Optional[DepthKind]
                      ) -> list[DepthPrediction]:
        """``predict`` for a list of images of any sizes, one camera each (or one camera for all): one pipeline, the
        patches of all images sharing model calls where their patch sizes agree; a DepthPrediction per image."""
        if not images:
            raise ValueError("image: got an empty list; give one or more images")
        n = len(images)
        if isinstance(camera, (list, tuple)) and len(camera) != n:
            raise ValueError(f"camera: with a list of {n} images give one camera or a list of {n} cameras, "
                             f"got a list of {len(camera)}")
        per_image = list(camera) if isinstance(camera, (list, tuple)) else [camera] * n
        constraints = self.constraints
        tensors, layouts, formats, ranges = [], [], [], []
        for i, (im, cam) in enumerate(zip(images, per_image)):
            on_device = isinstance(im, torch.Tensor) and im.device.type != "cpu"
            t, was_numpy, batched = check_image(im, f"image[{i}]", check_range=not on_device)
            if batched:
                raise ValueError(f"image[{i}]: a list holds single images, (H, W, 3) numpy or (3, H, W) tensors; "
                                 f"got a batch of shape {tuple(im.shape)}")
            if on_device and im.is_floating_point():
                ranges.append(torch.stack(torch.aminmax(t)))
            size = (int(t.shape[-2]), int(t.shape[-1]))
            (k,) = check_cameras_batch(cam, 1, size, f"{_camera_name(cam)}[{i}]")
            tensors.append(t[0])
            layouts.append(self._layout(size, k, constraints))
            formats.append(was_numpy)
        image_range = None
        if ranges:
            r = torch.stack(ranges)
            image_range = torch.stack([r[:, 0].min(), r[:, 1].max()])
        merged, kinds = self._run(tensors, layouts, constraints, depth_kind, image_range, one_kind=False)
        return [self._package([m], [lay], im, was_numpy, False, kind)
                for m, lay, im, was_numpy, kind in zip(merged, layouts, images, formats, kinds)]

    def _run(self, images: Any, layouts: list[PatchLayout], constraints: InputConstraints,
             depth_kind: Optional[DepthKind], image_range: Optional[torch.Tensor], *, one_kind: bool = True
             ) -> tuple[list[MergedDepth], list[str]]:
        """predict_patches in eval mode and under no_grad, with the wrapper's warnings; (merged maps, the depth kind
        of each). ``one_kind``: a batch, whose cameras must agree on their default kind."""
        kind = depth_kind or self.settings.depth_kind
        kinds = [kind or default_depth_kind(lay) for lay in layouts]
        if one_kind and len(set(kinds)) > 1:
            raise ValueError("the cameras of one batch default to different depth kinds: pass depth_kind='z' or "
                             "'distance'")
        masked = [0]

        def on_masked(n: int) -> None:
            masked[0] += n

        self._enter_eval()
        try:
            with torch.no_grad():
                anchors = None
                if self.settings.align == "anchor":
                    anchors = self._anchors(images, layouts, constraints, kinds, on_masked)
                merged = predict_patches(self._call, images, layouts, constraints=constraints,
                                         settings=self.settings, device=self.device, on_masked=on_masked,
                                         depth_kind=kind, image_range=image_range, anchors=anchors)
        finally:
            self._leave_eval()
        if masked[0]:
            with self._mode_lock:
                self.masked_pixels += masked[0]
            self._warn_once("invalid_depth", f"masking {masked[0]} patch pixels where the model returned non-finite "
                            "or non-positive depth (warned once per wrapper; the total so far is in "
                            "PatchWrapper.masked_pixels)", RuntimeWarning)
        if "z" in kinds:
            self._warn_kind(merged, [lay for lay, k in zip(layouts, kinds) if k == "z"], "z")
        return merged, kinds

    def _anchors(self, images: Any, layouts: list[PatchLayout], constraints: InputConstraints, kinds: list[str],
                 on_masked: Callable[[int], None]) -> list[torch.Tensor]:
        """The full-image depth of every image, of its merge's kind, for ``align="anchor"``: the whole image at the
        model's terms for pinhole sources, the undistorted view for other cameras."""
        settings = self.settings.model_copy(update={"align": "none"})
        out = []
        for b, (lay, kind) in enumerate(zip(layouts, kinds)):
            method = "full" if lay.camera.is_pinhole else "undistort"
            anchor_settings = settings.model_copy(update={"method": method, "patch_size": None, "num_patches": None,
                                                          "focal": None, "rows": 1, "padding": None})
            camera = lay.camera
            exact, arrays = camera_cache_key(camera)
            options = PlanOptions(method=method, max_patch_pixels=settings.max_patch_pixels, down=settings.down,
                                  undistort_fov=settings.undistort_fov)

            def build(size=lay.image_size, camera=camera, options=options) -> PatchLayout:
                return plan_checked(size, camera, constraints, options)

            anchor_layout = self._layouts.get((lay.image_size, constraints, exact, "anchor", method), arrays, build)
            (merged,) = predict_patches(self._call, [images[b]], [anchor_layout], constraints=constraints,
                                        settings=anchor_settings, device=self.device, on_masked=on_masked,
                                        depth_kind=kind)
            out.append(merged.depth)
        return out

    def _warn_kind(self, merged: list[MergedDepth], layouts: list[PatchLayout], kind: str) -> None:
        if kind != "z":
            return
        for lay in layouts:
            if not lay.camera.is_pinhole and lay.camera.max_angle >= math.pi / 2:
                self._warn_once("z_past_90", "z-depth is undefined for rays at or past 90 degrees off axis: those "
                                f"pixels of the {lay.camera.model} camera are masked (valid=False); ask for "
                                "depth_kind='distance' to keep them (warned once per wrapper)", RuntimeWarning)
                return

    __call__ = predict

    def _enter_eval(self) -> None:
        """Eval mode for the first of any concurrent predictions; a training model is restored by the last."""
        with self._mode_lock:
            if self._active == 0:
                self._restore_training = self.model.training
                self.model.eval()
            self._active += 1

    def _leave_eval(self) -> None:
        with self._mode_lock:
            self._active -= 1
            if self._active == 0 and self._restore_training:
                self.model.train()

    @staticmethod
    def _package(merged: list[MergedDepth], layouts: list[PatchLayout], image: Any, was_numpy: bool,
                 batched: bool, kind: str = "z") -> DepthPrediction:
        fields = {}
        for name in ("depth", "valid", "coverage", "spread"):
            t = torch.stack([getattr(m, name) for m in merged]) if batched else getattr(merged[0], name)
            fields[name] = t.cpu().numpy() if was_numpy else t.to(image.device)
        scales = [m.patch_scales for m in merged]
        return DepthPrediction(**fields, layout=layouts if batched else layouts[0], depth_kind=kind,
                               patch_scales=(scales if batched else scales[0]) if any(scales) else None)
