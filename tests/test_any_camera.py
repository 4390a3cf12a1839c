"""The wrapper on any source camera: the distance oracle end to end, ground-truth round trips on the real
fisheye and panorama frames, the ray path against the homography path, and the errors users meet."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from reference.geometry import rotation_toward_ray

from patchwrap import PatchWrapper
from patchwrap.cameras import Equirectangular, Fisheye, OpenCV, Pinhole, camera_from_dict
from patchwrap.merging.merge import merge_patches
from patchwrap.planning.fov import plan_fov_layout
from patchwrap.planning.geometry import homography_image_to_patch, patch_intrinsics
from patchwrap.planning.patch import PatchCamera, PatchLayout
from patchwrap.planning.plan import plan_layout
from patchwrap.sampling.extract import extract_depth, extract_patches
from patchwrap.synthetic import DISTANCE_SCALE, DistanceOracle, render_scene, scene_distance

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
KITTI360 = DATA / "kitti360_fisheye"
MATTERPORT = DATA / "matterport3d_erp"
needs_data = pytest.mark.skipif(not (KITTI360 / "manifest.json").is_file() or not (MATTERPORT / "manifest.json").is_file(),
                                reason="needs ../shared/data (the real KITTI-360 and Matterport frames)")

KITTI360_CAMERA = {"model": "mei", "width": 1400, "height": 1400, "fx": 1336.3220825849971, "fy": 1335.7883350012958,
                   "cx": 716.9432351012632, "cy": 705.7649830822158, "xi": 2.213404750785489, "k1": 0.01679823566011368,
                   "k2": 1.6548773243373522, "p1": 0.00042223943394772046, "p2": 0.00042462134260997584,
                   "max_angle_deg": 100.0}
FISHEYE_190 = Fisheye(fx=300.0, fy=300.0, cx=511.5, cy=511.5, k1=0.02, k2=-0.003, width=1024, height=1024,
                      max_angle=math.radians(95.0))
PANORAMA = Equirectangular(width=2048, height=1024)
KITTI_K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])


def _oracle_errors(camera, **kwargs):
    image, truth = render_scene(camera.image_size, camera, "distance")
    pred = PatchWrapper(DistanceOracle(), **kwargs).predict(image, camera)
    seen = camera.valid_mask()
    v = pred.valid.numpy() & (truth.numpy() > 0)
    t = truth.numpy()[v]
    rel = np.abs(pred.depth.numpy()[v] - t) / t
    return pred, rel, float((pred.valid.numpy() & seen).sum() / seen.sum())


@pytest.mark.parametrize("name,camera,reach", [
    ("fisheye190", FISHEYE_190, 0.95),
    ("kitti360-mei", camera_from_dict(KITTI360_CAMERA), 0.95),
    ("panorama", PANORAMA, 0.99),
], ids=lambda v: v if isinstance(v, str) else "")
def test_distance_oracle_through_the_whole_pipeline(name, camera, reach):
    """The scene's distance does not change under the patch rotations: the merged distance is the truth."""
    pred, rel, reached = _oracle_errors(camera)
    assert pred.depth_kind == "distance"
    assert reached >= reach, f"{name}: {reached:.3f} of the valid pixels reached"
    assert np.median(rel) < 1e-3, f"{name}: median {np.median(rel):.2e}"
    assert np.percentile(rel, 99) < 5e-3, f"{name}: p99 {np.percentile(rel, 99):.2e}"


def test_distorted_opencv_source_gives_z_depth():
    camera = OpenCV(fx=500.0, fy=500.0, cx=399.5, cy=299.5, k1=-0.28, k2=0.07, p1=1e-3, p2=-5e-4,
                    width=800, height=600)
    image, z_true = render_scene(camera.image_size, camera, "z")
    pred = PatchWrapper(DistanceOracle()).predict(image, camera)
    assert pred.depth_kind == "z"
    v = pred.valid.numpy() & (z_true.numpy() > 0)
    rel = np.abs(pred.depth.numpy()[v] - z_true.numpy()[v]) / z_true.numpy()[v]
    assert v.mean() > 0.9
    assert np.median(rel) < 1e-3 and np.percentile(rel, 99) < 5e-3


def test_points_lie_on_the_rays_at_the_predicted_distance():
    camera = FISHEYE_190.scaled(0.25)
    image, _ = render_scene(camera.image_size, camera, "distance")
    pred = PatchWrapper(DistanceOracle()).predict(image, camera)
    pts = pred.points().numpy()
    v = pred.valid.numpy()
    assert pts.shape == (*camera.image_size, 3)
    np.testing.assert_allclose(np.linalg.norm(pts[v], axis=-1), pred.depth.numpy()[v], rtol=1e-5)
    xy, ok = camera.project(pts[v].astype(np.float64))
    ys, xs = np.nonzero(v)
    assert ok.all()
    np.testing.assert_allclose(xy, np.stack([xs, ys], 1), atol=1e-3)


def test_pinhole_points_are_z_times_the_pixel_rays():
    image, z = render_scene((120, 200), KITTI_K * [[0.2], [0.2], [1]])
    K = KITTI_K * [[0.2], [0.2], [1]]
    pred = PatchWrapper(DistanceOracle(), method="full").predict(image, K)
    pts = pred.points().numpy()
    ys, xs = np.mgrid[0:120, 0:200]
    rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T
    np.testing.assert_allclose(pts, rays * pred.depth.numpy()[..., None], rtol=1e-5, atol=1e-5)


def _homography_twin(layout: PatchLayout, K: np.ndarray) -> PatchLayout:
    """The same patch cameras through homographies H = K' R K^-1 (the pinhole path)."""
    patches = tuple(PatchCamera(p.center, p.size, p.K, p.R, homography_image_to_patch(p.K, p.R, K))
                    for p in layout.patches)
    return PatchLayout(layout.image_size, K, patches, "warp")


def test_ray_path_matches_the_homography_path_on_a_pinhole_source():
    size = (375, 1242)
    camera = Pinhole.from_matrix(KITTI_K, image_size=size)
    rays_layout = plan_fov_layout(camera, patch_size=(288, 432), padding=0.2)
    twin = _homography_twin(rays_layout, KITTI_K)
    assert rays_layout.is_ray and not twin.is_ray
    image, z = render_scene(size, KITTI_K)
    a = extract_patches(image, rays_layout)
    b = extract_patches(image, twin)
    assert (a - b).abs().max() < 1e-4
    patch_z = DistanceOracle()(b, twin.K_patches(dtype=torch.float32))
    distance = merge_patches(patch_z, rays_layout)
    z_merged = merge_patches(patch_z, twin)
    torch.testing.assert_close(distance.valid, z_merged.valid)
    ys, xs = np.mgrid[0 : size[0], 0 : size[1]]
    norm = np.linalg.norm(np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(KITTI_K).T, axis=-1)
    v = z_merged.valid.numpy()
    np.testing.assert_allclose(distance.depth.numpy()[v], (z_merged.depth.numpy() * norm)[v], rtol=1e-5)


def test_opencv_without_distortion_plans_exactly_as_pinhole():
    size = (375, 1242)
    camera = OpenCV(fx=KITTI_K[0, 0], fy=KITTI_K[1, 1], cx=KITTI_K[0, 2], cy=KITTI_K[1, 2], width=size[1], height=size[0])
    a = plan_layout(size, camera)
    b = plan_layout(size, KITTI_K)
    assert len(a) == len(b) and a.coverage == b.coverage
    for p, q in zip(a.patches, b.patches):
        assert p.center == q.center and p.size == q.size
        np.testing.assert_array_equal(p.H, q.H)


def test_panorama_patches_wrap_at_the_longitude_seam():
    """A patch looking straight back straddles the panorama's left and right edges: it is sampled across the
    seam without a break, and its depth merges back into both edges."""
    camera = Equirectangular(width=512, height=256)
    image, truth = render_scene(camera.image_size, camera, "distance")
    R = rotation_toward_ray([0.0, 0.0, -1.0])
    K_patch = patch_intrinsics((96, 144), camera.focal_per_radian)
    p = PatchCamera((float(camera.project(np.array([[0.0, 0.0, -1.0]]))[0][0, 0]), 127.5), (96, 144), K_patch, R, None)
    seam = PatchLayout(camera.image_size, camera.pinhole_K(), (p,), "warp", camera=camera)
    patch = extract_patches(image, seam)
    g = torch.stack(torch.meshgrid(torch.arange(144.0), torch.arange(96.0), indexing="xy"), -1).double()
    r = torch.cat([g, torch.ones(96, 144, 1, dtype=torch.float64)], -1) @ torch.as_tensor(np.linalg.inv(K_patch).T)
    expected = (scene_distance(r @ torch.as_tensor(R)) / DISTANCE_SCALE).float()
    assert patch[0, 0].sub(expected).abs().max() < 2e-3
    merged = merge_patches(DistanceOracle()(patch, seam.K_patches(dtype=torch.float32)), seam)
    cols = merged.valid.any(0).numpy()
    assert cols[:5].all() and cols[-5:].all(), "the patch behind the camera must reach both edges of the panorama"
    v = merged.valid.numpy()
    rel = np.abs(merged.depth.numpy()[v] - truth.numpy()[v]) / truth.numpy()[v]
    assert np.median(rel) < 2e-3


def test_z_depth_past_90_degrees_is_masked_with_a_warning():
    camera = FISHEYE_190.scaled(0.25)
    image, _ = render_scene(camera.image_size, camera, "distance")
    wrapper = PatchWrapper(DistanceOracle())
    with pytest.warns(RuntimeWarning, match="90 degrees"):
        pred = wrapper.predict(image, camera, depth_kind="z")
    angle = camera.off_axis_angle()
    valid = pred.valid.numpy()
    assert not valid[angle >= math.pi / 2].any()
    assert valid[angle < math.radians(80)].mean() > 0.95
    dist = PatchWrapper(DistanceOracle()).predict(image, camera)
    rays, _ = camera.pixel_rays()
    np.testing.assert_allclose(pred.depth.numpy()[valid], (dist.depth * rays[..., 2]).numpy()[valid], rtol=1e-5)


def test_camera_of_another_size_is_refused():
    image = np.zeros((256, 512, 3), np.uint8)
    with pytest.raises(ValueError, match="camera"):
        PatchWrapper(DistanceOracle()).predict(image, Equirectangular(width=1024, height=512))


def test_bad_depth_kind_is_refused():
    camera = FISHEYE_190.scaled(0.125)
    with pytest.raises(ValueError, match="depth_kind"):
        PatchWrapper(DistanceOracle()).predict(np.zeros((128, 128, 3), np.uint8), camera, depth_kind="inverse")


def _kitti360():
    entry = json.loads((KITTI360 / "manifest.json").read_text())[0]
    mask = cv2.imread(str(KITTI360 / entry["valid_mask"]), cv2.IMREAD_GRAYSCALE) > 127
    depth = cv2.imread(str(KITTI360 / entry["depth"]), cv2.IMREAD_UNCHANGED).astype(np.float64) / entry["depth_scale"]
    return camera_from_dict(entry["camera"]).with_mask(mask), depth


def _lost_in_collisions(camera, layout, depth: np.ndarray) -> np.ndarray:
    """Independently of patchwrap.sampling.extract: the LiDAR pixels (H, W) that some patch sees but that lose their patch
    pixel there to a nearer point (the splat keeps the nearest one)."""
    ys, xs = np.nonzero(depth > 0)
    rays, ok = camera.unproject(np.stack([xs, ys], 1).astype(np.float64))
    rho = depth[ys, xs]
    lost = np.zeros(len(xs), dtype=bool)
    for p in layout.patches:
        q = rays @ p.R.T
        h, w = p.size
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.floor(p.K[0, 0] * q[:, 0] / q[:, 2] + p.K[0, 2] + 0.5)
            v = np.floor(p.K[1, 1] * q[:, 1] / q[:, 2] + p.K[1, 2] + 0.5)
        seen = ok & (q[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        cell = np.where(seen, v * w + u, -1).astype(np.int64)
        z = rho * q[:, 2]
        best = np.full(h * w, np.inf)
        np.minimum.at(best, cell[seen], z[seen])
        lost |= seen & (z > best[np.maximum(cell, 0)])
    out = np.zeros(depth.shape, dtype=bool)
    out[ys[lost], xs[lost]] = True
    return out


@needs_data
def test_lidar_distance_round_trip_on_the_kitti360_frame():
    """Splat the LiDAR distances into the default layout's patches and merge them back: every point that keeps its
    patch pixel in every patch that sees it comes back to 1e-3 (KITTI-360 stores int() of the projection, so the
    points sit on pixel centres only up to half a pixel; the round trip does not care)."""
    camera, depth = _kitti360()
    depth = np.where(camera.valid_mask(), depth, 0.0)
    layout = plan_layout(camera.image_size, camera)
    assert layout.coverage >= 0.95
    patches = extract_depth(depth, layout, depth_kind="distance")
    merged = merge_patches(patches.depth, layout)
    lost = _lost_in_collisions(camera, layout, depth)
    kept = (depth > 0) & ~lost
    back = merged.depth.numpy()
    assert merged.valid.numpy()[kept].mean() > 0.99
    kept &= merged.valid.numpy()
    np.testing.assert_allclose(back[kept], depth[kept], rtol=1e-3)
    assert 0 < lost.sum() <= int(patches.collided.sum())


@needs_data
def test_dense_distance_round_trip_on_the_matterport_panorama():
    entry = json.loads((MATTERPORT / "manifest.json").read_text())[0]
    camera = camera_from_dict(entry["camera"])
    depth = cv2.imread(str(MATTERPORT / entry["depth"]), cv2.IMREAD_UNCHANGED).astype(np.float64) / entry["depth_scale"]
    layout = plan_layout(camera.image_size, camera)
    assert layout.coverage >= 0.99
    merged = merge_patches(extract_depth(depth, layout, depth_kind="distance").depth, layout)
    valid = depth > 0
    lo = cv2.erode(np.where(valid, depth, np.inf).astype(np.float32), np.ones((5, 5)))
    hi = cv2.dilate(np.where(valid, depth, 0).astype(np.float32), np.ones((5, 5)))
    smooth = valid & cv2.erode(valid.astype(np.uint8), np.ones((5, 5))).astype(bool) & (hi <= 1.05 * lo)
    v = smooth & merged.valid.numpy()
    rel = np.abs(merged.depth.numpy()[v] - depth[v]) / depth[v]
    assert v.sum() > 0.5 * smooth.sum()
    assert np.median(rel) < 1e-3 and np.percentile(rel, 99) < 1e-2


def test_field_of_view_planning_is_deterministic_and_cached_per_camera():
    camera = FISHEYE_190.scaled(0.25)
    twin = camera_from_dict(camera.to_dict())
    a = plan_layout(camera.image_size, camera)
    b = plan_layout(twin.image_size, twin)
    assert len(a) == len(b)
    for p, q in zip(a.patches, b.patches):
        np.testing.assert_array_equal(p.R, q.R)
        assert p.size == q.size and p.focal == q.focal
    wrapper = PatchWrapper(DistanceOracle())
    first = wrapper.plan(camera.image_size, camera)
    assert wrapper.plan(twin.image_size, twin) is first
    moved = camera_from_dict({**camera.to_dict(), "k1": camera.k1 + 1e-3})
    assert wrapper.plan(moved.image_size, moved) is not first
