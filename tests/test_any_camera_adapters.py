"""Every adapter's default layout on the KITTI-360 fisheye and the Matterport panorama: the coverage the issue asks
for, within the adapter's constraints, with no resize where a layout can avoid one."""

from __future__ import annotations

import math

import numpy as np
import pytest
from standins import StandInMetric3D, StandInUniDepth, make_model

from patchwrap import PatchWrapper
from patchwrap.cameras import Equirectangular, camera_from_dict
from patchwrap.model.model_input import plan_model_input

KITTI360_CAMERA = camera_from_dict({
    "model": "mei", "width": 1400, "height": 1400, "fx": 1336.3220825849971, "fy": 1335.7883350012958,
    "cx": 716.9432351012632, "cy": 705.7649830822158, "xi": 2.213404750785489, "k1": 0.01679823566011368,
    "k2": 1.6548773243373522, "p1": 0.00042223943394772046, "p2": 0.00042462134260997584, "max_angle_deg": 100.0})
PANORAMA = Equirectangular(width=1024, height=512)

ADAPTERS = {
    "metric3d-v2": lambda: PatchWrapper.from_adapter("metric3d", StandInMetric3D("v2"), version="v2"),
    "metric3d-v1": lambda: PatchWrapper.from_adapter("metric3d", StandInMetric3D("v1"), version="v1"),
    "unidepth-v2": lambda: PatchWrapper.from_adapter("unidepth", StandInUniDepth()),
    "newcrfs": lambda: PatchWrapper.from_adapter("newcrfs", make_model("newcrfs")),
    "dpt": lambda: PatchWrapper.from_adapter("dpt", make_model("dpt")),
    "depth_anything_v2": lambda: PatchWrapper.from_adapter("depth_anything_v2", make_model("depth_anything_v2")),
}


@pytest.mark.parametrize("camera,least", [(KITTI360_CAMERA, 0.95), (PANORAMA, 0.99)], ids=["kitti360", "panorama"])
@pytest.mark.parametrize("name", sorted(ADAPTERS))
def test_default_layout_covers_the_field_of_view_within_the_constraints(name, camera, least):
    wrapper = ADAPTERS[name]()
    c = wrapper.constraints
    layout = wrapper.plan(camera.image_size, camera)
    h, w = layout.patch_size
    assert layout.is_ray and layout.method == "warp"
    assert layout.coverage >= least, f"{name}: {layout.describe()}"
    assert 0 < layout.solid_angle_coverage <= 1
    assert not c.size_violations((h, w))
    assert plan_model_input((h, w), c).is_identity, f"{name}: {layout.describe()}"
    if c.render_focal is not None:
        assert all(math.isclose(p.focal, c.render_focal) for p in layout)
    elif c.pixel_range is None:
        assert math.isclose(layout.focal, camera.focal_per_radian)
    else:  # a patch of the camera's own resolution would hold too few pixels: the same view, rendered larger
        assert layout.focal >= camera.focal_per_radian and h * w >= c.pixel_range[0]
    if c.pixel_budget is not None:
        assert h * w <= c.pixel_budget
    directions = np.stack([p.direction for p in layout])
    assert np.allclose(np.linalg.norm(directions, axis=1), 1.0)
