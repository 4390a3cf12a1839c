"""Patch-camera rotations (patchwrap/planning/geometry.py) and patch extraction (patchwrap/sampling/extract.py).

Convention under test (DESIGN.md): pixel centres at integer coordinates; R = R_patch_from_image turns
the image camera toward the patch centre; H = K' R K^-1 maps image pixels to patch pixels and a patch
pixel p' reads the image at H^-1 p' (bilinear for colour, nearest for dense depth, z' = z r_z).
The reference for the warp is cv2.warpPerspective with the same H as its forward (src -> dst) map.
"""

from __future__ import annotations

import functools
import json
import math

import cv2
import numpy as np
import pytest
import torch
from conftest import require_data
from hypothesis import given, settings
from hypothesis import strategies as st

from patchwrap import Intrinsics, PatchLayout, extract_depth, extract_patches, make_patch, patch_valid_mask, plan_layout
from patchwrap.planning.geometry import homography_image_to_patch, rotation_toward
from patchwrap.planning.patch import PatchCamera
from patchwrap.sampling.extract import extract_patch_batch

PATCH = (300, 450)


# ---------------------------------------------------------------------------------------------
# data


@functools.cache
def _kitti_frames() -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    kitti_dir = require_data("kitti_raw")
    manifest = kitti_dir / "manifest.json"
    out = []
    for entry in json.loads(manifest.read_text()):
        bgr = cv2.imread(str(kitti_dir / entry["image"]), cv2.IMREAD_COLOR)
        assert bgr is not None, entry["image"]
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
        out.append((np.ascontiguousarray(rgb), np.array(entry["K"], dtype=np.float64)))
    return tuple(out)


def kitti(i: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) float32 RGB in [0, 1] and its K."""
    return _kitti_frames()[i]


def to_tensor(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(img).permute(2, 0, 1).contiguous()


@functools.cache
def synthetic(H: int = 375, W: int = 1242) -> np.ndarray:
    """A smooth, non-symmetric colour image, (H, W, 3) float32 in [0.1, 0.9]."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    img = np.stack(
        [
            0.5 + 0.4 * np.sin(xx / 37.0 + yy / 53.0),
            0.5 + 0.4 * np.cos(xx / 61.0 - yy / 29.0),
            0.1 + 0.8 * (xx / W) * (yy / H),
        ],
        -1,
    )
    return img.astype(np.float32)


@functools.cache
def smooth_depth(H: int = 375, W: int = 1242) -> torch.Tensor:
    """A smooth, non-symmetric z-depth map in metres, (H, W) float32."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    return torch.from_numpy((4.0 + 30.0 * (yy / H) ** 2 + 2.0 * np.sin(xx / 80.0) + 0.003 * xx).astype(np.float32))


@functools.cache
def layout(name: str) -> PatchLayout:
    img, K = kitti(0)
    size = img.shape[:2]
    kwargs = {
        "default": {},
        "focal600": {"focal": 600.0},
        "focal850": {"focal": 850.0},
        "paper": {"rotation": "paper"},
        "crop": {"method": "crop"},
        "pad_warp": {"padding": 0.2},
        "pad_crop": {"method": "crop", "padding": 0.2},
    }[name]
    return plan_layout(size, K, patch_size=PATCH, **kwargs)


def source_points(p: PatchCamera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Image point (x, y) read by every patch pixel, and the homogeneous scale, float64, (h, w) each."""
    h, w = p.size
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    q = np.stack([gx, gy, np.ones_like(gx)], -1) @ np.linalg.inv(p.H).T
    return q[..., 0] / q[..., 2], q[..., 1] / q[..., 2], q[..., 2]


def mirrored_layout(lay: PatchLayout, W: int) -> PatchLayout:
    """The same patches for the horizontally flipped image: flipped K, centres x -> W - 1 - x."""
    Kf = Intrinsics.from_matrix(lay.K).flipped(W).numpy()
    patches = tuple(
        make_patch(Kf, (W - 1 - p.center[0], p.center[1]), p.size, method=lay.method, focal=p.focal, rotation=lay.rotation)
        for p in lay
    )
    return PatchLayout(lay.image_size, Kf, patches, lay.method, lay.rotation, lay.padding)


# ---------------------------------------------------------------------------------------------
# rotation_toward


def Rx(t: float) -> np.ndarray:  # seed paper eq. 10, second factor
    return np.array([[1.0, 0.0, 0.0], [0.0, math.cos(t), -math.sin(t)], [0.0, math.sin(t), math.cos(t)]])


def Ry(t: float) -> np.ndarray:  # seed paper eq. 10, first factor
    return np.array([[math.cos(t), 0.0, -math.sin(t)], [0.0, 1.0, 0.0], [math.sin(t), 0.0, math.cos(t)]])


def normalised_ray(K: np.ndarray, center) -> np.ndarray:
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return np.array([(center[0] - cx) / fx, (center[1] - cy) / fy, 1.0])


cameras = st.builds(
    lambda fx, ratio, cx, cy: np.array([[fx, 0.0, cx], [0.0, fx * ratio, cy], [0.0, 0.0, 1.0]]),
    st.floats(200.0, 2000.0), st.floats(0.8, 1.25), st.floats(100.0, 1200.0), st.floats(50.0, 600.0),
)
offsets = st.floats(-1500.0, 1500.0)


@settings(max_examples=150, deadline=None)
@given(cameras, offsets, offsets, st.sampled_from(["upright", "paper"]))
def test_rotation_toward_is_a_rotation_onto_the_ray(K, ox, oy, rotation):
    center = (K[0, 2] + ox, K[1, 2] + oy)
    R = rotation_toward(K, center, rotation)
    assert R.shape == (3, 3)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    d = np.linalg.solve(K, [center[0], center[1], 1.0])
    r = R @ d
    assert r[2] > 0
    np.testing.assert_allclose(r[:2] / np.linalg.norm(r), [0.0, 0.0], atol=1e-12)  # R d parallel to +z


@settings(max_examples=150, deadline=None)
@given(cameras, offsets, offsets)
def test_upright_has_no_roll_and_matches_design_formula(K, ox, oy):
    center = (K[0, 2] + ox, K[1, 2] + oy)
    R = rotation_toward(K, center, "upright")
    x_axis = R.T @ np.array([1.0, 0.0, 0.0])  # the patch x axis in the image camera frame
    assert abs(x_axis[1]) < 1e-12
    d = normalised_ray(K, center)
    expected = Rx(math.atan(d[1] / math.sqrt(1.0 + d[0] ** 2))) @ Ry(math.atan(d[0]))
    np.testing.assert_allclose(R, expected, atol=1e-12)
    assert np.allclose(rotation_toward(K, center), R)  # the default is upright


@settings(max_examples=150, deadline=None)
@given(cameras, offsets, offsets)
def test_paper_rotation_is_eq_9_10(K, ox, oy):
    center = (K[0, 2] + ox, K[1, 2] + oy)
    d = normalised_ray(K, center)
    theta_y = math.atan(d[1])
    theta_x = math.atan(d[0] / math.sqrt(1.0 + d[1] ** 2))
    expected = Ry(theta_x) @ Rx(theta_y)
    np.testing.assert_allclose(rotation_toward(K, center, "paper"), expected, atol=1e-12)


def test_paper_rotation_eq_9_numbers():
    """Eq. 9 in pixels with one focal f: theta_x = atan((x - px) / sqrt(f^2 + (y - py)^2)), theta_y = atan((y - py) / f)."""
    f, px, py = 721.5377, 609.5593, 172.854
    K = np.array([[f, 0, px], [0, f, py], [0, 0, 1]])
    xc, yc = 1100.0, 20.0
    tx = math.atan((xc - px) / math.sqrt(f**2 + (yc - py) ** 2))
    ty = math.atan((yc - py) / f)
    R = rotation_toward(K, (xc, yc), "paper")
    np.testing.assert_allclose(R, Ry(tx) @ Rx(ty), atol=1e-12)
    with pytest.raises(ValueError):
        rotation_toward(K, (xc, yc), "sideways")


def test_upright_and_paper_agree_on_principal_row_and_differ_off_it():
    _, K = kitti(0)
    cy = K[1, 2]
    for x in (-300.0, 0.0, 100.0, 609.5593, 900.0, 1241.0, 1600.0):
        np.testing.assert_allclose(rotation_toward(K, (x, cy), "upright"), rotation_toward(K, (x, cy), "paper"),
                                   atol=1e-14, rtol=0)
    rolls = []
    for x, y in ((0.0, 0.0), (1241.0, 374.0), (100.0, 300.0), (1000.0, 50.0)):
        Ru, Rp = rotation_toward(K, (x, y), "upright"), rotation_toward(K, (x, y), "paper")
        assert np.max(np.abs(Ru - Rp)) > 1e-3
        # both send the ray to +z, so they differ by a roll about the patch's optical axis
        Q = Rp @ Ru.T
        np.testing.assert_allclose(Q[2], [0.0, 0.0, 1.0], atol=1e-12)
        np.testing.assert_allclose(Q[:, 2], [0.0, 0.0, 1.0], atol=1e-12)
        roll = math.degrees(math.atan2(Q[1, 0], Q[0, 0]))
        assert abs(roll) > 0.1
        # the paper's patch x axis is not horizontal there
        assert abs((Rp.T @ [1.0, 0.0, 0.0])[1]) > 1e-3
        rolls.append(roll)
    # mirrored centres roll the opposite way (top-left vs bottom-right of the principal point)
    assert np.sign(rolls[0]) == np.sign(rolls[1]) and np.sign(rolls[2]) != np.sign(rolls[0])


def test_paper_roll_is_small_on_the_kitti_row():
    """DESIGN.md: under 0.6 degree on KITTI's single row."""
    lay = layout("paper")
    _, K = kitti(0)
    rolls = []
    for p in lay:
        Q = p.R @ rotation_toward(K, p.center, "upright").T
        rolls.append(abs(math.degrees(math.atan2(Q[1, 0], Q[0, 0]))))
    assert max(rolls) < 0.6
    assert max(rolls) > 0.0  # the row is off cy: the side patches do roll


@pytest.mark.parametrize("name", ["default", "focal600", "paper"])
def test_patch_homography_sends_centre_to_patch_centre(name):
    lay = layout(name)
    for p in lay:
        h, w = p.size
        np.testing.assert_allclose(p.H, p.K @ p.R @ np.linalg.inv(lay.K), rtol=1e-12, atol=1e-12)
        q = p.H @ [p.center[0], p.center[1], 1.0]
        np.testing.assert_allclose(q[:2] / q[2], [(w - 1) / 2, (h - 1) / 2], atol=1e-9)
        np.testing.assert_allclose(p.K, [[p.focal, 0, (w - 1) / 2], [0, p.focal, (h - 1) / 2], [0, 0, 1]])


# ---------------------------------------------------------------------------------------------
# warp extraction against OpenCV


@pytest.mark.parametrize("image", ["kitti", "synthetic"])
@pytest.mark.parametrize("name", ["default", "focal600", "focal850", "paper"])
def test_warp_matches_cv2_warp_perspective(image, name):
    img = kitti(0)[0] if image == "kitti" else synthetic()
    H_img, W_img = img.shape[:2]
    lay = layout(name)
    if name.startswith("focal"):
        assert lay.focal == float(name[5:]) != lay.K[1, 1]
    assert len(lay) >= 2
    patches = extract_patches(to_tensor(img), lay)
    assert patches.shape == (len(lay), 3) + PATCH and patches.dtype == torch.float32
    valid = patch_valid_mask(lay).numpy()
    tol = 2e-3 * float(img.max() - img.min())
    for i, p in enumerate(lay):
        h, w = p.size
        ref = cv2.warpPerspective(img, p.H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        x, y, _ = source_points(p)
        inner = (x >= 2) & (x <= W_img - 3) & (y >= 2) & (y <= H_img - 3)
        assert inner.mean() > 0.9, "too few interior pixels for the comparison to mean anything"
        assert valid[i][inner].all()
        err = np.abs(patches[i].permute(1, 2, 0).numpy() - ref)[inner]
        assert err.max() <= tol, f"patch {i}: max |patchwrap - cv2| = {err.max():.3g} > {tol:.3g}"


# ---------------------------------------------------------------------------------------------
# crop path


def test_crop_path_is_plain_slicing():
    img, K = kitti(0)
    t = to_tensor(img)
    lay = layout("crop")
    assert lay.method == "crop" and len(lay) >= 2
    patches = extract_patches(t, lay)
    h, w = PATCH
    for i, p in enumerate(lay):
        x0, y0 = p.crop_offset
        assert isinstance(x0, int) and isinstance(y0, int)
        np.testing.assert_array_equal(p.R, np.eye(3))
        np.testing.assert_allclose(p.K, Intrinsics.from_matrix(K).cropped(x0, y0).numpy())
        assert torch.equal(patches[i], t[:, y0 : y0 + h, x0 : x0 + w])
    assert patch_valid_mask(lay).all()
    # uint8 input stays uint8 and is sliced too
    t8 = torch.from_numpy((img * 255).round().astype(np.uint8)).permute(2, 0, 1).contiguous()
    p8 = extract_patches(t8, lay)
    assert p8.dtype == torch.uint8
    x0, y0 = lay[1].crop_offset
    assert torch.equal(p8[1], t8[:, y0 : y0 + h, x0 : x0 + w])
    # dense depth through a crop layout is slicing too (r_z = 1)
    z = smooth_depth()
    dz = extract_depth(z, lay, sparse=False).depth
    for i, p in enumerate(lay):
        x0, y0 = p.crop_offset
        assert torch.equal(dz[i], z[y0 : y0 + h, x0 : x0 + w])


@pytest.mark.parametrize("offset", [(0, 0), (137, 41), (792, 75)])
def test_warp_machinery_reproduces_a_crop(offset):
    """K' = K.cropped(x0, y0), R = I, through grid_sample: equals the slice within 1e-4."""
    img, K = kitti(0)
    t = to_tensor(img)
    H_img, W_img = img.shape[:2]
    h, w = PATCH
    x0, y0 = offset
    assert x0 + w <= W_img and y0 + h <= H_img
    K_patch = Intrinsics.from_matrix(K).cropped(x0, y0).numpy()
    pc = PatchCamera((x0 + (w - 1) / 2, y0 + (h - 1) / 2), (h, w), K_patch, np.eye(3),
                     homography_image_to_patch(K_patch, np.eye(3), K), crop_offset=None)
    assert not pc.is_crop
    lay = PatchLayout((H_img, W_img), K, (pc,), "warp")
    out = extract_patches(t, lay)
    ref = t[:, y0 : y0 + h, x0 : x0 + w]
    err = (out[0] - ref).abs().max().item()
    assert err <= 1e-4, f"warp-as-crop differs from the slice by {err:.3g}"
    assert patch_valid_mask(lay).all()


# ---------------------------------------------------------------------------------------------
# batches


@pytest.mark.parametrize("method", ["warp", "crop"])
def test_batched_extraction_equals_per_image(method):
    img0, K0 = kitti(0)
    img1 = kitti(1)[0]
    size = img0.shape[:2]
    K1 = Intrinsics(680.0, 690.0, 640.3, 190.7).numpy()
    lay0 = plan_layout(size, K0, patch_size=PATCH, method=method)
    extra = {"rotation": "paper"} if method == "warp" else {}
    lay1 = plan_layout(size, K1, patch_size=PATCH, method=method, num_patches=len(lay0) + 2, **extra)
    assert len(lay1) != len(lay0)
    t0, t1 = to_tensor(img0), to_tensor(img1)
    images = torch.stack([t0, t1])
    patches, index = extract_patches(images, [lay0, lay1])
    n0, n1 = len(lay0), len(lay1)
    assert patches.shape == (n0 + n1, 3) + PATCH
    assert index.tolist() == [0] * n0 + [1] * n1
    single0, single1 = extract_patches(t0, lay0), extract_patches(t1, lay1)
    torch.testing.assert_close(patches[:n0], single0, atol=1e-6, rtol=0)
    torch.testing.assert_close(patches[n0:], single1, atol=1e-6, rtol=0)
    # the images are really different cameras: swapping the layouts changes the result
    swapped, index2 = extract_patches(images.flip(0), [lay0, lay1])
    assert index2.tolist() == index.tolist()
    assert (swapped[:n0] - single0).abs().max() > 0.05
    # one image in a batch of one, as a list
    p1, i1 = extract_patches(t1.unsqueeze(0), [lay1])
    assert i1.tolist() == [0] * n1
    torch.testing.assert_close(p1, single1, atol=1e-6, rtol=0)


def test_batched_extraction_checks_arguments():
    img0, K0 = kitti(0)
    t0 = to_tensor(img0)
    lay = layout("default")
    with pytest.raises(ValueError):
        extract_patches(torch.stack([t0, t0]), [lay])
    with pytest.raises(ValueError):
        extract_patches(t0[:, :300], lay)  # layout planned for another size
    other = plan_layout(img0.shape[:2], K0, patch_size=(240, 360))
    with pytest.raises(ValueError):
        extract_patches(torch.stack([t0, t0]), [lay, other])  # patch sizes differ


# ---------------------------------------------------------------------------------------------
# horizontal flip


@pytest.mark.parametrize("name", ["default", "paper", "focal850", "crop"])
def test_flip_equivariance_colour(name):
    img, _ = kitti(2)
    t = to_tensor(img)
    W = img.shape[1]
    lay = layout(name)
    flay = mirrored_layout(lay, W)
    a = extract_patches(t, lay).flip(-1)
    b = extract_patches(t.flip(-1), flay)
    if lay.method == "crop":
        assert torch.equal(a, b)
    else:
        err = (a - b).abs().max().item()
        assert err <= 2e-4, f"flip equivariance broken by {err:.3g}"
    # not trivially true: the unflipped patches of the flipped image differ
    assert (extract_patches(t.flip(-1), lay) - a).abs().max() > 0.05


@pytest.mark.parametrize("name", ["default", "paper", "crop"])
def test_flip_equivariance_dense_depth(name):
    z = smooth_depth()
    W = z.shape[1]
    lay = layout(name)
    flay = mirrored_layout(lay, W)
    a = extract_depth(z, lay, sparse=False).depth.flip(-1)
    b = extract_depth(z.flip(-1), flay, sparse=False).depth
    both = (a > 0) & (b > 0)
    assert both.float().mean() > 0.95
    # nearest sampling can round a source point exactly on a pixel edge either way: allow a handful
    assert ((a > 0) != (b > 0)).float().mean() < 1e-3
    diff = (a - b).abs()[both]
    if lay.method == "crop":
        assert torch.equal(a, b)
    assert (diff > 1e-4 * a[both]).float().mean() < 1e-3
    assert diff.max() < 0.1  # a one-pixel slip on this map moves the depth by < 0.1 m


# ---------------------------------------------------------------------------------------------
# dense depth into a warp patch: z' = z r_z


def test_dense_depth_of_a_plane():
    """A fronto-parallel plane Z = Z0 in the image camera: patch depth Z0 / (R^T K'^-1 u)_z."""
    z0 = 12.0
    lay = layout("default")
    H_img, W_img = lay.image_size
    z = torch.full((H_img, W_img), z0, dtype=torch.float32)
    out = extract_depth(z, lay, sparse=False)
    for i, p in enumerate(lay):
        h, w = p.size
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rays = np.stack([gx, gy, np.ones_like(gx)], -1) @ np.linalg.inv(p.K).T @ p.R  # rows: R^T K'^-1 u
        expected = z0 / rays[..., 2]
        got = out.depth[i].double().numpy()
        ok = got > 0
        assert ok.mean() > 0.99
        # nearest sampling evaluates r_z at the rounded source pixel: relative slip below 1e-3
        np.testing.assert_allclose(got[ok], expected[ok], rtol=2e-3)
    # the side patches really see r_z != 1 (a missing factor r_z would pass a crop-only test)
    side = out.depth[0].double().numpy()
    assert abs(side[PATCH[0] // 2, 0] / z0 - 1) > 0.05


# ---------------------------------------------------------------------------------------------
# validity and fill


@pytest.mark.parametrize("name", ["pad_warp", "pad_crop"])
def test_valid_mask_and_fill_outside_the_image(name):
    img, _ = kitti(0)
    H_img, W_img = img.shape[:2]
    lay = layout(name)
    assert lay.padding == 0.2
    mask = patch_valid_mask(lay)
    assert mask.shape == (len(lay),) + PATCH and mask.dtype == torch.bool
    assert (~mask).any(), "padding=0.2 should push some patch over the image border"
    assert mask.any(dim=(1, 2)).all()
    for i, p in enumerate(lay):
        x, y, s = source_points(p)
        inside = (s > 0) & (x >= -0.5) & (x <= W_img - 0.5) & (y >= -0.5) & (y <= H_img - 0.5)
        near_edge = (np.abs(x + 0.5) < 1e-6) | (np.abs(x - (W_img - 0.5)) < 1e-6) | \
                    (np.abs(y + 0.5) < 1e-6) | (np.abs(y - (H_img - 0.5)) < 1e-6)
        m = mask[i].numpy()
        assert np.array_equal(m[~near_edge], inside[~near_edge])
        assert 1.0 - m.mean() <= 0.2 + 0.02  # at most the padding falls outside (sampled estimate)
    fill = (0.25, -1.0, 2.0)  # channel 1 = -1 never occurs in an image in [0, 1]
    patches = extract_patches(to_tensor(img), lay, fill=fill)
    for c, v in enumerate(fill):
        ch = patches[:, c]
        assert torch.all(ch[~mask] == v)
    assert torch.all(patches[:, 1][mask] >= 0.0)
    # a scalar fill too
    p0 = extract_patches(to_tensor(img), lay, fill=0.5)
    assert torch.all(p0.permute(1, 0, 2, 3)[:, ~mask] == 0.5)
    assert torch.equal(p0.permute(1, 0, 2, 3)[:, mask], patches.permute(1, 0, 2, 3)[:, mask])
    # dense depth is invalid (0) where the patch leaves the image
    dz = extract_depth(smooth_depth(), lay, sparse=False).depth
    assert torch.all(dz[~mask] == 0)
    assert (dz[mask] > 0).float().mean() > 0.999


# ---------------------------------------------------------------------------------------------
# half precision: sampled in float32, returned in the input dtype

#: max |half - float32| over the value range: the input's rounding plus one rounding of the output
HALF_TOL = {torch.float16: 1e-3, torch.bfloat16: 1e-2}
#: relative rounding of one float16 / bfloat16 value (half an ulp)
HALF_EPS = {torch.float16: 2.0 ** -11, torch.bfloat16: 2.0 ** -8}
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"))]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=["float16", "bfloat16"])
@pytest.mark.parametrize("name", ["default", "pad_warp", "pad_crop"])
def test_half_precision_patches_match_float32(name, dtype, device):
    """float16 / bfloat16 images: the float32 warp rounded once (half grids and CPU half grid_sample give
    NaN and garbage), same valid mask and fill; crops stay slices of the half image."""
    img, _ = kitti(0)
    t = to_tensor(img).to(device)
    lay = layout(name)
    fill = (0.25, -1.0, 2.0)
    ref = extract_patch_batch(t[None], [lay], fill=fill)
    th = t.to(dtype)
    out = extract_patch_batch(th[None], [lay], fill=fill)
    assert out.patches.dtype == dtype and out.patches.device == t.device and out.patches.shape == ref.patches.shape
    assert torch.isfinite(out.patches).all()
    assert torch.equal(out.valid, ref.valid) and torch.equal(out.valid.cpu(), patch_valid_mask(lay))
    value_range = float(t.max() - t.min())
    err = (out.patches.float() - ref.patches).abs().max().item()
    assert err <= HALF_TOL[dtype] * value_range, f"{dtype} patches differ from float32 by {err:.3g}"
    # exactly: float32 sampling of the rounded image, then one rounding
    assert torch.equal(out.patches, extract_patch_batch(th.float()[None], [lay], fill=fill).patches.to(dtype))
    fill_h = torch.as_tensor(fill, dtype=dtype, device=t.device)
    outside = ~out.valid
    assert outside.any() == (lay.padding > 0)
    for c in range(3):
        assert torch.all(out.patches[:, c][outside] == fill_h[c])
    if lay.method == "crop":
        for i, p in enumerate(lay):
            (ys, xs), (pys, pxs) = _crop_slices(p, img.shape[:2])
            assert torch.equal(out.patches[i][:, pys, pxs], th[:, ys, xs])


def _crop_slices(p: PatchCamera, image_size: tuple[int, int]) -> tuple[tuple[slice, slice], tuple[slice, slice]]:
    """Image and patch slices of a crop patch that overlap the image."""
    H_img, W_img = image_size
    (x0, y0), (h, w) = p.crop_offset, p.size
    xa, xb, ya, yb = max(x0, 0), min(x0 + w, W_img), max(y0, 0), min(y0 + h, H_img)
    return (slice(ya, yb), slice(xa, xb)), (slice(ya - y0, yb - y0), slice(xa - x0, xb - x0))


def test_uint8_warp_is_the_rounded_float32_warp():
    img, _ = kitti(0)
    t8 = torch.from_numpy((img * 255).round().astype(np.uint8)).permute(2, 0, 1).contiguous()
    lay = layout("pad_warp")
    p8 = extract_patches(t8, lay, fill=7.0)
    assert p8.dtype == torch.uint8
    assert torch.equal(p8, extract_patches(t8.float(), lay, fill=7.0).round().clamp(0, 255).to(torch.uint8))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=["float16", "bfloat16"])
@pytest.mark.parametrize("sparse", [False, True], ids=["dense", "sparse"])
@pytest.mark.parametrize("name", ["default", "crop"])
def test_half_precision_depth_matches_float32(name, sparse, dtype, device):
    """Half depth maps: computed in float64 like float32 ones, rounded once into the input dtype."""
    z = smooth_depth().to(device)
    if sparse:
        keep = torch.from_numpy(np.random.default_rng(0).random(tuple(z.shape)) < 0.05).to(device)
        z = torch.where(keep, z, torch.zeros_like(z))
    zh = z.to(dtype)
    lay = layout(name)
    ref = extract_depth(zh.float(), lay, sparse=sparse)
    out = extract_depth(zh, lay, sparse=sparse)
    assert out.depth.dtype == dtype and out.depth.device == z.device
    assert torch.isfinite(out.depth).all()
    ok = ref.depth > 0
    assert ok.float().mean() > (0.02 if sparse else 0.95)
    assert torch.equal(out.depth > 0, ok)
    assert torch.equal(out.kept, ref.kept) and torch.equal(out.collided, ref.collided)
    rel = ((out.depth.double() - ref.depth.double()).abs() / ref.depth.double())[ok].max().item()
    assert rel <= HALF_EPS[dtype] * (1 + 1e-6), f"{dtype} depth differs from float32 by {rel:.3g} (relative)"
    if lay.method == "crop" and not sparse:
        for i, p in enumerate(lay):
            (ys, xs), (pys, pxs) = _crop_slices(p, tuple(z.shape))
            assert torch.equal(out.depth[i][pys, pxs], zh[ys, xs])
    # and against the float32 map itself: the input's rounding on top
    rel32 = ((out.depth.double() - extract_depth(z, lay, sparse=sparse).depth.double()).abs()
             / ref.depth.double())[ok].max().item()
    assert rel32 <= HALF_TOL[dtype]


def test_fill_must_match_channels():
    img, _ = kitti(0)
    with pytest.raises(ValueError):
        extract_patches(to_tensor(img), layout("pad_warp"), fill=(0.0, 1.0))
