"""Checks where the image and its camera meet."""

from __future__ import annotations

import numpy as np
import pytest

from patchwrap.options import check_max_patch_pixels
from patchwrap.validation import check_intrinsics_fit

KITTI_K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])


def test_principal_point_must_lie_in_the_image():
    check_intrinsics_fit(KITTI_K, (375, 1242))
    with pytest.raises(ValueError, match=r"K does not match an image of 10 x 10 \(W x H\): cx = 609\.6 lies outside "
                                         r"\[-0\.5, W-0\.5\]"):
        check_intrinsics_fit(KITTI_K, (10, 10))
    with pytest.raises(ValueError, match=r"cy = 172\.9 lies outside \[-0\.5, H-0\.5\]"):
        check_intrinsics_fit(KITTI_K, (100, 1242))


@pytest.mark.parametrize("bad", [0, -5, 1.5, True, "big"])
def test_max_patch_pixels_forms(bad):
    assert check_max_patch_pixels("auto") == "auto" and check_max_patch_pixels(None) is None
    assert check_max_patch_pixels(1000) == 1000
    with pytest.raises(ValueError, match="max_patch_pixels"):
        check_max_patch_pixels(bad)
