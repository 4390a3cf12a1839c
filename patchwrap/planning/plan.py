"""Plan a layout: check the arguments once, then hand a pinhole source to the pinhole planner (``pinhole``) and
any other camera (or an ``undistort`` view) to the field-of-view planner (``fov``); add what the network sees of
each patch (``PatchLayout.model_view``) and the pixel bound of a planned patch (``max_patch_pixels``).

Convention: image sizes (H, W); K float64 3x3 with pixel centres at integer coordinates.
"""

from __future__ import annotations

import warnings
from dataclasses import replace
from typing import Any, Literal, Optional, Union

import numpy as np

from ..cameras import Camera
from ..model.constraints import InputConstraints
from ..model.model_input import plan_model_input
from ..options import DEFAULT_DOWN, DEFAULT_UNDISTORT_FOV, Method, Rotation, check_size
from .fov import plan_fov_layout
from .options import PlanOptions
from .patch import PatchLayout
from .pinhole import plan_pinhole_layout

__all__ = ["plan_layout", "plan_checked", "input_scale", "DEFAULT_MAX_PATCH_PIXELS"]

#: Pixels per patch when nothing else bounds the patch (no ``pixel_budget``, ``pixel_range`` or ``input_size``
#: in the constraints, no ``patch_size``): ``max_patch_pixels="auto"`` plans under it and warns when it binds.
DEFAULT_MAX_PATCH_PIXELS = 500_000


def plan_layout(
    image_size: tuple[int, int],
    K,
    *,
    constraints: Optional[InputConstraints] = None,
    method: Method = "warp",
    patch_size: Optional[tuple[int, int]] = None,
    num_patches: Optional[int] = None,
    focal: Optional[float] = None,
    rows: int = 1,
    padding: Optional[float] = None,
    rotation: Rotation = "upright",
    max_patch_pixels: Union[int, Literal["auto"], None] = "auto",
    down=DEFAULT_DOWN,
    undistort_fov: float = DEFAULT_UNDISTORT_FOV,
) -> PatchLayout:
    """Plan the patch cameras for an image of ``image_size`` = (H, W) seen by ``K``.

    ``K`` is a pinhole 3x3 matrix / ``Intrinsics``, or any camera of ``patchwrap.cameras`` (its size must be
    ``image_size``). Pinhole sources (and OpenCV without distortion) are planned as below; other cameras over
    their field of view (``patchwrap.planning.fov``: greedy placement of upright patches about ``down``, the source's +y
    unless gravity is known). ``method="undistort"`` is one rectified square view of ``undistort_fov`` degrees
    along the optical axis; ``"crop"`` and ``"full"`` of a non-pinhole source see it as the pinhole of its
    on-axis resolution (``camera.pinhole_K()``), as users do without patchwrap.

    Centres lie on ``rows`` horizontal lines, uniformly spaced from the leftmost to the rightmost
    admissible centre (the footprint inside the image, or at most ``padding`` of the patch
    outside). What the arguments leave free (f' unless fixed by ``focal`` or the constraints'
    ``render_focal``; h and w within the constraints; the row; n) is searched for the largest
    covered area; n is the smallest count whose adjacent footprints overlap along the row.
    ``method="full"`` is one patch, the whole image.

    ``max_patch_pixels`` bounds the pixels of a planned patch when ``patch_size`` is None: ``"auto"`` uses
    the constraints' ``pixel_budget``; with none, and no ``pixel_range`` or ``input_size`` either, it uses
    ``DEFAULT_MAX_PATCH_PIXELS`` (0.5 Mpx) and warns when that bound changed the layout. A number sets the
    bound; None lifts it. Under a bound and with f' free the planner may lower f' to cover the image.
    """
    layout = _plan_layout(image_size, K, constraints=constraints, method=method, patch_size=patch_size,
                          num_patches=num_patches, focal=focal, rows=rows, padding=padding, rotation=rotation,
                          max_patch_pixels=max_patch_pixels, down=down, undistort_fov=undistort_fov)
    for note in layout.notes:
        warnings.warn(note, UserWarning, stacklevel=2)
    return layout


def input_scale(method: Method, K_image: np.ndarray, constraints: InputConstraints) -> float:
    """Resize factor before the network: warp patches are rendered at the render focal already; the
    whole image (``method="full"``) is resized so that its focal becomes the render focal."""
    if method == "full" and constraints.render_focal is not None:
        return constraints.render_focal / float(K_image[1, 1])
    return 1.0


def _model_view(layout: PatchLayout, c: InputConstraints) -> Optional[tuple[tuple[int, int], tuple[int, int], float]]:
    tf = plan_model_input(layout.patch_size, c, input_scale(layout.method, layout.K, c))
    if tf.is_identity:
        return None
    return tf.resized, tf.input_size, tf.scale[0] * layout.patches[0].focal


def _budget(c: InputConstraints, max_patch_pixels, patch_size, method: Method) -> tuple[Optional[int], bool]:
    """(pixel bound of a planned patch or None, whether it is the default one that warns when it binds)."""
    if patch_size is not None or method == "full" or max_patch_pixels is None:
        return None, False
    if max_patch_pixels != "auto":
        return int(max_patch_pixels), False
    if c.pixel_budget is not None:
        return c.pixel_budget, False
    if c.pixel_range is not None or c.input_size is not None:
        return None, False
    return DEFAULT_MAX_PATCH_PIXELS, True


def _plan_layout(image_size: tuple[int, int], K: Any, *, constraints: Optional[InputConstraints] = None,
                 **options: Any) -> PatchLayout:
    """plan_layout without warnings (what it would warn about is in the layout's ``notes``): the arguments are
    checked here, once, and ``plan_checked`` does the work."""
    from ..validation import check_source_camera

    c = constraints if constraints is not None else InputConstraints()
    size = check_size(image_size, "image_size")
    plan_options = PlanOptions.create(**options)
    if not isinstance(c, InputConstraints):
        raise TypeError(f"constraints must be an InputConstraints, got {type(c).__name__}")
    plan_options.check_constraints(c)
    return plan_checked(size, check_source_camera(K, size, "camera" if isinstance(K, Camera) else "K"), c, plan_options)


def plan_checked(image_size: tuple[int, int], camera: Camera, constraints: InputConstraints, options: PlanOptions
         ) -> PatchLayout:
    """The layout of checked arguments: ``camera`` of ``image_size``, ``options`` (a ``PlanOptions``, or settings
    that extend it). Pinhole sources (and OpenCV without distortion) go to the pinhole planner, other cameras and
    ``undistort`` views to the field-of-view planner; crops and ``full`` of a non-pinhole source see it as the
    pinhole ``camera.pinhole_K()``."""
    c, o = constraints, options
    if o.method == "undistort" or (not camera.is_pinhole and o.method == "warp"):
        budget, default_budget = _budget(c, o.max_patch_pixels, o.patch_size, "warp")
        if o.method == "undistort" and default_budget:
            budget = None  # one view at the camera's own resolution, not the many-patch bound
        layout = plan_fov_layout(camera, constraints=c, method=o.method, patch_size=o.patch_size,
                                 num_patches=o.num_patches, focal=o.focal, padding=o.padding, down=o.down,
                                 budget=budget, undistort_fov=o.undistort_fov)
        return replace(layout, model_view=_model_view(layout, c))
    padding = 0.0 if o.padding is None else o.padding
    budget, default_budget = _budget(c, o.max_patch_pixels, o.patch_size, o.method)
    layout = plan_pinhole_layout(image_size, camera.pinhole_K(), c, o.method, o.patch_size, o.num_patches, o.focal,
                                 o.rows, padding, o.rotation, budget, default_budget)
    return replace(layout, camera=camera, model_view=_model_view(layout, c))
