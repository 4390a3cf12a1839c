"""Hypothesis property tests of the patch-camera geometry."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from reference.geometry import depth_ratio

from patchwrap import make_patch
from patchwrap.planning.geometry import rotation_toward

focal = st.floats(100.0, 2000.0)
side = st.integers(8, 800)
frac = st.floats(0.0, 1.0)


@st.composite
def camera_and_centre(draw):
    W, H = draw(st.integers(64, 2000)), draw(st.integers(64, 1200))
    fx = draw(focal)
    fy = fx * draw(st.floats(0.9, 1.1))
    K = np.array([[fx, 0, draw(st.floats(0.3, 0.7)) * W], [0, fy, draw(st.floats(0.3, 0.7)) * H], [0, 0, 1.0]])
    centre = (draw(frac) * (W - 1), draw(frac) * (H - 1))
    return K, centre


@settings(max_examples=200, deadline=None)
@given(camera_and_centre(), side, side, focal, st.sampled_from(["upright", "paper"]))
def test_patch_centre_maps_to_patch_principal_point(cam, h, w, f_patch, rotation):
    K, centre = cam
    p = make_patch(K, centre, (h, w), focal=f_patch, rotation=rotation)
    q = p.H @ np.array([centre[0], centre[1], 1.0])
    assert q[2] > 0
    assert np.allclose(q[:2] / q[2], ((w - 1) / 2, (h - 1) / 2), atol=1e-6 * max(h, w))
    # the patch's footprint maps back: H^-1 of the patch centre is the image centre
    back = np.linalg.inv(p.H) @ np.array([(w - 1) / 2, (h - 1) / 2, 1.0])
    assert np.allclose(back[:2] / back[2], centre, atol=1e-6 * max(K[0, 0], 1.0))


@settings(max_examples=200, deadline=None)
@given(camera_and_centre(), st.sampled_from(["upright", "paper"]))
def test_rotation_is_proper_and_points_at_the_centre(cam, rotation):
    K, centre = cam
    R = rotation_toward(K, centre, rotation)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)
    d = np.linalg.solve(K, np.array([centre[0], centre[1], 1.0]))
    r = R @ d
    assert r[2] > 0 and np.allclose(r[:2], 0, atol=1e-12 * np.linalg.norm(d))


@settings(max_examples=100, deadline=None)
@given(camera_and_centre(), side, side)
def test_crop_patch_centre_and_offsets(cam, h, w):
    K, centre = cam
    p = make_patch(K, centre, (h, w), method="crop")
    x0, y0 = p.crop_offset
    assert p.center == (x0 + (w - 1) / 2, y0 + (h - 1) / 2)
    assert abs(p.center[0] - centre[0]) <= 0.5 and abs(p.center[1] - centre[1]) <= 0.5
    assert np.array_equal(p.H, np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]]))


@settings(max_examples=100, deadline=None)
@given(camera_and_centre(), st.floats(0.5, 80.0), st.floats(-0.9, 0.9), st.floats(-0.9, 0.9))
def test_depth_ratio_converts_z_between_frames(cam, z, a, b):
    """A 3D point X at image z-depth z has patch z-depth (R X)_z = z r_z."""
    K, centre = cam
    R = rotation_toward(K, centre)
    W, H = 2 * K[0, 2], 2 * K[1, 2]
    xy = torch.tensor([[(0.5 + a / 2) * W, (0.5 + b / 2) * H]], dtype=torch.float64)
    X = z * np.linalg.solve(K, np.array([xy[0, 0].item(), xy[0, 1].item(), 1.0]))
    r_z = depth_ratio(R, K, xy)[0].item()
    assert np.isclose((R @ X)[2], z * r_z, rtol=1e-10)
